# SPDX-License-Identifier: Apache-2.0
"""``kse match --engine`` (query shards, kse.frontend.query_shards) and ``kse localize --engine``
(one drive per task) in this process and on a local Ray cluster: the files of serial, one and
two workers are byte-identical to those of the command without --engine; a rerun runs no task;
a killed driver resumes; an error names its shard and image (docs/scale-out.md). Oracles: the
SHA-256 of every file the command writes without --engine, counts of the tasks that ran."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ray import cloudpickle

import kse.app.engines as engines
from kse.app.engines import RayEngine
from kse.cli import main as kse_main
from kse.frontend import PngLabels, SiftExtractor, VladConfig, build_index, read_manifest
from kse.frontend.manifest import write_manifest
from kse.frontend.query_shards import match_sharded
from kse.frontend.shards import SHARD_DIR, SerialEngine, ShardError
from kse.sim import SimConfig, build_world
from kse.sim.render import render_traversals

# the label sources below travel to the workers by value (this module is not on their path)
cloudpickle.register_pickle_by_value(sys.modules[__name__])

QUERIES = {"eval_sunny": 5, "eval_night": 3}  # images per query traversal (drive)
SHARD = 2  # query shards of 2, 2, 1 and 2, 1 images


def _hashes(folder: Path, skip: str | None = None) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and (skip is None or p.relative_to(folder).parts[0] != skip)
    }


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """12 rendered 320x200 references and two short query drives, their index, a tiny KSE-Net,
    one manifest per drive, and the outputs of kse match / kse localize without --engine."""
    import torch

    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model

    out = tmp_path_factory.mktemp("scale_queries")
    w = build_world(SimConfig.load(profile="quick"))
    ref = w.traversal("ref_sunny")
    frames = {"ref_sunny": np.flatnonzero((ref.s > 60) & (ref.s < 100))[::2][:12]}
    for name, n in QUERIES.items():
        p = w.traversal(name)
        frames[name] = np.flatnonzero((p.s > 66) & (p.s < 94))[::5][:n]
    mf = render_traversals(w, out, list(frames), frames, (320, 200), progress=False)
    m = read_manifest(mf)
    labels = PngLabels(out / "labels")
    vlad = VladConfig(n_clusters=8, pca_dim=8, max_train_descriptors=2000)
    extractor = SiftExtractor(max_keypoints=300, resize_min=None)
    build_index(m, out / "index", extractor, labels, vlad, progress=False).close()
    torch.manual_seed(0)
    cfg = ModelConfig(k=2, len=64, point_widths=(8, 16), head_widths=(8,))
    model = export_model(KseNet(cfg), out / "net.pt")
    drives = {}
    for q in m.select("query"):
        write_manifest(out / f"{q.name}.csv", [q])
        drives[q.name] = out / f"{q.name}.csv"
    d = {"out": out, "m": m, "model": model, "drives": drives}
    assert _match(d, out / "ds") == 0
    for name, csv in drives.items():
        assert _localize(d, out / "loc" / name, csv) == 0
    d["ds"] = _hashes(out / "ds")
    d["loc"] = {name: _hashes(out / "loc" / name) for name in drives}
    return d


def _match(d: dict[str, Any], dest: Path, *extra: str) -> int:
    return kse_main(
        ["match", "--index", str(d["out"] / "index"), "--manifest", str(d["m"].source),
         "--out", str(dest), "--labels", str(d["out"] / "labels"), "--top-n", "3",
         "--no-progress", *extra]
    )  # fmt: skip


def _localize(d: dict[str, Any], dest: Path, manifest: Path, *extra: str) -> int:
    return kse_main(
        ["localize", "--index", str(d["out"] / "index"), "--manifest", str(manifest),
         "--images", str(d["out"]), "--model", str(d["model"]), "--out", str(dest),
         "--labels", str(d["out"] / "labels"), "--top-n", "3", "--min-inliers", "8",
         "--no-progress", *extra]
    )  # fmt: skip


class _Engines:
    """make_engine("ray") as RayEngine(max_in_flight=workers); keeps the engines made."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.made: list[Any] = []

    def __call__(self, name: str, address: str | None = None, progress: bool = True) -> Any:
        e = RayEngine(max_in_flight=self.workers, progress=False) if name == "ray" else (
            SerialEngine(progress=False)
        )  # fmt: skip
        self.made.append(e)
        return e


