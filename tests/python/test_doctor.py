# SPDX-License-Identifier: Apache-2.0
"""`kse --version` and `kse doctor` (issue 29, part 5): the versions they print are the ones
this process imports, thread settings set in the environment show up (and take effect in
torch), and an optional extra that is missing or broken is reported, not fatal."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import kse
from kse.cli import doctor
from kse.cli import main as kse_main


def _kse(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = dict(os.environ) | (env or {})
    return subprocess.run(
        [sys.executable, "-m", "kse", *args], capture_output=True, text=True, env=full, timeout=120
    )


def test_version_prints_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert kse_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"kse {kse.__version__}"
    out = _kse("--version")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"kse {kse.__version__}"


def test_help_lists_version_and_doctor() -> None:
    out = _kse("--help")
    assert out.returncode == 0
    assert "--version" in out.stdout and "doctor" in out.stdout


def test_doctor_reports_what_this_process_imports(capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    assert kse_main(["doctor", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) == {"versions", "threads", "extras"}
    v = report["versions"]
    assert v["kse"] == kse.__version__
    assert v["numpy"] == np.__version__
    assert v["opencv_python"] == cv2.__version__
    assert v["torch"].startswith(torch.__version__ + " ")
    assert v["kse_core"] == kse._core.__file__
    if sys.platform.startswith("linux"):
        # libkse links OpenCV's shared core library: its full version, e.g. 4.6.0
        assert all(part.isdigit() for part in v["opencv_cpp"].split(", ")[0].split("."))
    t = report["threads"]
    assert t["torch.get_num_threads"] == torch.get_num_threads()
    assert t["cv2.getNumThreads"] == cv2.getNumThreads()
    assert set(doctor.THREAD_ENV) <= set(t)
    assert {name for name, _, _ in doctor.EXTRAS} == set(report["extras"])


def test_doctor_text_names_every_section() -> None:
    out = _kse("doctor", env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    text = out.stdout
    for line in ("versions:", "threads:", "extras:", f"  kse: {kse.__version__}"):
        assert line in text.splitlines()
    assert "  OMP_NUM_THREADS: 1" in text.splitlines()
    assert "  OPENBLAS_NUM_THREADS: 1" in text.splitlines()
    # torch reads OMP_NUM_THREADS at start-up: the doctor shows the setting in effect
    assert "  torch.get_num_threads: 1" in text.splitlines()
    for name in ("torch", "opencv_cpp", "opencv_python", "numpy", "faiss"):
        assert any(line.startswith(f"  {name}: ") for line in text.splitlines()), name


def test_missing_and_broken_extras_are_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "kse_test_broken_extra.py").write_text("raise RuntimeError('half installed')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(
        doctor,
        "EXTRAS",
        (
            ("kse_test_no_such_extra", "kse-test-no-such-extra", "pip install nothing"),
            ("kse_test_broken_extra", "kse-test-broken-extra", "pip install broken"),
            ("json", "json", "stdlib"),
        ),
    )
    extras = doctor.collect()["extras"]
    assert extras["kse_test_no_such_extra"] == "not installed (pip install nothing)"
    assert extras["kse_test_broken_extra"].startswith("import fails: RuntimeError: half installed")
    assert extras["json"] and "not installed" not in extras["json"]


def test_opencv_library_names_from_process_maps(tmp_path: Path) -> None:
    lib = tmp_path / "libopencv_core.so.4.6.0"
    lib.write_bytes(b"")
    (tmp_path / "libopencv_core.so.406").symlink_to(lib.name)
    maps = tmp_path / "maps"
    maps.write_text(
        "7f00-7f01 r--p 00000000 08:01 1 /usr/lib/libc.so.6\n"
        f"7f01-7f02 r-xp 00001000 08:01 2 {tmp_path / 'libopencv_core.so.406'}\n"
        f"7f02-7f03 r--p 00002000 08:01 2 {tmp_path / 'libopencv_core.so.406'}\n"
        "7f03-7f04 rw-p 00000000 00:00 0\n"
        "7f04-7f05 rw-p 00000000 00:00 0 [heap]\n"
    )
    assert doctor.opencv_cpp_libraries(maps) == ["libopencv_core.so.4.6.0"]
    assert doctor.opencv_cpp_libraries(tmp_path / "absent") == []
    assert doctor.opencv_version_of("libopencv_core.so.4.6.0") == "4.6.0"
    assert doctor.opencv_version_of("libopencv_core.4.9.0.dylib") == "4.9.0"
    assert doctor.opencv_version_of("libopencv_core.so.406") is None
