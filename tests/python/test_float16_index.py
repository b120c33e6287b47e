# SPDX-License-Identifier: Apache-2.0
"""``kse index --descriptors float16``: the local descriptors of the index (features.h5, the
one-process build's chunks, the shards' features_*.h5) stored as float16. SIFT's descriptors lie
on the grid 2^-9 in [0, 1] (kse.frontend.exact), which float16 holds exactly, so the option must
change no bit of what kse match and kse localize write. Oracles: the float32 index's outputs
(SHA-256 of every file), the float32 descriptors themselves, the serial build's file hashes."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from ray import cloudpickle

from kse.app.engines import RayEngine
from kse.cli import main as kse_main
from kse.frontend import PngLabels, SiftExtractor, VladConfig, build_index, read_manifest
from kse.frontend.features import Features
from kse.frontend.hloc import read_features
from kse.frontend.manifest import write_manifest
from kse.frontend.shards import SHARD_DIR, SerialEngine, build_index_sharded
from kse.sim import SimConfig, build_world
from kse.sim.render import render_traversals

# the label sources below travel to the workers by value (this module is not on their path)
cloudpickle.register_pickle_by_value(sys.modules[__name__])

VLAD = VladConfig(n_clusters=8, pca_dim=8, max_train_descriptors=2000)
SHARD = 4  # 12 references: shards of 4, 4, 4


def _extractor() -> SiftExtractor:
    return SiftExtractor(max_keypoints=300, resize_min=None)


def _hashes(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """12 rendered 320x200 references, two short query drives (one manifest each), a tiny
    KSE-Net, and the outputs of kse match / kse localize against the float32 index ``index``."""
    import torch

    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model

    out = tmp_path_factory.mktemp("float16_index")
    w = build_world(SimConfig.load(profile="quick"))
    ref = w.traversal("ref_sunny")
    frames = {"ref_sunny": np.flatnonzero((ref.s > 60) & (ref.s < 100))[::2][:12]}
    for name, n in {"eval_sunny": 4, "eval_night": 3}.items():
        p = w.traversal(name)
        frames[name] = np.flatnonzero((p.s > 66) & (p.s < 94))[::5][:n]
    mf = render_traversals(w, out, list(frames), frames, (320, 200), progress=False)
    m = read_manifest(mf)
    torch.manual_seed(0)
    cfg = ModelConfig(k=2, len=64, point_widths=(8, 16), head_widths=(8,))
    d = {"out": out, "m": m, "model": export_model(KseNet(cfg), out / "net.pt"), "drives": {}}
    for q in m.select("query"):
        write_manifest(out / f"{q.name}.csv", [q])
        d["drives"][q.name] = out / f"{q.name}.csv"
    _index(d, "float32")
    d["index32"] = _hashes(out / "index")
    d["size32"] = (out / "index" / "features.h5").stat().st_size
    d["features32"] = read_features(out / "index" / "features.h5")
    d["outputs32"] = _outputs(d, out / "run32")
    return d


def _index(d: dict[str, Any], descriptors: str) -> None:
    """The one-process index of the references into d["out"] / "index" (replacing it)."""
    labels = PngLabels(d["out"] / "labels")
    idx = build_index(
        d["m"], d["out"] / "index", _extractor(), labels, VLAD, progress=False,
        descriptors=descriptors,
    )  # fmt: skip
    idx.close()


def _outputs(d: dict[str, Any], dest: Path) -> dict[str, str]:
    """SHA-256 of every file kse match and kse localize (each drive) write against the index
    at d["out"] / "index" (the same path for both indexes: the dataset records it)."""
    common = ["--index", str(d["out"] / "index"), "--labels", str(d["out"] / "labels"),
              "--top-n", "3", "--min-inliers", "8", "--no-progress"]  # fmt: skip
    rc = kse_main(["match", *common, "--manifest", str(d["m"].source), "--out", str(dest / "ds")])
    assert rc == 0
    for name, csv in d["drives"].items():
        rc = kse_main(
            ["localize", *common, "--manifest", str(csv), "--images", str(d["out"]),
             "--model", str(d["model"]), "--out", str(dest / "loc" / name)]
        )  # fmt: skip
        assert rc == 0
    return _hashes(dest)


def _descriptor_dtypes(path: Path) -> set[str]:
    dtypes: set[str] = set()
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: dtypes.add(str(o.dtype)) if n.endswith("/descriptors") else None)
    return dtypes


def test_float16_changes_no_output_byte_of_match_and_localize(world: dict[str, Any]) -> None:
    out = world["out"]
    f32 = read_features(out / "index" / "features.h5")
    d = np.concatenate([f.descriptors for f in f32.values()])
    # the claim: SIFT's descriptors are multiples of 2^-9 in [0, 1], which float16 holds
    assert len(d) > 1000 and d.min() >= 0 and d.max() <= 1
    assert np.array_equal(np.round(d * 512) / 512, d)
    assert np.array_equal(d.astype(np.float16).astype(np.float32), d)
    try:
        _index(world, "float16")  # the same folder: a changed setting restarts the build
        assert _descriptor_dtypes(out / "index" / "features.h5") == {"float16"}
        meta = json.loads((out / "index" / "index.json").read_text())
        assert meta["descriptors"] == "float16"
        got = read_features(out / "index" / "features.h5")
        for name, f in world["features32"].items():  # read back as float32, the same values
            g = got[name]
            assert g.descriptors.dtype == np.float32
            assert np.array_equal(g.descriptors, f.descriptors)
            assert np.array_equal(g.keypoints, f.keypoints) and np.array_equal(g.scores, f.scores)
            assert np.array_equal(g.classes, f.classes)
        h16 = _hashes(out / "index")
        same = {k for k in h16 if k not in ("features.h5", "index.json")}
        assert {k: h16[k] for k in same} == {k: world["index32"][k] for k in same}
        size16 = (out / "index" / "features.h5").stat().st_size
        assert 0.45 < size16 / world["size32"] < 0.56, (size16, world["size32"])
        # every file of kse match (dataset, matches, summary) and of kse localize (fixes,
        # mixtures, track, summary) is the float32 index's byte for byte
        assert _outputs(world, out / "run16") == world["outputs32"]
        summary = json.loads((out / "run16" / "ds" / "match_summary.json").read_text())
        assert sum(t["n_queries"] - t["no_fix"] for t in summary["traversals"].values()) >= 4
    finally:
        _index(world, "float32")
    assert _hashes(out / "index") == world["index32"]  # float32 is today's bytes, again


def _sharded(world: dict[str, Any], dest: Path, engine: Any, descriptors: str) -> Any:
    labels = PngLabels(world["out"] / "labels")
    build_index_sharded(
        world["m"], dest, _extractor(), labels, VLAD, engine, SHARD, descriptors=descriptors
    ).close()
    return engine


def test_sharded_float16_is_half_the_bytes_and_the_same_on_ray(
    cluster: Any, world: dict[str, Any], tmp_path: Path
) -> None:
    a = tmp_path / "a"
    first = _sharded(world, a, SerialEngine(progress=False), "float32")
    assert first.executed == {"features": 3, "global": 3}
    h32 = _hashes(a)
    sizes32 = {k: (a / k).stat().st_size for k in h32 if k.endswith(".h5")}
    # the setting is in the features shards' key: every shard runs again (not the codebook's
    # inputs: the VLAD shards read the same values and come out the same)
    again = _sharded(world, a, SerialEngine(progress=False), "float16")
    assert again.executed == {"features": 3, "global": 3}
    h16 = _hashes(a)
    for k, n32 in sizes32.items():
        assert _descriptor_dtypes(a / k) == {"float16"}
        assert 0.45 < (a / k).stat().st_size / n32 < 0.56, k
    for k in ("global.npy", "vlad.npz", "refs.npz", *[k for k in h16 if k.endswith(".npy")]):
        assert h16[k] == h32[k], k
    assert json.loads((a / "index.json").read_text())["descriptors"] == "float16"
    rerun = _sharded(world, a, SerialEngine(progress=False), "float16")
    assert rerun.executed == {} and _hashes(a) == h16
    for workers in (1, 2):  # the same bytes on Ray, shards too
        dest = tmp_path / f"w{workers}"
        engine = _sharded(world, dest, RayEngine(max_in_flight=workers, progress=False), "float16")
        assert engine.executed == {"features": 3, "global": 3}
        assert _hashes(dest) == h16
    assert len([k for k in h16 if k.startswith(f"{SHARD_DIR}/features_")]) == 6


def test_bad_values_name_the_option(
    world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    m, labels = world["m"], PngLabels(world["out"] / "labels")
    with pytest.raises(ValueError, match=r"^descriptors: must be float32 or float16, got 'half'"):
        build_index(m, tmp_path / "i", _extractor(), labels, VLAD, descriptors="half")
    with pytest.raises(ValueError, match=r"^descriptors: must be float32 or float16"):
        build_index_sharded(m, tmp_path / "j", _extractor(), labels, descriptors="float64")
    rc = kse_main(["index", "--manifest", str(m.source), "--out", str(tmp_path / "k"),
                   "--descriptors", "f16", "--no-progress"])  # fmt: skip
    assert rc == 2
    assert "--descriptors: must be float32 or float16, got 'f16'" in capsys.readouterr().err
    assert not (tmp_path / "i").exists() and not (tmp_path / "k").exists()


class OffGrid:
    """SIFT with its descriptors moved off the 2^-9 grid (as a learned extractor's are)."""

    def __init__(self) -> None:
        self.sift = SiftExtractor(max_keypoints=50, resize_min=None)

    def config(self) -> dict[str, Any]:
        return {"name": "offgrid"}

    def extract(self, image: np.ndarray) -> Features:
        f = self.sift.extract(image)
        f.descriptors = (f.descriptors * np.float32(0.999)).astype(np.float32)
        return f


def test_float16_refuses_descriptors_it_cannot_hold(world: dict[str, Any], tmp_path: Path) -> None:
    m, labels = world["m"], PngLabels(world["out"] / "labels")
    ex = OffGrid()
    with pytest.raises(ValueError, match=r"descriptors float16: image .*not exact in float16"):
        build_index(m, tmp_path / "i", ex, labels, VLAD, progress=False, descriptors="float16")
    idx = build_index(m, tmp_path / "j", ex, labels, VLAD, progress=False)  # float32: fine
    assert _descriptor_dtypes(tmp_path / "j" / "features.h5") == {"float32"}
    idx.close()