def test_match_on_every_engine_writes_the_same_bytes(
    cluster: Any, world: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    assert _match(world, tmp_path / "s", "--engine", "serial", "--shard-size", str(SHARD)) == 0
    assert "query shard tasks run: 5 of 5" in capsys.readouterr().out
    serial = _hashes(tmp_path / "s")
    assert {k: v for k, v in serial.items() if not k.startswith(SHARD_DIR)} == world["ds"]
    assert len([k for k in serial if k.endswith(".npz")]) == 5
    for workers in (1, 2):
        made = _Engines(workers)
        monkeypatch.setattr(engines, "make_engine", made)
        dest = tmp_path / f"w{workers}"
        assert _match(world, dest, "--engine", "ray", "--shard-size", str(SHARD)) == 0
        assert made.made[0].executed == {"queries": 5}
        assert _hashes(dest) == serial  # every file, shards too
        assert all(set(t.values()) == {1} for t in made.made[0].threads)
        # a rerun runs no task and writes the same dataset
        assert _match(world, dest, "--engine", "ray", "--shard-size", str(SHARD)) == 0
        assert made.made[1].executed == {}
        assert _hashes(dest) == serial


def test_match_a_touched_image_reruns_its_shard(
    world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ("--engine", "serial", "--shard-size", "3")
    assert _match(world, tmp_path / "s", *args) == 0
    assert "query shard tasks run: 3 of 3" in capsys.readouterr().out
    q = world["m"].select("query")[0]
    img = world["m"].resolve(q.paths[4])
    st = img.stat()
    try:
        os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
        assert _match(world, tmp_path / "s", *args) == 0
        assert "query shard tasks run: 1 of 3" in capsys.readouterr().out
    finally:
        os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns))
    got = _hashes(tmp_path / "s", skip=SHARD_DIR)
    assert got == world["ds"]  # and shards of 3 give the bytes of shards of 2


class KillOnce(PngLabels):
    """PNG labels that SIGKILL their process at one image, the first time only (a marker)."""

    def __init__(self, root: Path, at: str, marker: Path) -> None:
        super().__init__(root)
        self.at, self.marker = at, str(marker)

    def labels(self, image: np.ndarray, rel_path: str) -> np.ndarray:
        if rel_path == self.at and not os.path.exists(self.marker):
            Path(self.marker).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return super().labels(image, rel_path)


class FailAt(PngLabels):
    """PNG labels that raise at one image and count the attempts in a file."""

    def __init__(self, root: Path, at: str, log: Path) -> None:
        super().__init__(root)
        self.at, self.log = at, str(log)

    def labels(self, image: np.ndarray, rel_path: str) -> np.ndarray:
        if rel_path == self.at:
            with open(self.log, "a") as fh:
                fh.write("attempt\n")
            raise ValueError("label map is broken")
        return super().labels(image, rel_path)


_KILLED_CLI = """
import sys
from ray import cloudpickle
import kse.cli.frontend as f
labels = cloudpickle.loads(bytes.fromhex(sys.argv[1]))
f.label_source = lambda args: labels
from kse.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _killed(labels: Any, argv: list[str]) -> None:
    """Run ``kse ARGV`` in a process whose label source is ``labels``; it must die by SIGKILL."""
    hexed = cloudpickle.dumps(labels).hex()
    run = subprocess.run(
        [sys.executable, "-c", _KILLED_CLI, hexed, *argv], capture_output=True, text=True
    )
    assert run.returncode == -signal.SIGKILL, run.stderr


def test_match_a_killed_driver_resumes(
    cluster: Any, world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A serial kse match SIGKILLed in the second shard of eval_night, resumed on the cluster."""
    q = [t for t in world["m"].select("query") if t.name == "eval_night"][0]
    labels = KillOnce(world["out"] / "labels", q.paths[2], tmp_path / "killed")
    argv = ["match", "--index", str(world["out"] / "index"), "--manifest",
            str(world["m"].source), "--out", str(tmp_path / "ds"), "--top-n", "3",
            "--labels", str(world["out"] / "labels"), "--no-progress", "--engine", "serial",
            "--shard-size", str(SHARD)]  # fmt: skip
    _killed(labels, argv)
    shards = tmp_path / "ds" / SHARD_DIR
    done = sorted(p.relative_to(shards).as_posix() for p in shards.rglob("queries_*.json"))
    want = [f"eval_sunny/queries_00000000{i}.json" for i in (0, 2, 4)]
    assert done == sorted([*want, "eval_night/queries_000000000.json"])
    assert not list(shards.rglob("*.tmp"))
    assert _match(world, tmp_path / "ds", "--engine", "ray", "--shard-size", str(SHARD)) == 0
    assert "query shard tasks run: 1 of 5" in capsys.readouterr().out
    assert _hashes(tmp_path / "ds", skip=SHARD_DIR) == world["ds"]


