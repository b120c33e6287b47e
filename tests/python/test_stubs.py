# SPDX-License-Identifier: Apache-2.0
"""python/kse/_core.pyi is what scripts/gen_stubs.py makes of the kse._core under test (the
ctest entry "stubtest" checks the stub against the module itself)."""

from __future__ import annotations

import ast
import difflib
import os
import subprocess
import sys
from pathlib import Path

import pytest

import kse._core as core

pytest.importorskip(
    "pybind11_stubgen",
    reason="pybind11-stubgen is not installed (the test extra pins it; make test installs it)",
)

ROOT = Path(__file__).resolve().parents[2]
STUB = ROOT / "python" / "kse" / "_core.pyi"
GEN = ROOT / "scripts" / "gen_stubs.py"


def _build_dir() -> Path:
    """KSE_BUILD_DIR (ctest, make test), else the build tree the imported kse._core is from."""
    env = os.environ.get("KSE_BUILD_DIR")
    return Path(env) if env else Path(core.__file__).resolve().parents[2]


def _generate(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, str(GEN), "--build-dir", str(_build_dir()), "--output", str(out)]
    return subprocess.run([*cmd, *extra], capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_checked_in_stub_is_generated(tmp_path: Path) -> None:
    out = _generate(tmp_path / "_core.pyi")
    assert out.returncode == 0, out.stderr
    want = (tmp_path / "_core.pyi").read_text()
    have = STUB.read_text()
    if have != want:
        diff = "".join(
            list(difflib.unified_diff(have.splitlines(True), want.splitlines(True), "_core.pyi",
                                      "generated"))[:80]
        )  # fmt: skip
        from importlib.metadata import version

        tools = ", ".join(f"{p} {version(p)}" for p in ("pybind11", "pybind11-stubgen", "ruff"))
        pytest.fail(
            f"python/kse/_core.pyi is not what the build gives ({tools}): run `make stubs`\n{diff}"
        )


def test_track_config_defaults_in_the_overlay_are_the_bindings() -> None:
    # TrackConfig takes **kwargs, so its keywords and defaults come from the overlay
    # (scripts/gen_stubs_overlay.pyi), not from pybind11: hold them to the runtime's.
    tree = ast.parse((ROOT / "scripts" / "gen_stubs_overlay.pyi").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "TrackConfig")
    init = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    runtime = core.TrackConfig().to_dict()
    assert [a.arg for a in init.args.kwonlyargs] == list(runtime)
    for arg, default in zip(init.args.kwonlyargs, init.args.kw_defaults, strict=True):
        if isinstance(default, ast.Constant) and default.value is not Ellipsis:
            assert default.value == runtime[arg.arg], arg.arg


def test_stale_overlay_entry_is_an_error(tmp_path: Path) -> None:
    overlay = tmp_path / "overlay.pyi"
    overlay.write_text("def no_such_function() -> None: ...\n")
    out = _generate(tmp_path / "_core.pyi", "--overlay", str(overlay))
    assert out.returncode == 2
    assert "overlay no_such_function: kse._core has no such member" in out.stderr
    overlay.write_text("def chi2_cdf(x: float, nu: int = 3) -> float: ...\n")
    out = _generate(tmp_path / "_core.pyi", "--overlay", str(overlay))
    assert out.returncode == 2
    assert "differs from the binding's ['2']" in out.stderr
    overlay.write_text("def wrap_angle(angle: float) -> float: ...\n")
    out = _generate(tmp_path / "_core.pyi", "--overlay", str(overlay))
    assert out.returncode == 2
    assert "overlay wrap_angle(angle): the binding's arguments are (theta)" in out.stderr
