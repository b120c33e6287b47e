# SPDX-License-Identifier: Apache-2.0
"""The README's quick starts run as tests (issue 29).

A fenced block after ``<!-- tested: NAME -->`` is tested; every ```bash block must carry such a
mark (untested shell snippets, such as ``make demo``, use ```sh). The blocks are extracted from
README.md and run in a temporary folder with ``kse`` on PATH (this interpreter's ``python -m
kse``, so the tree under test is what runs), the same commands in the same order. To keep this
file near 3 minutes on 2 cores the test appends size-reducing flags to each ``kse`` command and
substitutes the inputs:

- quickstart-sim: ``kse demo`` runs at the quick profile with one KSE-Net (K = 3) trained for one
  epoch, no VAPOR row and one gating level (``--quick --set vapor=false ...``); the full quick
  profile is tested by test_experiment.py, the demo profile by ``make demo``.
- quickstart-photos: ``photos/`` is a short drive rendered from the simulator's world
  (kse.sim.render: a map drive, a training, a held-out and a new drive of the same 160 m, written
  as one CSV each with lat/lon), with small SIFT/VLAD settings, top-4 retrieval and a one-epoch
  KSE-Net at Len 64. ``evo_traj`` (not a kse dependency) is replaced by a script that reads
  track.tum the way evo's TUM reader does (8 numbers a line, increasing time stamps, unit
  quaternions).
- quickstart-cpp-cmake / -main: the CMake lines must be those of tests/consumer/CMakeLists.txt
  (which ctest builds against the installed package), and main.cc is compiled against the
  build tree's libkse and run when a compiler and build/libkse.a are there.

Also checked: every relative link of README.md, docs/results.md and CHANGELOG.md names a file
the repository holds; the CLI table lists every command; LICENSE, CITATION.cff and CHANGELOG.md
are what they claim to be.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import kse

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
MARK = re.compile(r"<!--\s*tested:\s*([\w-]+)\s*-->\s*\n+```(\w+)\n(.*?)\n```", re.S)
FENCE = re.compile(r"^```(\w*)$", re.M)

# flags appended to each kse sub-command of a block (see the module docstring)
SIM_FLAGS = {
    "demo": ["--quick", "--set", "vapor=false", "--set", "components=[3]", "--set",
             "train.epochs=1", "--set", "levels=[0.01]", "--no-progress"],
}  # fmt: skip
PHOTO_FLAGS = {
    "index": ["--max-keypoints", "600", "--clusters", "16", "--pca", "32", "--no-progress"],
    "match": ["--top-n", "4", "--no-progress"],
    "train": ["--epochs", "1", "--len", "64", "--no-progress"],
    "export": [],
    "localize": ["--top-n", "4", "--no-progress"],
}

EVO_SHIM = """\
import sys
import numpy as np
args = sys.argv[1:]
assert args[0] == "tum", args
for path in [a for a in args[1:] if not a.startswith("-")]:
    rows = np.loadtxt(path, comments="#", ndmin=2)
    assert rows.shape[1] == 8 and len(rows) > 0, rows.shape
    assert np.all(np.diff(rows[:, 0]) > 0), "time stamps must increase"
    assert np.allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6), "unit quaternions"
    print(f"{path}: {len(rows)} poses")
