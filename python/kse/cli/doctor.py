# SPDX-License-Identifier: Apache-2.0
"""`kse doctor`: what this installation of kse runs with, for bug reports and set-up checks.

It prints the versions of kse (and where it is imported from), torch, the OpenCV C++ library
that ``kse._core`` is linked against and the Python ``cv2``, numpy and faiss; the thread
settings (the environment variables, torch's and OpenCV's pools, threadpoolctl's view of the
BLAS / OpenMP libraries); and whether each optional extra imports. Nothing is changed: the
command only imports and reads. ``--json`` prints the same as one JSON object.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import platform
import re
import sys
from pathlib import Path
from typing import Any

# The environment variables that size the thread pools kse's dependencies start.
THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)

# (import name, distribution to read a version from, how to install it)
EXTRAS: tuple[tuple[str, str, str], ...] = (
    ("faiss", "faiss-cpu", "pip install 'kse[faiss]'"),
    ("rosbags", "rosbags", "pip install 'kse[ros]'"),
    ("onnx", "onnx", "pip install 'kse[onnx]'"),
    ("onnxruntime", "onnxruntime", "pip install 'kse[onnx]'"),
    ("PIL", "pillow", "pip install 'kse[exif]'"),
    ("evo", "evo", "pip install 'kse[evo]'"),
    ("rerun", "rerun-sdk", "pip install rerun-sdk"),
    ("ray", "ray", "pip install ray"),
)


def register_doctor(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "doctor",
        help="print versions, thread settings and which optional extras import",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", action="store_true", help="one JSON object instead of text")
    p.set_defaults(func=_run)


def version_line() -> str:
    """What ``kse --version`` prints."""
    from kse import __version__

    return f"kse {__version__}"


def _dist_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _import(name: str) -> tuple[Any, str | None]:
    """(module, None), or (None, why it does not import)."""
    try:
        return importlib.import_module(name), None
    except ImportError as exc:
        missing = isinstance(exc, ModuleNotFoundError) and exc.name == name
        return None, "not installed" if missing else f"import fails: {exc}"
    except Exception as exc:  # an installed extra that is broken says so, never stops us
        return None, f"import fails: {type(exc).__name__}: {exc}"


def opencv_cpp_libraries(maps: str | os.PathLike[str] = "/proc/self/maps") -> list[str]:
    """The OpenCV core libraries mapped into this process (after ``import kse._core``: the one
    libkse links), as resolved file names such as ``libopencv_core.so.4.6.0``. Empty where the
    process has no /proc maps or OpenCV is linked statically."""
    try:
        text = Path(maps).read_text()
    except OSError:
        return []
    found: list[str] = []
    for line in text.splitlines():
        parts = line.split(maxsplit=5)
        path = parts[5] if len(parts) == 6 else ""
        if "libopencv_core" in Path(path).name:
            name = Path(os.path.realpath(path)).name
            if name not in found:
                found.append(name)
    return found


def opencv_version_of(library: str) -> str | None:
    """``libopencv_core.so.4.6.0`` -> ``4.6.0`` (None when the name has no full version)."""
    m = re.search(r"\.so\.(\d+\.\d+\.\d+)$", library) or re.search(
        r"(\d+\.\d+\.\d+)\.dylib$", library
    )
    return m.group(1) if m else None


def _versions() -> dict[str, Any]:
    import numpy as np

    import kse
    from kse import _core

    out: dict[str, Any] = {
        "kse": kse.__version__,
        "kse_distribution": _dist_version("kse"),
        "kse_package": str(Path(kse.__file__).parent),
        "kse_core": str(_core.__file__),
        "python": f"{platform.python_version()} ({sys.executable})",
        "platform": platform.platform(),
        "numpy": np.__version__,
    }
    libs = opencv_cpp_libraries()
    cpp = [opencv_version_of(n) or n for n in libs]
    out["opencv_cpp"] = ", ".join(cpp) if cpp else "unknown (no shared libopencv_core mapped)"
    torch, why = _import("torch")
    if torch is None:
        out["torch"] = why
    else:
        cuda = torch.version.cuda or "none"
        out["torch"] = f"{torch.__version__} (CUDA build {cuda}, available: "
        out["torch"] += f"{'yes' if torch.cuda.is_available() else 'no'})"
    cv2, why = _import("cv2")
    out["opencv_python"] = why if cv2 is None else cv2.__version__
    faiss, why = _import("faiss")
    out["faiss"] = why if faiss is None else getattr(faiss, "__version__", "?")
    return out


def _threads() -> dict[str, Any]:
    out: dict[str, Any] = {name: os.environ.get(name, "(unset)") for name in THREAD_ENV}
    out["cpu_count"] = os.cpu_count()
    if hasattr(os, "sched_getaffinity"):
        out["usable_cores"] = len(os.sched_getaffinity(0))
    torch, _ = _import("torch")
    if torch is not None:
        out["torch.get_num_threads"] = torch.get_num_threads()
        out["torch.get_num_interop_threads"] = torch.get_num_interop_threads()
    cv2, _ = _import("cv2")
    if cv2 is not None:
        out["cv2.getNumThreads"] = cv2.getNumThreads()
    tpc, why = _import("threadpoolctl")
    if tpc is None:
        out["threadpoolctl"] = why
    else:
        out["threadpoolctl"] = [
            {k: info.get(k) for k in ("user_api", "internal_api", "num_threads", "version")}
            | {"library": Path(str(info.get("filepath", ""))).name}
            for info in tpc.threadpool_info()
        ]
    return out


def _extras() -> dict[str, str]:
    out: dict[str, str] = {}
    for name, dist, install in EXTRAS:
        mod, why = _import(name)
        if mod is None:
            out[name] = f"{why} ({install})"
        else:
            ver = getattr(mod, "__version__", None) or _dist_version(dist) or "?"
            out[name] = ver
    return out


def collect() -> dict[str, Any]:
    """Everything `kse doctor` prints, as a dict of sections."""
    return {"versions": _versions(), "threads": _threads(), "extras": _extras()}


def format_report(report: dict[str, Any]) -> str:
    lines: list[str] = []
    for section, items in report.items():
        lines.append(f"{section}:")
        for key, value in items.items():
            if isinstance(value, list):
                lines.append(f"  {key}:" + ("" if value else " (no BLAS/OpenMP pools found)"))
                for pool in value:
                    lines.append("    " + ", ".join(f"{k}={v}" for k, v in pool.items()))
            else:
                lines.append(f"  {key}: {value}")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    report = collect()
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0
