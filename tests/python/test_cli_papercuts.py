# SPDX-License-Identifier: Apache-2.0
"""The papercuts of issue 33 (and issue 27's "say why"), each through the CLI: the ROS 2 bag's
file carries the bag's name; warnings are one line each, once, after the progress bars;
``--images DIR`` alone is a folder of geotagged photos in kse index, match and localize; a
traversal without fixes says why (stderr and match_summary.json); ``--help`` fits a screen
with the defaults shown."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from PIL import Image

from kse.cli import main as kse_main

ORIGIN = (42.2936, -83.7134)
STEP_DEG = 4e-5  # about 3.3 m of longitude between neighbouring photos
CROP, STRIDE = 160, 120  # the photos are 160 x 120 crops of one texture, 120 px apart


def _texture(seed: int, h: int = 120, w: int = 1600) -> np.ndarray:
    """A grey texture with structure at three scales (SIFT finds hundreds of keypoints)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (3, 9, 27):
        noise = rng.normal(size=(h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(noise, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)[:h, :w]
    return ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)


def _dms(deg: float) -> tuple[float, float, float]:
    d = abs(deg)
    m = (d - int(d)) * 60
    return float(int(d)), float(int(m)), round((m - int(m)) * 60, 6)


def _geotagged(path: Path, gray: np.ndarray, lat: float, lon: float, second: int) -> None:
    """A JPEG with EXIF GPS (degrees/minutes/seconds) and DateTimeOriginal."""
    ex = Image.Exif()
    gps = ex.get_ifd(0x8825)
    gps[1], gps[2] = ("N" if lat >= 0 else "S"), _dms(lat)
    gps[3], gps[4] = ("E" if lon >= 0 else "W"), _dms(lon)
    ex.get_ifd(0x8769)[0x9003] = f"2024:06:01 10:00:{second:02d}"
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(gray).convert("RGB").save(path, "JPEG", quality=95, exif=ex)


def _photo_folder(folder: Path, tex: np.ndarray, n: int, shift: int = 0, noise: float = 0.0):
    rng = np.random.default_rng(7)
    for i in range(n):
        crop = tex[:, STRIDE * i + shift : STRIDE * i + shift + CROP].astype(np.float32)
        crop = np.clip(crop + rng.normal(0, noise, crop.shape), 0, 255).astype(np.uint8)
        _geotagged(folder / f"{i:03d}.jpg", crop, ORIGIN[0], ORIGIN[1] + STEP_DEG * i, i)
    return folder


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Geotagged reference photos along a street, query photos of the same places (shifted
    a few pixels, noisier) and an index built from the reference folder alone."""
    root = tmp_path_factory.mktemp("photos")
    tex = _texture(5)
    refs = _photo_folder(root / "refs", tex, 10)
    queries = _photo_folder(root / "queries", tex, 6, shift=4, noise=3.0)
    idx = root / "idx"
    rc = kse_main(["index", "--images", str(refs), "--out", str(idx), "--clusters", "8",
                   "--pca", "0", "--no-progress", "--jobs", "1"])  # fmt: skip
    assert rc == 0
    return {"root": root, "refs": refs, "queries": queries, "idx": idx}


def _kse(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """The CLI in its own interpreter, as a user runs it (stderr as the terminal gets it)."""
    e = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "kse", *argv], capture_output=True, text=True,
                          timeout=300, env=e)  # fmt: skip


# -- 1. the ROS 2 bag's file name ------------------------------------------------------------


def _check_bag(bag: Path) -> dict[str, int]:
    """The bag folder holds metadata.yaml and <basename>_0.db3, listed under that name, no
    dotfile (here or beside it); rosbags reads it back. Returns the message count per topic."""
    from rosbags.rosbag2 import Reader
    from ruamel.yaml import YAML

    name = f"{bag.name}_0.db3"
    assert sorted(p.name for p in bag.iterdir()) == sorted([name, "metadata.yaml"])
    assert not [p for p in bag.parent.iterdir() if p.name.startswith(".")]
    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == [name]
    assert [f["path"] for f in info["files"]] == [name]
    with sqlite3.connect(bag / name) as db:  # the copy of the metadata inside the file
        (inner,) = db.execute("SELECT metadata FROM metadata").fetchone()
    assert YAML(typ="safe").load(inner)["relative_file_paths"] == [name]
    counts: dict[str, int] = {}
    with Reader(bag) as r:  # read back by its final name (metadata.yaml lists it)
        for conn, _, _ in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def test_rosbag_file_carries_the_bag_name(tmp_path: Path) -> None:
    rows = ["t,x,y,w0,sx0,sy0,rho0"] + [f"{i},{2.0 * i},{0.1 * i},1,1.5,2.5,0" for i in range(12)]
    (tmp_path / "in.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "runs"
    out.mkdir()
    bag = out / "drive_42"
    args = ["track", str(tmp_path / "in.csv"), str(tmp_path / "o.csv"), "--filter", "spf"]
    assert kse_main([*args, "--rosbag", str(bag)]) == 0
    track = np.genfromtxt(tmp_path / "o.csv", delimiter=",", names=True)
    n = int(np.sum(track["initialized"] > 0))
    assert n > 0 and _check_bag(bag) == {"/kse/pose": n}
    # written again (replaced in place), and given with a trailing slash: the same name
    assert kse_main([*args, "--rosbag", str(bag) + os.sep]) == 0
    assert _check_bag(bag) == {"/kse/pose": n}


# -- 2. warnings: one line each, once, after the progress bars ---------------------------------


def _png_manifest(folder: Path) -> Path:
    """Eight PNG crops and a kse manifest of them (no label maps anywhere)."""
    tex = _texture(11)
    rows = ["path,timestamp,lat,lon"]
    for i in range(8):
        cv2.imwrite(str(folder / f"{i:02d}.png"), tex[:, STRIDE * i : STRIDE * i + CROP])
        rows.append(f"{i:02d}.png,{i},{ORIGIN[0]},{ORIGIN[1] + STEP_DEG * i}")
    (folder / "refs.csv").write_text("\n".join(rows) + "\n")
    return folder / "refs.csv"


LABELS_WARNING = (
    "kse index: warning: no semantic labels (give --segmenter MODEL.pt or --labels DIR): "
    "keypoint classes are 255 'unknown'"
)


def test_warnings_are_one_line_each_once_after_the_bars(tmp_path: Path) -> None:
    csv = _png_manifest(tmp_path)
    # progress bars on (tqdm writes them to stderr), two jobs: two threads may warn
    run = _kse("index", "--manifest", str(csv), "--out", str(tmp_path / "i"), "--clusters", "4",
               "--jobs", "2")  # fmt: skip
    assert run.returncode == 0, run.stderr
    lines = run.stderr.replace("\r", "\n").splitlines()
    warned = [s for s in lines if "warning" in s.lower()]
    assert warned == [
        LABELS_WARNING,
        "kse index: warning: VLAD: pca_dim 256 reduced to 7: only 8 reference images (the VLADs "
        "of n images span at most n - 1 dimensions)",
    ]
    assert "UserWarning" not in run.stderr and ".py:" not in run.stderr
    assert "labels.labels(" not in run.stderr  # no source line
    bars = [i for i, s in enumerate(lines) if "index:" in s and "%|" in s]
    assert bars and max(bars) < lines.index(LABELS_WARNING)  # after the last bar
    # --debug: Python's own form, with the file and line
    dbg = _kse("--debug", "index", "--manifest", str(csv), "--out", str(tmp_path / "j"),
               "--clusters", "4", "--no-progress")  # fmt: skip
    assert dbg.returncode == 0, dbg.stderr
    assert "UserWarning: no semantic labels" in dbg.stderr and "index.py:" in dbg.stderr
    assert "kse index: warning:" not in dbg.stderr


def test_warnings_come_before_an_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import warnings

    import kse.cli.track as track

    def warn_then_fail(args: object) -> int:
        for _ in range(3):
            warnings.warn("a thing\n  to know", UserWarning, stacklevel=1)
        raise ValueError("--level: bad")

    mp = pytest.MonkeyPatch()
    mp.setattr(track, "_run", warn_then_fail)
    try:
        assert kse_main(["track", "a.csv", "b.csv"]) == 2
    finally:
        mp.undo()
    assert capsys.readouterr().err.splitlines() == [
        "kse track: warning: a thing to know",
        "kse track: error: --level: bad",
    ]


# -- 3. --images alone: a folder of geotagged photos, in every command -------------------------


def test_images_alone_is_a_geotagged_folder_everywhere(
    photos: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from kse.frontend.index import ReferenceIndex
    from kse.io.dataset import Dataset

    idx = ReferenceIndex.load(photos["idx"])
    assert len(idx) == 10 and idx.frame is not None  # kse index --images (the fixture)
    out = tmp_path / "ds"
    rc = kse_main(["match", "--index", str(photos["idx"]), "--images", str(photos["queries"]),
                   "--out", str(out), "--min-inliers", "8", "--no-progress",
                   "--jobs", "1"])  # fmt: skip
    assert rc == 0
    tr = Dataset.open(out).load("queries")
    assert len(tr) == 6 and np.all(np.isfinite(tr.fix_xy))
    assert np.hypot(*(tr.fix_xy - tr.gt_xy).T).max() < 1.0  # each its own place
    # neither --images nor --manifest: the error says what to pass
    no_input = (["index", "--out", str(tmp_path / "x")],
                ["match", "--index", str(photos["idx"]), "--out", str(tmp_path / "y")])  # fmt: skip
    for cmd in no_input:
        capsys.readouterr()
        assert kse_main(cmd) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"kse {cmd[0]}: error: give --images DIR ")
        assert "--manifest CSV" in err[0]
    # a folder layout named with --images alone: --manifest is where a dataset goes
    assert kse_main(["index", "--images", str(photos["refs"]), "--layout", "vpr",
                     "--out", str(tmp_path / "z")]) == 2  # fmt: skip
    assert "--layout vpr reads --manifest" in capsys.readouterr().err


def _tiny_model(path: Path) -> Path:
    import torch

    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model

    torch.manual_seed(0)
    return export_model(KseNet(ModelConfig(k=2, len=64, point_widths=(8,), head_widths=(8,))), path)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_localize_images_alone_and_its_rosbag(
    photos: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """kse localize --images: the geotagged folder as in kse index / kse match (its GPS is the
    ground truth: d_err in the summary), and the ROS 2 bag named after its folder."""
    model = _tiny_model(tmp_path / "net.pt")
    out, bag = tmp_path / "loc", tmp_path / "bags" / "street"
    common = ["localize", "--index", str(photos["idx"]), "--model", str(model), "--no-progress",
              "--jobs", "1"]  # fmt: skip
    rc = kse_main([*common, "--images", str(photos["queries"]), "--out", str(out),
                   "--min-inliers", "8", "--rosbag", str(bag)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert "no_fix_diagnosis" not in summary  # every query got a fix
    fixes = np.genfromtxt(out / "fixes.csv", delimiter=",", names=True, dtype=None,
                          encoding="utf-8")  # fmt: skip
    assert len(fixes) == 6
    assert any("d_err" in k for k in summary), summary  # the EXIF GPS is the ground truth
    assert _check_bag(bag)["/kse/fix"] == 6
    # neither --images nor --manifest
    capsys.readouterr()
    assert kse_main([*common, "--out", str(tmp_path / "none")]) == 2
    assert "error: give --images DIR" in capsys.readouterr().err
    # no query gets a fix: the error line says why
    rc = kse_main([*common, "--images", str(photos["queries"]), "--out", str(tmp_path / "nf"),
                   "--min-inliers", "100000"])  # fmt: skip
    err = capsys.readouterr().err.splitlines()
    assert rc == 2 and [s for s in err if "warning" not in s] == err[-1:], err
    assert err[-1].startswith(
        "kse localize: error: no fix for any of the 6 queries: images 160x120"
    )
    assert "against --min-inliers 100000: try --min-inliers " in err[-1]


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_localize_with_the_scale_bank(
    photos: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """kse localize --noise-scale bank: the track is run_track_bank's on the fixes and mixtures
    it writes, the summary gives the bank's scale; kse follow refuses the bank (it is online)."""
    from kse.track.bank import run_track_bank

    model = _tiny_model(tmp_path / "net.pt")
    out = tmp_path / "loc"
    rc = kse_main(["localize", "--index", str(photos["idx"]), "--model", str(model),
                   "--no-progress", "--jobs", "1", "--images", str(photos["queries"]), "--out",
                   str(out), "--min-inliers", "8", "--noise-scale", "bank"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    assert "a bank of 9 filters over the fixes' sigma scale" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    fx = np.genfromtxt(out / "fixes.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    mx = np.loadtxt(out / "mixtures.csv", delimiter=",", skiprows=1)
    t = mx[:, 0]
    fixes = np.c_[fx["x"], fx["y"]].astype(float)
    mix = mx[:, 1:].reshape(len(t), -1, 4)
    b = run_track_bank(t, fixes, mix)
    tr = np.genfromtxt(out / "track.csv", delimiter=",", names=True)
    ok = b.initialized
    np.testing.assert_allclose(np.c_[tr["x"], tr["y"]][ok], b.states[ok, :2], atol=1e-6)
    assert summary["noise_scale_final"] == pytest.approx(b.noise_scale[b.has_fix][-1], rel=1e-6)
    rc = kse_main(["follow", "--index", str(photos["idx"]), "--model", str(model),
                   "--noise-scale", "bank"])  # fmt: skip
    assert rc == 2 and "--noise-scale bank: the scale bank runs over a whole drive" in (
        capsys.readouterr().err
    )


def test_localize_plain_folder_without_gps_runs_at_fps(
    photos: dict[str, Path], tmp_path: Path
) -> None:
    """A folder of images without EXIF GPS still localises: file order at --fps, no ground
    truth (the meaning of --images is the same; the GPS is optional for queries)."""
    plain = tmp_path / "plain"
    plain.mkdir()
    for f in sorted(photos["queries"].glob("*.jpg"))[:3]:
        cv2.imwrite(str(plain / (f.stem + ".png")), cv2.imread(str(f)))
    model = _tiny_model(tmp_path / "net.pt")
    rc = kse_main(["localize", "--index", str(photos["idx"]), "--model", str(model),
                   "--images", str(plain), "--out", str(tmp_path / "o"), "--fps", "2",
                   "--min-inliers", "8", "--no-progress", "--jobs", "1"])  # fmt: skip
    assert rc == 0
    t = np.genfromtxt(tmp_path / "o" / "fixes.csv", delimiter=",", names=True)["t"]
    np.testing.assert_allclose(t, [0.0, 0.5, 1.0])


# -- 4. no fix: say why ----------------------------------------------------------------------


def test_match_without_fixes_says_why(
    photos: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    rc = kse_main(["match", "--index", str(photos["idx"]), "--images", str(photos["queries"]),
                   "--out", str(out), "--min-inliers", "100000", "--no-progress",
                   "--jobs", "1"])  # fmt: skip
    assert rc == 0
    cap = capsys.readouterr()
    assert "median |fix - GPS| -" not in cap.out
    assert "kse match: queries: 6 queries, no fix for any" in cap.out.splitlines()
    why = [s for s in cap.err.splitlines() if "no fix" in s]
    assert len(why) == 1, cap.err
    line = why[0]
    assert line.startswith(
        "kse match: queries: no fix for any of the 6 queries: images 160x120 px;"
    )
    assert "keypoints per image median " in line and "(queries)" in line
    assert "verified inliers of the best candidate median " in line
    assert "against --min-inliers 100000: try --min-inliers " in line
    diag = json.loads((out / "match_summary.json").read_text())["traversals"]["queries"][
        "no_fix_diagnosis"
    ]
    assert diag["line"] == line.removeprefix("kse match: queries: ")
    assert diag["n_queries"] == 6 and diag["no_fix"] == 6 and diag["min_inliers"] == 100000
    assert diag["image_size_median"] == [160, 120] and diag["keypoints_query_median"] > 50
    assert 8 <= diag["best_inliers_median"] <= diag["best_inliers_max"] < 100000
    assert diag["try"].startswith(f"try --min-inliers {int(diag['best_inliers_median'])} ")
    # with fixes for every query the summary holds no diagnosis, and no line is printed
    rc = kse_main(["match", "--index", str(photos["idx"]), "--images", str(photos["queries"]),
                   "--out", str(tmp_path / "ok"), "--min-inliers", "8",
                   "--no-progress"])  # fmt: skip
    assert rc == 0 and "no fix for" not in capsys.readouterr().err
    ok = json.loads((tmp_path / "ok" / "match_summary.json").read_text())
    assert ok["traversals"]["queries"]["no_fix_diagnosis"] is None


class _Index:
    def __init__(self, n_kp: list[int]) -> None:
        self.n_kp = n_kp

    def features(self, j: int) -> Any:
        return SimpleNamespace(keypoints=np.zeros((self.n_kp[j], 2)))


def _results(ref: list[int], inliers: list[int], size: tuple[int, int] = (160, 120)) -> Any:
    n = len(ref)
    cand = np.array([[i % 3, (i + 1) % 3] for i in range(n)], np.int64)
    cand_inl = np.array([[v, 0] for v in inliers], np.int64)
    return SimpleNamespace(
        ref=np.array(ref), n_inliers=np.array(inliers), image_size=np.tile(size, (n, 1)),
        cand_ref=cand, cand_inliers=cand_inl,
    )  # fmt: skip


def test_no_fix_diagnosis_many_and_few() -> None:
    from kse.app.nofix import no_fix_diagnosis

    index = _Index([300, 500, 700])
    # 3 of 4 without a fix: diagnosed (the many-no-fix case), medians over those 3
    d = no_fix_diagnosis(index, _results([-1, -1, 2, -1], [4, 10, 40, 12]), 25, True, [200, 400])
    assert d is not None and d["no_fix"] == 3 and d["n_queries"] == 4
    assert d["line"].startswith("no fix for 3 of the 4 queries: images 160x120 px;")
    # their best candidates are references 0, 1, 0: each counted once, (300 + 500) / 2
    assert "median 300 (queries), 400 (their best references)" in d["line"]
    assert d["best_inliers_median"] == 10 and d["best_inliers_max"] == 12
    assert d["try"].startswith("try --min-inliers 10 ")
    # 1 of 4: not many, no diagnosis
    assert no_fix_diagnosis(index, _results([0, -1, 2, 1], [30, 3, 40, 50]), 25) is None
    # nothing matched at all: the threshold is not the flag to try
    d = no_fix_diagnosis(index, _results([-1, -1], [0, 0], (640, 480)), 25, False)
    assert d is not None and "raw matches of the best candidate median 0, max 0" in d["line"]
    assert "images 640x480 px" in d["line"] and "--min-inliers" not in d["try"]
    with pytest.raises(ValueError, match="many: must be in"):
        no_fix_diagnosis(index, _results([-1], [0]), 25, many=0.0)
    with pytest.raises(ValueError, match="min_inliers: must be >= 0"):
        no_fix_diagnosis(index, _results([-1], [0]), -1)


# -- 5. --help fits a screen, defaults shown ---------------------------------------------------


@pytest.mark.parametrize("command", ["index", "match", "localize"])
def test_help_fits_a_screen_with_defaults_and_groups(command: str) -> None:
    run = _kse(command, "--help", env={"COLUMNS": "80"})
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert len(lines) <= 62, run.stdout
    assert max(len(s) for s in lines) <= 100
    text = run.stdout
    titles = ["dataset layouts of --manifest", "performance:"]
    if command != "index":
        titles.append("verification of each candidate pair")
        assert "(default: 10)" in text and "(default: magsac)" in text  # --top-n, --verify
    if command != "match":
        titles.append("outputs:" if command == "localize" else "global descriptors")
    for title in titles:
        assert title in text
    # the common flags first: --images and --manifest before any group
    first_group = min(text.index(t) for t in titles)
    assert text.index("--images DIR") < first_group and text.index("--manifest PATH") < first_group
    if command == "localize":
        flat = " ".join(text.split())  # the help may wrap a default onto the next line
        gating = flat[flat.index("--gating NAME") :][:90]
        assert "(default: mixture_chi2)" in gating  # the recommended configuration
        assert "(default: gsf)" in text and "(default: 0.01)" in text
        assert text.index("--gating") < first_group
