# SPDX-License-Identifier: Apache-2.0
"""The reference index built in shards (kse.frontend.shards) in this process and on a local Ray
cluster (kse.app.engines): byte-identical files for serial, one and two workers; a worker
SIGKILLed mid-shard, a killed driver, a changed setting or input, an image that fails, workers
without kse's core or with another version (docs/scale-out.md). Oracles: the serial build's
file hashes, faiss's own build of the IVF index, counts of the tasks that ran."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ray import cloudpickle

from kse.app.engines import RayEngine, WorkerEnvironmentError, make_engine
from kse.cli import main as kse_main
from kse.frontend import PngLabels, SiftExtractor, VladConfig, read_manifest
from kse.frontend.ann import ANN_FILE, IvfConfig, build_ivf
from kse.frontend.shards import SHARD_DIR, SerialEngine, ShardError, build_index_sharded
from kse.sim import SimConfig, build_world
from kse.sim.render import render_traversals

# the label sources below travel to the workers by value (this module is not on their path)
cloudpickle.register_pickle_by_value(sys.modules[__name__])

N_IMAGES, SHARD = 14, 4  # shards of 4, 4, 4, 2 images
VLAD = VladConfig(n_clusters=8, pca_dim=8, max_train_descriptors=2000)
IVF = IvfConfig(nlist=2)


def _extractor() -> SiftExtractor:
    return SiftExtractor(max_keypoints=300, resize_min=None)


def _hashes(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """14 rendered 320x200 reference images with label maps, and their serial index."""
    out = tmp_path_factory.mktemp("scale_drive")
    world = build_world(SimConfig.load(profile="quick"))
    ref = world.traversal("ref_sunny")
    frames = {"ref_sunny": np.flatnonzero((ref.s > 60) & (ref.s < 105))[:N_IMAGES]}
    mf = render_traversals(world, out, ["ref_sunny"], frames, (320, 200), progress=False)
    m = read_manifest(mf)
    serial = SerialEngine(progress=False)
    idx = build_index_sharded(
        m, out / "serial", _extractor(), PngLabels(out / "labels"), VLAD, serial, SHARD, IVF
    )
    idx.close()
    return {"out": out, "m": m, "hashes": _hashes(out / "serial"), "executed": serial.executed}


def _build(drive: dict[str, Any], dest: Path, engine: Any, labels: Any = None, **kw: Any) -> Any:
    labels = labels or PngLabels(drive["out"] / "labels")
    kw = {"vlad_config": VLAD, "shard_size": SHARD, "ivf": IVF, **kw}
    idx = build_index_sharded(drive["m"], dest, _extractor(), labels, engine=engine, **kw)
    idx.close()
    return engine


def test_serial_one_and_two_workers_give_the_same_bytes(
    cluster: Any, drive: dict[str, Any], tmp_path: Path
) -> None:
    assert drive["executed"] == {"features": 4, "global": 4, "ivf": 4}
    for workers in (1, 2):
        engine = _build(drive, tmp_path / f"w{workers}", RayEngine(max_in_flight=workers))
        assert engine.executed == drive["executed"]
        assert _hashes(tmp_path / f"w{workers}") == drive["hashes"]  # every file, shards too
        # inside every task OpenCV, BLAS and OpenMP ran one thread each
        assert engine.threads and all(set(t.values()) == {1} for t in engine.threads)


def test_ivf_merged_from_shards_is_faiss_own_build(drive: dict[str, Any], tmp_path: Path) -> None:
    serial = drive["out"] / "serial"
    meta = build_ivf(np.load(serial / "global.npy"), tmp_path / ANN_FILE, IVF)
    assert (tmp_path / ANN_FILE).read_bytes() == (serial / ANN_FILE).read_bytes()
    assert json.loads((serial / "index.json").read_text())["global"]["ann"] == meta


def test_the_shard_layout_does_not_change_the_index(drive: dict[str, Any], tmp_path: Path) -> None:
    _build(drive, tmp_path / "s5", SerialEngine(progress=False), shard_size=5, jobs=2)
    got = {k: v for k, v in _hashes(tmp_path / "s5").items() if not k.startswith(SHARD_DIR)}
    want = {k: v for k, v in drive["hashes"].items() if not k.startswith(SHARD_DIR)}
    assert got == want


def test_rerun_runs_nothing_and_a_change_reruns_exactly_its_shards(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    root = tmp_path / "drive"
    shutil.copytree(drive["out"], root, ignore=shutil.ignore_patterns("serial"))
    shutil.copytree(drive["out"] / "serial", tmp_path / "idx")
    m = read_manifest(root / "manifest.csv")
    d = {**drive, "out": root, "m": m}

    def again(**kw: Any) -> dict[str, int]:
        return dict(_build(d, tmp_path / "idx", SerialEngine(progress=False), **kw).executed)

    # a copied image root is another input (the root is in the key): everything once
    assert again() == {"features": 4, "global": 4, "ivf": 4}
    stale = [tmp_path / "idx" / SHARD_DIR / n for n in ("features_000000004.h5.k.tmp", "x.npy")]
    for f in stale:  # a killed task's temporary file, a shard of another layout
        f.write_bytes(b"0")
    assert again() == {}  # a rerun: no task
    assert not any(f.exists() for f in stale)
    # a touched image (new mtime) in the third shard: that shard, its VLADs, its IVF part
    img = m.resolve(m.select("reference")[0].paths[9])
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert again() == {"features": 1, "global": 1, "ivf": 1}
    # another codebook: no feature shard, every VLAD and IVF shard
    assert again(vlad_config=VladConfig(n_clusters=6, pca_dim=8, max_train_descriptors=2000)) == {
        "global": 4,
        "ivf": 4,
    }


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


def test_a_worker_killed_mid_shard_is_retried(
    cluster: Any, drive: dict[str, Any], tmp_path: Path
) -> None:
    at = drive["m"].select("reference")[0].paths[6]  # the third image of the second shard
    labels = KillOnce(drive["out"] / "labels", at, tmp_path / "killed")
    engine = _build(drive, tmp_path / "idx", RayEngine(max_in_flight=2), labels)
    assert (tmp_path / "killed").is_file()  # a worker died there
    assert engine.executed == drive["executed"]
    assert _hashes(tmp_path / "idx") == drive["hashes"]  # no partial shard, no temporary file


def test_a_killed_driver_resumes_from_its_finished_shards(
    cluster: Any, drive: dict[str, Any], tmp_path: Path
) -> None:
    """A serial build SIGKILLed in its third shard, then resumed on the cluster."""
    at = drive["m"].select("reference")[0].paths[9]
    script = f"""