"""


def marked_blocks(text: str | None = None) -> dict[str, tuple[str, str]]:
    """name -> (language, body) of every block marked ``<!-- tested: name -->``."""
    text = README.read_text() if text is None else text
    found: dict[str, tuple[str, str]] = {}
    for m in MARK.finditer(text):
        assert m.group(1) not in found, f"README: two blocks are marked tested: {m.group(1)}"
        found[m.group(1)] = (m.group(2), m.group(3))
    return found


def commands(body: str) -> list[list[str]]:
    """The commands of a shell block: continuation lines joined, comments dropped."""
    out = []
    for line in body.replace("\\\n", " ").splitlines():
        tokens = shlex.split(line, comments=True)
        if tokens:
            out.append(tokens)
    return out


def with_flags(cmds: list[list[str]], flags: dict[str, list[str]]) -> list[list[str]]:
    """Each ``kse SUB ...`` command with flags[SUB] appended (a SUB without an entry is refused,
    so a new command in the README must be given its test settings here)."""
    out = []
    for c in cmds:
        if c[0] == "kse":
            assert c[1] in flags, f"README command without test settings: {shlex.join(c)}"
            c = c + flags[c[1]]
        out.append(c)
    return out


def _shim_bin(tmp: Path) -> Path:
    bin_dir = tmp / "bin"
    bin_dir.mkdir()
    shims = {
        "kse": f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m kse "$@"\n',
        "evo_traj": f'#!/bin/sh\nexec {shlex.quote(sys.executable)} {bin_dir / "evo.py"} "$@"\n',
    }
    (bin_dir / "evo.py").write_text(EVO_SHIM)
    for name, text in shims.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(stat.S_IRWXU)
    return bin_dir


def run_block(cmds: list[list[str]], cwd: Path) -> str:
    """Runs the commands as one bash script (set -e) in cwd; returns stdout."""
    bin_dir = _shim_bin(cwd.parent if cwd.parent != cwd else cwd)
    env = dict(os.environ)
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    # the package as this test imports it (absolute: the block runs elsewhere)
    paths = [str(Path(p).parent) for p in kse.__path__]
    env["PYTHONPATH"] = os.pathsep.join([*paths, env.get("PYTHONPATH", "")])
    env.setdefault("MPLBACKEND", "Agg")
    script = "set -euo pipefail\n" + "\n".join(shlex.join(c) for c in cmds) + "\n"
    res = subprocess.run(
        ["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, f"{script}\nstdout:\n{res.stdout[-3000:]}\nstderr:\n{res.stderr}"
    return res.stdout


# -- the marks and the parser ------------------------------------------------------------------


def test_quick_starts_are_marked_and_every_bash_block_is_tested() -> None:
    text = README.read_text()
    blocks = marked_blocks(text)
    assert {k: v[0] for k, v in blocks.items()} == {
        "quickstart-sim": "bash",
        "quickstart-photos": "bash",
        "quickstart-cpp-cmake": "cmake",
        "quickstart-cpp-main": "cpp",
    }
    n_bash = sum(1 for m in FENCE.finditer(text) if m.group(1) == "bash")
    assert n_bash == sum(1 for lang, _ in blocks.values() if lang == "bash")


def test_block_parser() -> None:
    text = "x\n<!-- tested: a-b -->\n\n```bash\nkse one --x 1  # note\nkse two \\\n  --y\n```\n"
    (lang, body) = marked_blocks(text)["a-b"]
    assert lang == "bash"
    cmds = commands(body)
    assert cmds == [["kse", "one", "--x", "1"], ["kse", "two", "--y"]]
    assert with_flags(cmds, {"one": ["--z"], "two": []})[0] == ["kse", "one", "--x", "1", "--z"]
    with pytest.raises(AssertionError, match="without test settings"):
        with_flags(cmds, {"one": []})


# -- quick start 1: the built-in world -> Table I -----------------------------------------------


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_quickstart_sim(tmp_path: Path) -> None:
    cmds = commands(marked_blocks()["quickstart-sim"][1])
    assert [c[:2] for c in cmds] == [["kse", "demo"], ["cat", "runs/demo/table1.md"]]
    work = tmp_path / "work"
    work.mkdir()
    out = run_block(with_flags(cmds, SIM_FLAGS), work)
    table = (work / "runs" / "demo" / "table1.md").read_text()
    assert "| Row | Method |" in table and table.strip() in out
    rows = [line for line in table.splitlines() if re.match(r"\| \d+ \|", line)]
    assert [int(r.split("|")[1]) for r in rows] == list(range(1, len(rows) + 1))
    assert len(rows) >= 5
    assert any("regime corr." in r for r in rows)
    summary = json.loads((work / "runs" / "demo" / "summary.json").read_text())
    assert summary["recommended_row"] in {int(r.split("|")[1]) for r in rows}


# -- quick start 2: photos with GPS -> a track in evo -------------------------------------------


def _render_photos(photos: Path) -> dict[str, int]:
    """A map drive, a training, a held-out and a new drive of the same 160 m, rendered; one CSV
    each (path, timestamp, lat, lon, ...), as the README's photos/ folder."""
    from kse.frontend import LocalFrame, read_manifest, write_manifest
    from kse.sim import SimConfig, build_world
    from kse.sim.render import render_traversals

    world = build_world(SimConfig.load(profile="quick"))
    s0, s1 = 60.0, 220.0
    roles = {"ref_sunny": ("refs", 2, 0), "train_sunny": ("train", 3, 4),
             "val_sunny": ("val", 1, 4), "eval_sunny": ("new", 4, 4)}  # fmt: skip
    frames = {}
    for name, (_, stride, margin) in roles.items():
        s = world.traversal(name).s
        frames[name] = np.flatnonzero((s > s0 + margin) & (s < s1 - margin))[::stride]
    manifest = read_manifest(render_traversals(world, photos, list(roles), frames, progress=False))
    gps = LocalFrame(42.2936, -83.7134, 0.0)  # the drive's lat/lon as a GPS logger gives them
    for t in manifest.traversals:
        write_manifest(photos / f"{roles[t.name][0]}.csv", [t], frame=gps)
    return {roles[n][0]: len(f) for n, f in frames.items()}


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_quickstart_photos(tmp_path: Path) -> None:
    cmds = commands(marked_blocks()["quickstart-photos"][1])
    assert [c[:2] for c in cmds] == [
        ["kse", "index"], ["kse", "match"], ["kse", "match"], ["kse", "train"],
        ["kse", "export"], ["kse", "localize"], ["evo_traj", "tum"],
    ]  # fmt: skip
    work = tmp_path / "work"
    n = _render_photos(work / "photos")
    with (work / "photos" / "refs.csv").open() as fh:
        assert {"path", "timestamp", "lat", "lon"} <= set(next(csv.reader(fh)))
    out = run_block(with_flags(cmds, PHOTO_FLAGS), work)
    track = work / "track"
    assert f"track/track.tum: {n['new']} poses" in out  # the evo stand-in read every pose
    for name in ("track.csv", "track.tum", "track.geojson", "track.png", "fixes.csv"):
        assert (track / name).is_file(), name
    with (track / "track.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == n["new"]
    summary = json.loads((track / "summary.json").read_text())
    assert summary["images"] == n["new"]
    # the new drive's track follows its GPS (a short drive inside the map, good fixes)
    with (work / "photos" / "new.csv").open() as fh:
        gps = list(csv.DictReader(fh))
    lat = np.array([[float(r["lat"]), float(r["lon"])] for r in rows])
    want = np.array([[float(r["lat"]), float(r["lon"])] for r in gps])
    metres = np.hypot((lat[:, 0] - want[:, 0]) * 111_000, (lat[:, 1] - want[:, 1]) * 82_000)
    assert np.median(metres) < 10.0
    meta = kse.load_model(str(work / "kse_net.pt")).metadata
    assert meta.get("recalibration") is not None  # --calibrate-on dataset/ fitted one


# -- quick start 3: a C++ application -----------------------------------------------------------


def _cmake_lines(text: str) -> list[str]:
    lines = [re.sub(r"#.*", "", line).strip() for line in text.splitlines()]
    return [" ".join(line.split()) for line in lines if line]


def test_quickstart_cpp_cmake_is_the_consumer_project() -> None:
    readme = _cmake_lines(marked_blocks()["quickstart-cpp-cmake"][1])
    consumer = _cmake_lines((ROOT / "tests" / "consumer" / "CMakeLists.txt").read_text())
    # the README's application is the consumer's with the target and source renamed
    renamed = [line.replace("kse_consumer", "app") for line in consumer]
    for line in readme:
        if line.startswith("project("):
            continue  # the consumer's project name is its own
        assert line in renamed, f"README CMake line not in tests/consumer/CMakeLists.txt: {line}"
    assert "find_package(kse 0.1 REQUIRED)" in readme
    assert "target_link_libraries(app PRIVATE kse::kse)" in readme
    major, minor = (int(v) for v in kse.__version__.split(".")[:2])
    assert (major, minor) >= (0, 1)  # find_package(kse 0.1) accepts this version
    text = README.read_text()
    assert "cmake --install build --component cpp" in text
    assert "--component cpp" in (ROOT / "tests" / "consumer" / "run_consumer.cmake").read_text()


def test_quickstart_cpp_main_compiles_and_runs(tmp_path: Path) -> None:
    cxx = shutil.which(os.environ.get("CXX", "c++")) or shutil.which("g++")
    lib = ROOT / "build" / "libkse.a"
    eigen, opencv = Path("/usr/include/eigen3"), Path("/usr/include/opencv4")
    if cxx is None or not lib.is_file() or not eigen.is_dir() or not opencv.is_dir():
        pytest.skip("needs a C++ compiler, build/libkse.a, Eigen and OpenCV headers")
    src = tmp_path / "main.cc"
    src.write_text(marked_blocks()["quickstart-cpp-main"][1] + "\n")
    exe = tmp_path / "app"
    cmd = [cxx, "-std=c++17", "-O0", "-I", str(ROOT / "cpp" / "include"), "-I", str(eigen),
           "-I", str(opencv), str(src), str(lib), "-lopencv_imgproc", "-lopencv_core", "-o",
           str(exe)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    m = re.fullmatch(
        r"kse (\S+): condensed forward variance (\S+) m\^2, 99 % forward bound (\S+) m\n",
        run.stdout,
    )
    assert m, run.stdout
    assert m.group(1) == kse.__version__
    # the same mixture through the Python bindings gives the same numbers
    g = kse.Gmm2.from_params([[0.8, 0.3, 0.5, 0.1], [0.2, 3.0, 6.0, 0.0]])
    assert float(m.group(2)) == pytest.approx(g.condense().cov[1][1], rel=1e-5)
    assert float(m.group(3)) == pytest.approx(
        kse.tail_threshold(g.marginal([0.0, 1.0]), 0.005), rel=1e-5
    )


# -- links, the CLI table, licence, citation, changelog -----------------------------------------

LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.mark.parametrize("doc", ["README.md", "docs/results.md", "CHANGELOG.md"])
def test_relative_links_name_files_of_the_repository(doc: str) -> None:
    path = ROOT / doc
    text = path.read_text()
    assert ".." + "/shared" not in text and "/work/" not in text
    for target in LINK.findall(text):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        file = (path.parent / target.split("#")[0]).resolve()
        assert file.exists(), f"{doc}: link to {target}, which the repository does not hold"
        assert ROOT in file.parents, f"{doc}: link {target} leaves the repository"


def test_readme_is_a_guide_and_its_picture_is_a_result() -> None:
    text = README.read_text()
    assert 120 <= len(text.splitlines()) <= 210
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(pictures) == 1 and pictures[0].startswith("docs/results/")
    assert (ROOT / pictures[0]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    needed = ["pip install .", "make wheel", "make demo", "make test", "third_party_notes",
              "docs/dataset-format.md", "docs/design.md", "LICENSE", "CITATION.cff"]  # fmt: skip
    for item in needed:
        assert item in text, item


def test_cli_table_lists_every_command() -> None:
    from kse.cli import COMMANDS

    table = [line for line in README.read_text().splitlines() if line.startswith("| `kse")]
    listed = {name for line in table for name in re.findall(r"`kse ([a-z]+)", line)}
    assert set(COMMANDS) <= listed, set(COMMANDS) - listed


def test_results_keep_the_tables() -> None:
    text = (ROOT / "docs" / "results.md").read_text()
    for needed in ("make demo", "kse demo --scale paper", "3b88fc3", "61de0a6"):
        assert needed in text, needed
    # the demo's Table I (53 rows: rows 48-53 one Gaussian with the mixture update) and the
    # paper-scale run's (its 47, an older release), every row with all 18 columns
    table1 = [r for r in text.splitlines() if re.match(r"\| \d+ \| ", r) and r.count("|") == 19]
    assert [int(r.split("|")[1]) for r in table1] == list(range(1, 54)) + list(range(1, 48))


def test_license_is_the_apache_2_text() -> None:
    import hashlib
    import tomllib

    text = (ROOT / "LICENSE").read_text()
    assert text.lstrip().startswith("Apache License\n                           Version 2.0")
    # the text of https://www.apache.org/licenses/LICENSE-2.0.txt, byte for byte
    assert hashlib.sha256(text.encode()).hexdigest() == (
        "cfc7749b96f63bd31c3c42b5c471bf756814053e847c10f3eb003417bc523d30"
    )
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == {"text": "Apache-2.0"}


def test_citation_names_the_paper_and_kse() -> None:
    text = (ROOT / "CITATION.cff").read_text()
    assert re.search(r"^cff-version: 1\.2\.0$", text, re.M)
    assert re.search(r"^type: software$", text, re.M)
    assert re.search(r"^license: Apache-2\.0$", text, re.M)
    title = re.search(r"^preferred-citation:\n(?:  .*\n)*?  title: \"(.+)\"$", text, re.M)
    assert title, "CITATION.cff: preferred-citation has no title"
    assert f"*{title.group(1)}*" in README.read_text().replace("\n", " ")
    for name in ("family-names: Wu", "given-names: Qiyuan", "family-names: Campbell"):
        assert name in text


def test_changelog_keeps_a_changelog() -> None:
    text = (ROOT / "CHANGELOG.md").read_text()
    heads = re.findall(r"^## \[([^\]]+)\]", text, re.M)
    assert heads[0] == "Unreleased"
    versions = [tuple(int(v) for v in h.split(".")) for h in heads[1:]]
    assert all(re.fullmatch(r"\d+\.\d+\.\d+", h) for h in heads[1:])
    assert versions == sorted(versions, reverse=True) and len(versions) >= 2
    for section in re.split(r"^## ", text, flags=re.M)[1:]:
        kinds = re.findall(r"^### (\w+)", section, re.M)
        assert kinds and set(kinds) <= {"Added", "Changed", "Deprecated", "Removed", "Fixed",
                                        "Security"}  # fmt: skip