def test_match_an_error_names_the_shard_and_image_and_is_not_retried(
    cluster: Any, world: dict[str, Any], tmp_path: Path
) -> None:
    from kse.frontend import ReferenceIndex

    m = world["m"]
    q = m.select("query")[0]
    labels = FailAt(world["out"] / "labels", q.paths[3], tmp_path / "attempts")
    idx = ReferenceIndex.load(world["out"] / "index")
    with pytest.raises(ShardError) as err:
        match_sharded(
            idx, m.select("query"), m.root, tmp_path / "ds", RayEngine(max_in_flight=2,
            progress=False), SHARD, labels=labels, top_n=3,
        )  # fmt: skip
    msg = str(err.value)
    assert f"shard {q.name}/queries_000000002 (images 2..3): image {q.paths[3]}" in msg, msg
    assert "label map is broken" in msg
    assert (tmp_path / "attempts").read_text() == "attempt\n"  # once: not retried
    assert not (tmp_path / "ds" / SHARD_DIR / q.name / "queries_000000002.npz").exists()
    with pytest.raises(ValueError, match=r"shard_size: must be >= 1, got 0"):
        match_sharded(idx, m.select("query"), m.root, tmp_path / "ds", None, 0)
    idx.close()


def test_localize_drives_on_every_engine_write_the_same_bytes(
    cluster: Any, world: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    src = world["m"].source  # both drives in one manifest: one task each
    assert _localize(world, tmp_path / "s", src, "--engine", "serial") == 0
    assert "drive tasks run: 2 of 2" in capsys.readouterr().out
    for name, want in world["loc"].items():
        assert _hashes(tmp_path / "s" / name) == want
    for workers in (1, 2):
        made = _Engines(workers)
        monkeypatch.setattr(engines, "make_engine", made)
        dest = tmp_path / f"w{workers}"
        assert _localize(world, dest, src, "--engine", "ray") == 0
        assert made.made[0].executed == {"drives": 2}
        assert _hashes(dest) == _hashes(tmp_path / "s")  # the drives' listings too
        assert _localize(world, dest, src, "--engine", "ray") == 0  # a rerun: no task
        assert made.made[1].executed == {}
    # a drive whose outputs were removed runs again, alone
    monkeypatch.undo()
    (tmp_path / "s" / "eval_night" / "track.csv").unlink()
    assert _localize(world, tmp_path / "s", src, "--engine", "serial") == 0
    assert "drive tasks run: 1 of 2" in capsys.readouterr().out
    assert _hashes(tmp_path / "s" / "eval_night") == world["loc"]["eval_night"]


def test_localize_a_killed_driver_resumes_and_errors_name_the_drive(
    cluster: Any, world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = world["m"].source
    night = [t for t in world["m"].select("query") if t.name == "eval_night"][0]
    labels = KillOnce(world["out"] / "labels", night.paths[1], tmp_path / "killed")
    argv = ["localize", "--index", str(world["out"] / "index"), "--manifest", str(src),
            "--images", str(world["out"]), "--model", str(world["model"]), "--out",
            str(tmp_path / "loc"), "--labels", str(world["out"] / "labels"), "--top-n", "3",
            "--min-inliers", "8", "--no-progress", "--engine", "serial"]  # fmt: skip
    _killed(labels, argv)  # eval_sunny (the first drive) finished, eval_night killed
    assert sorted(p.name for p in (tmp_path / "loc" / SHARD_DIR).glob("*.json")) == [
        "drive_eval_sunny.json"
    ]
    assert _localize(world, tmp_path / "loc", src, "--engine", "ray") == 0
    assert "drive tasks run: 1 of 2" in capsys.readouterr().out
    for name, want in world["loc"].items():
        assert _hashes(tmp_path / "loc" / name) == want
    # an image that fails in a drive task: the drive and the image, one line
    bad = world["m"].resolve(night.paths[2])
    data = bad.read_bytes()
    try:
        bad.write_bytes(data[:-40])
        assert _localize(world, tmp_path / "bad", src, "--engine", "ray") == 2
    finally:
        bad.write_bytes(data)
    err = capsys.readouterr().err
    assert f"drive eval_night (images 0..2): image {night.paths[2]}" in err, err


def test_bad_engine_arguments_name_the_argument(
    world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = world["m"].source
    cases = [
        (_match, ("--address", "auto"), "--address and --shard-size: only with --engine"),
        (_match, ("--engine", "serial", "--shard-size", "0"), "--shard-size: must be >= 1"),
        (_match, ("--engine", "serial", "--export-hloc", str(tmp_path / "h")),
         "--export-hloc: not with --engine"),
    ]  # fmt: skip
    for fn, extra, want in cases:
        assert fn(world, tmp_path / "x", *extra) == 2
        assert want in capsys.readouterr().err
    for extra, want in [
        (("--address", "auto"), "--address: only with --engine"),
        (("--engine", "serial", "--rosbag", str(tmp_path / "b")), "--rosbag: not with --engine"),
    ]:
        assert _localize(world, tmp_path / "y", src, *extra) == 2
        assert want in capsys.readouterr().err


def test_a_folder_without_gps_is_one_drive_per_sub_folder(
    world: dict[str, Any], tmp_path: Path
) -> None:
    import argparse
    import shutil

    from kse.cli.frontend import _folder_drives

    q = world["m"].select("query")[0]
    for sub, k in (("a", 2), ("b/deeper", 1)):
        (tmp_path / "drives" / sub).mkdir(parents=True)
        for p in q.paths[:k]:
            shutil.copy(world["m"].resolve(p), tmp_path / "drives" / sub / Path(p).name)
    args = argparse.Namespace(images=str(tmp_path / "drives"), fps=5.0)
    drives = _folder_drives(args, None)
    assert [n for n, _ in drives] == ["a", "b"]
    assert [len(d.paths) for _, d in drives] == [2, 1]
    np.testing.assert_allclose(drives[0][1].t, [0.0, 0.2])
    assert drives[1][1].paths == [f"deeper/{Path(q.paths[0]).name}"]
    one = argparse.Namespace(images=str(tmp_path / "drives" / "a"), fps=5.0)
    assert [n for n, _ in _folder_drives(one, None)] == ["a"]  # no sub-folder: itself
    shutil.copy(world["m"].resolve(q.paths[0]), tmp_path / "drives" / "loose.png")
    with pytest.raises(ValueError, match=r"--images: .* holds images \(loose\.png"):
        _folder_drives(args, None)


def test_match_a_changed_fix_rule_reruns_every_shard(
    world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--fix-rule is part of every shard's key (the decision is in the shard's results): the
    count rule after the distinct one reruns all 3 shards, and its dataset equals the one kse
    match writes without --engine under the count rule."""
    args = ("--engine", "serial", "--shard-size", "3")
    assert _match(world, tmp_path / "s", *args) == 0
    assert "query shard tasks run: 3 of 3" in capsys.readouterr().out
    assert _match(world, tmp_path / "s", *args, "--fix-rule", "count") == 0
    assert "query shard tasks run: 3 of 3" in capsys.readouterr().out
    assert _match(world, tmp_path / "plain", "--fix-rule", "count") == 0
    sharded = {k: v for k, v in _hashes(tmp_path / "s").items() if not k.startswith(SHARD_DIR)}
    assert sharded == _hashes(tmp_path / "plain")