import sys
from ray import cloudpickle
from kse.frontend import read_manifest
from kse.frontend.shards import SerialEngine, build_index_sharded
labels = cloudpickle.loads(bytes.fromhex(sys.argv[1]))
build_index_sharded(read_manifest({str(drive["m"].source)!r}), {str(tmp_path / "idx")!r},
    cloudpickle.loads(bytes.fromhex(sys.argv[2]))(), labels, cloudpickle.loads(
    bytes.fromhex(sys.argv[3])), SerialEngine(progress=False), {SHARD})
"""
    labels = KillOnce(drive["out"] / "labels", at, tmp_path / "killed")
    args = [cloudpickle.dumps(x).hex() for x in (labels, _extractor, VLAD)]
    run = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True)
    assert run.returncode == -signal.SIGKILL, run.stderr
    done = sorted(p.name for p in (tmp_path / "idx" / SHARD_DIR).glob("features_*.json"))
    assert done == ["features_000000000.json", "features_000000004.json"]
    assert not list((tmp_path / "idx" / SHARD_DIR).glob("*.tmp"))
    engine = _build(drive, tmp_path / "idx", RayEngine())
    assert engine.executed == {"features": 2, "global": 4, "ivf": 4}
    assert _hashes(tmp_path / "idx") == drive["hashes"]


def test_an_error_names_the_shard_and_image_and_is_not_retried(
    cluster: Any, drive: dict[str, Any], tmp_path: Path
) -> None:
    at = drive["m"].select("reference")[0].paths[5]
    labels = FailAt(drive["out"] / "labels", at, tmp_path / "attempts")
    with pytest.raises(ShardError) as err:
        _build(drive, tmp_path / "idx", RayEngine(max_in_flight=2), labels)
    msg = str(err.value)
    assert "shard features_000000004 (images 4..7)" in msg and at in msg, msg
    assert "label map is broken" in msg
    assert (tmp_path / "attempts").read_text() == "attempt\n"  # once: not retried
    assert not (tmp_path / "idx" / SHARD_DIR / "features_000000004.h5").exists()


def test_a_truncated_image_names_its_shard(drive: dict[str, Any], tmp_path: Path) -> None:
    root = tmp_path / "drive"
    shutil.copytree(drive["out"], root, ignore=shutil.ignore_patterns("serial"))
    m = read_manifest(root / "manifest.csv")
    rel = m.select("reference")[0].paths[12]
    img = m.resolve(rel)
    img.write_bytes(img.read_bytes()[:-40])
    with pytest.raises(ShardError, match=r"shard features_000000012 \(images 12\.\.13\): image "):
        build_index_sharded(
            m, tmp_path / "idx", _extractor(), PngLabels(root / "labels"), VLAD, None, SHARD
        )
    assert not (tmp_path / "idx" / SHARD_DIR / "features_000000012.h5").exists()
    assert (tmp_path / "idx" / SHARD_DIR / "features_000000008.json").is_file()


def test_workers_without_this_kse_fail_at_once(cluster: Any, tmp_path: Path) -> None:
    fake = tmp_path / "fake" / "kse"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("from kse._core import __version__\n")  # no compiled core
    env = {"env_vars": {"PYTHONPATH": str(fake.parent)}}
    with pytest.raises(WorkerEnvironmentError, match=r"cannot import kse and its compiled core"):
        RayEngine(runtime_env=env)
    with pytest.raises(WorkerEnvironmentError, match=r"kse 0\.0\.0-other"):
        RayEngine(kse_version="0.0.0-other")


def test_cli_engine_ray_reruns_nothing(
    cluster: Any, drive: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["index", "--manifest", str(drive["m"].source), "--out", str(tmp_path / "i"),
            "--clusters", "8", "--pca", "8", "--max-keypoints", "300", "--no-progress",
            "--labels", str(drive["out"] / "labels"), "--engine", "ray",
            "--shard-size", "7"]  # fmt: skip
    assert kse_main(argv) == 0
    assert "shard tasks run: 2 features, 2 global" in capsys.readouterr().out
    assert kse_main(argv) == 0
    assert "shard tasks run: none" in capsys.readouterr().out
    got = _hashes(tmp_path / "i")
    assert sorted(k for k in got if k.endswith(".json") and "features" in k) == [
        "shards/features_000000000.json",
        "shards/features_000000007.json",
    ]


def test_cli_without_ray_names_the_extra(
    drive: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as where it is absent
    with pytest.raises(ImportError, match=r"pip install 'kse\[ray\]'"):
        make_engine("ray")
    argv = ["index", "--manifest", str(drive["m"].source), "--out", str(tmp_path / "i"),
            "--engine", "ray", "--no-progress"]  # fmt: skip
    assert kse_main(argv) == 2
    assert "pip install 'kse[ray]'" in capsys.readouterr().err
