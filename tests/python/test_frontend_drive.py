# SPDX-License-Identifier: Apache-2.0
"""The image front end end to end on a short drive rendered from the simulator's world: SIFT +
VLAD retrieval against ground-truth geometry, D_kpm classes against the exact label maps,
resuming, the CLI (`kse index`, `kse match`, `kse localize`) with a tiny TorchScript segmenter
and a tiny untrained KSE-Net."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from kse.cli import main as kse_main
from kse.frontend import (
    LocalFrame,
    PngLabels,
    ReferenceIndex,
    SiftExtractor,
    VerifyConfig,
    VladConfig,
    build_index,
    localize_images,
    read_manifest,
    to_traversal,
    write_dataset,
    write_manifest,
)
from kse.frontend.matching import MnnRatioMatcher
from kse.frontend.pipeline import PER_MATCH_FIELDS, PER_QUERY_FIELDS
from kse.io.dataset import Dataset
from kse.sim import SimConfig, build_world
from kse.sim.render import render_traversals

ORIGIN = LocalFrame(42.2936, -83.7134, 0.0)
VLAD = VladConfig(n_clusters=16, pca_dim=32, max_train_descriptors=20_000)
TOP_N = 4


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("drive")
    cfg = SimConfig.load(profile="quick")
    world = build_world(cfg)
    ref = world.traversal("ref_sunny")
    s0, s1 = 60.0, 105.0
    frames = {"ref_sunny": np.flatnonzero((ref.s > s0) & (ref.s < s1))}
    for name in ("eval_sunny", "eval_night", "eval_snowy"):
        p = world.traversal(name)
        sel = np.flatnonzero((p.s > s0 + 4) & (p.s < s1 - 4))
        frames[name] = sel[::2] if name == "eval_sunny" else sel[::6]
    # snowy also on the highway beyond the indexed stretch (a place not in the index)
    p = world.traversal("eval_snowy")
    beyond = np.flatnonzero((p.s > 380) & (p.s < 480))[::8]
    frames["eval_snowy"] = np.r_[frames["eval_snowy"], beyond]
    mf = render_traversals(world, out, list(frames), frames, (480, 300), progress=False)
    # the same drive with lat/lon, as a GPS logger would give it
    xy_manifest = read_manifest(mf)
    write_manifest(out / "gps.csv", xy_manifest.traversals, frame=ORIGIN)
    m = read_manifest(out / "gps.csv")
    labels = PngLabels(out / "labels")
    idx = build_index(
        m, out / "index", SiftExtractor(max_keypoints=600), labels, VLAD, chunk=16, progress=False
    )
    results = {
        q.name: localize_images(idx, q.paths, m.root, labels=labels, top_n=TOP_N, progress=False)
        for q in m.select("query")
    }
    raw = {
        q.name: localize_images(
            idx,
            q.paths,
            m.root,
            labels=labels,
            top_n=TOP_N,
            progress=False,
            verify=VerifyConfig(method="none"),
        )  # fmt: skip
        for q in m.select("query")
    }
    return {
        "out": out, "world": world, "frames": frames, "m": m, "idx": idx, "res": results,
        "raw": raw, "s_index": (s0, s1),
    }  # fmt: skip


def test_manifest_round_trip_through_latlon(drive: dict[str, Any]) -> None:
    xy = read_manifest(drive["out"] / "manifest.csv")
    m = drive["m"]
    assert m.frame is not None and abs(m.frame.lat0 - ORIGIN.lat0) < 1e-3
    for a, b in zip(xy.traversals, m.traversals, strict=True):
        # the frame's origin is the first reference image: back through lat/lon into the
        # frame the manifest was written in (exact; a plain shift ignores the planes' rotation,
        # a millimetre at the highway frames 400 m away)
        lat, lon = ORIGIN.to_latlon(a.xy).T
        np.testing.assert_allclose(b.xy, m.frame.to_xy(lat, lon), atol=1e-3)
        np.testing.assert_allclose(b.heading, a.heading, atol=1e-12)


def test_sunny_retrieval_picks_a_nearby_reference(drive: dict[str, Any]) -> None:
    world, frames, idx = drive["world"], drive["frames"], drive["idx"]
    res = drive["res"]["eval_sunny"]
    ref_true = world.traversal("ref_sunny").xy[frames["ref_sunny"]]
    q_true = world.traversal("eval_sunny").xy[frames["eval_sunny"]]
    chosen = ref_true[idx.refs.frame[res.ref]]
    dist = np.hypot(*(chosen - q_true).T)
    assert len(dist) >= 10
    assert np.mean(dist < 5.0) >= 0.8, dist
    assert np.median(res.n_kpm) >= 20
    # the closest reference is the one with the most verified inliers among the top-n
    # (re-match and re-verify oracle; the verifier itself is checked on known geometry)
    from kse.frontend import MnnRatioMatcher
    from kse.frontend.verify import VerifyConfig, verify_matches

    m = drive["m"]
    q = m.select("query")[[t.name for t in m.select("query")].index("eval_sunny")]
    ext, mt = SiftExtractor(max_keypoints=600), MnnRatioMatcher()
    i = len(q) // 2
    fq = ext.extract(cv2.imread(str(m.resolve(q.paths[i]))))
    cand, _ = idx.retrieve(idx.global_descriptor(fq)[None], TOP_N)
    counts = []
    for j in cand[0]:
        fr = idx.features(int(j))
        mm = mt.match(fq, fr)
        v = verify_matches(fq.keypoints[mm.idx_q], fr.keypoints[mm.idx_r], VerifyConfig())
        counts.append(v.n_inliers)
    assert res.ref[i] == cand[0][int(np.argmax(counts))] and res.n_kpm[i] == max(counts)
    np.testing.assert_array_equal(res.cand_inliers[i], counts)
    assert res.n_inliers[i] == max(counts) and 0 < res.inlier_ratio[i] <= 1


def test_dataset_and_dkpm_classes_match_label_maps(drive: dict[str, Any], tmp_path: Path) -> None:
    from kse.dkpm import dkpm_for_traversal

    m, idx = drive["m"], drive["idx"]
    trs = [to_traversal(idx.refs, q, drive["res"][q.name]) for q in m.select("query")]
    ds = write_dataset(tmp_path / "ds", idx.refs, trs)
    again = Dataset.open(ds.root)
    assert again.references() == ["ref_sunny"]
    tr = again.load("eval_sunny")
    ref = again.load("ref_sunny")
    assert tr.images is not None and ref.images is not None
    seen: set[int] = set()
    for i in range(len(tr)):
        mm = tr.matches(i)
        lq = cv2.imread(str(drive["out"] / "labels" / tr.images[i]), cv2.IMREAD_UNCHANGED)
        lr = cv2.imread(
            str(drive["out"] / "labels" / ref.images[int(tr.ref_index[i])]), cv2.IMREAD_UNCHANGED
        )
        kq, kr = np.rint(mm["kp_q"]).astype(int), np.rint(mm["kp_r"]).astype(int)
        np.testing.assert_array_equal(mm["class_q"], lq[kq[:, 1], kq[:, 0]])
        np.testing.assert_array_equal(mm["class_r"], lr[kr[:, 1], kr[:, 0]])
        seen |= set(mm["class_q"].tolist())
    assert len(seen - {255}) >= 3  # building, road, ... from the exact maps
    rows, mask, n_kpm = dkpm_for_traversal(tr, len=64)
    np.testing.assert_array_equal(n_kpm, tr.n_kpm)
    for i in range(len(tr)):
        mm = tr.matches(i)
        k = int(mask[i].sum())
        order = np.argsort(-mm["scores"], kind="stable")[:k]
        np.testing.assert_array_equal(rows[i, :k, 5], mm["class_q"][order])
        np.testing.assert_array_equal(rows[i, :k, 6], mm["class_r"][order])


def _head(tr: Any, n: int) -> Any:
    """The first n images of a manifest traversal."""
    return type(tr)(
        tr.name, tr.condition, tr.role, tr.paths[:n], tr.t[:n], tr.xy[:n], tr.heading[:n],
        tr.heading_source,
    )  # fmt: skip


class _Stop(Exception):
    pass


def _stop_after_first(_: int) -> None:
    raise _Stop


def test_localize_resumes_after_interruption(drive: dict[str, Any], tmp_path: Path) -> None:
    m, idx = drive["m"], drive["idx"]
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    labels = PngLabels(drive["out"] / "labels")
    ck = tmp_path / "ck"
    kw: dict[str, Any] = {"labels": labels, "top_n": TOP_N, "checkpoint": ck, "chunk": 6}
    with pytest.raises(_Stop):
        localize_images(idx, q.paths, m.root, progress=False, on_chunk=_stop_after_first, **kw)
    assert len(list(ck.glob("chunk_*.npz"))) == 1
    res = localize_images(idx, q.paths, m.root, progress=False, **kw)
    want = drive["res"]["eval_sunny"]
    for key in ("ref", "n_kpm", "offsets", "kp_q", "kp_r", "scores", "class_q", "class_r"):
        np.testing.assert_array_equal(getattr(res, key), getattr(want, key), err_msg=key)
    assert not ck.exists()


def test_index_resumes_after_interruption(drive: dict[str, Any], tmp_path: Path) -> None:
    m = drive["m"]
    ref = m.select("reference")[0]
    sub = _head(ref, 20)
    msub = type(m)(m.root, [sub], m.frame, m.source)
    kw: dict[str, Any] = {"vlad_config": VLAD, "chunk": 8, "progress": False}
    kw["labels"] = PngLabels(drive["out"] / "labels")
    ext = SiftExtractor(max_keypoints=300)
    with pytest.raises(_Stop):
        build_index(msub, tmp_path / "a", ext, on_chunk=_stop_after_first, **kw)
    assert len(list((tmp_path / "a" / ".partial").glob("features_*.h5"))) == 1
    a = build_index(msub, tmp_path / "a", ext, jobs=2, **kw)
    b = build_index(msub, tmp_path / "b", ext, jobs=1, **kw)  # serial: the same index
    np.testing.assert_array_equal(a.global_index.db, b.global_index.db)
    np.testing.assert_array_equal(a.features(7).descriptors, b.features(7).descriptors)
    loaded = ReferenceIndex.load(tmp_path / "a", backend="numpy")
    np.testing.assert_array_equal(loaded.global_index.db, a.global_index.db)
    assert not (tmp_path / "a" / ".partial").exists()


def _tiny_kse_net(path: Path, recalibration: Any = None) -> Path:
    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model

    torch.manual_seed(0)
    cfg = ModelConfig(k=2, len=64, point_widths=(8, 16), head_widths=(8,))
    return export_model(KseNet(cfg), path, recalibration=recalibration)


def _check_interchange(loc: Path, bag: Path) -> None:
    """track.tum and the ROS 2 bag (read with rosbags' Reader) against track.csv / fixes.csv."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from kse.io.outputs import read_tum

    tr = np.genfromtxt(loc / "track.csv", delimiter=",", names=True)
    fx = np.genfromtxt(loc / "fixes.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    tum = read_tum(loc / "track.tum")
    assert len(tum) <= len(tr) and len(tum) >= 1
    np.testing.assert_allclose(tum[:, 1:3], np.c_[tr["x"], tr["y"]][-len(tum) :], rtol=1e-15)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(bag) as r:
        msgs = [(c.topic, ts.deserialize_cdr(raw, c.msgtype)) for c, _, raw in r.messages()]
    navs = [m for topic, m in msgs if topic == "/kse/fix"]
    assert len(navs) == len(fx)
    got = np.array([[m.latitude, m.longitude] for m in navs])
    np.testing.assert_allclose(got, np.c_[fx["lat"], fx["lon"]], rtol=0, atol=1e-12)
    rej = tr["rejected"] > 0
    ok = np.isfinite(got).all(axis=1) & ~rej
    assert [m.status.status for m in navs] == [0 if v else -1 for v in ok]
    poses = [m.pose.pose.position for topic, m in msgs if topic == "/kse/pose"]
    assert len(poses) == len(tum)
    np.testing.assert_allclose([[p.x, p.y] for p in poses], tum[:, 1:3], rtol=1e-15)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_cli_localize_writes_track(drive: dict[str, Any], tmp_path: Path) -> None:
    out = drive["out"]
    model = _tiny_kse_net(tmp_path / "net.pt")
    qcsv = tmp_path / "q.csv"
    q = [t for t in drive["m"].select("query") if t.name == "eval_sunny"][0]
    write_manifest(qcsv, [q], frame=drive["m"].frame)
    rc = kse_main(
        ["localize", "--index", str(out / "index"), "--manifest", str(qcsv), "--images",
         str(out), "--model", str(model), "--out", str(tmp_path / "loc"), "--labels",
         str(out / "labels"), "--top-n", str(TOP_N), "--no-progress", "--rosbag",
         str(tmp_path / "bag")]
    )  # fmt: skip
    assert rc == 0
    loc = tmp_path / "loc"
    _check_interchange(loc, tmp_path / "bag")
    with (loc / "track.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(q)
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    assert np.all(np.isfinite(xy))
    # the filtered track stays near the query's own GPS (untrained net, but good fixes)
    assert np.median(np.hypot(*(xy - q.xy).T)) < 10.0
    mix = np.loadtxt(loc / "mixtures.csv", delimiter=",", skiprows=1)
    assert mix.shape == (len(q), 1 + 2 * 4)
    np.testing.assert_allclose(mix[:, 1] + mix[:, 5], 1.0, atol=1e-5)
    gj = json.loads((loc / "track.geojson").read_text())
    line = np.array(gj["features"][0]["geometry"]["coordinates"])  # lon, lat
    want = drive["m"].frame.to_latlon(xy)[:, ::-1]
    assert line.shape[1] == 2 and np.abs(line - want[-len(line) :]).max() < 1e-9
    assert (loc / "track.png").stat().st_size > 1000
    assert json.loads((loc / "summary.json").read_text())["images"] == len(q)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_localize_called_directly(drive: dict[str, Any], tmp_path: Path) -> None:
    """kse.app.localize.localize as a program calls it: the fixes are those of
    localize_images, the mixtures those of the model on D_kpm, the track follows the GPS."""
    import kse
    from kse.app.localize import localize, write_outputs
    from kse.frontend.queries import query_images
    from kse.net.predictor import load_model

    model = load_model(_tiny_kse_net(tmp_path / "net.pt"))
    q = [t for t in drive["m"].select("query") if t.name == "eval_sunny"][0]
    qcsv = tmp_path / "q.csv"
    write_manifest(qcsv, [q], frame=drive["m"].frame)
    idx = ReferenceIndex.load(drive["out"] / "index", backend="numpy")
    paths, root, t, gps = query_images(idx, drive["out"], qcsv)
    assert paths == list(q.paths) and len(t) == len(q)
    assert gps is not None and np.abs(gps - q.xy).max() < 1e-6  # lat/lon round trip
    labels = PngLabels(drive["out"] / "labels")
    cfg = kse.TrackConfig(filter="spf", gating="chi2", reject_level=0.01)
    loc = localize(idx, model, paths, root, t, cfg, gps, labels=labels, top_n=TOP_N,
                   progress=False)  # fmt: skip
    # the fixes: what the fixture's localize_images found for the same images
    np.testing.assert_array_equal(loc.results.fix_xy, drive["res"]["eval_sunny"].fix_xy)
    assert loc.mixtures.shape == (len(q), 2, 4)
    np.testing.assert_allclose(loc.mixtures[..., 0].sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_array_equal(loc.n_kpm, np.diff(loc.results.offsets))
    xy = loc.states[:, :2]
    assert np.all(np.isfinite(xy)) and np.median(np.hypot(*(xy - q.xy).T)) < 10.0
    assert loc.track.d_err is not None and loc.track.d_err < 10.0
    summary = write_outputs(loc, tmp_path / "out", "spf", "chi2", every=3)
    assert summary["images"] == len(q) and summary["filter"] == "spf"
    assert summary["d_err_vs_manifest_gps_m"] == float(loc.track.d_err)
    with (tmp_path / "out" / "track.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    np.testing.assert_array_equal([[float(r["x"]), float(r["y"])] for r in rows], xy)
    # the correlated part per regime (a model without a recalibration has one regime): the
    # track is run_track's with each fix's size as error_sigma
    cfg_r = kse.TrackConfig(filter="spf", gating="chi2", reject_level=0.01, error_tau=30.0)
    loc_r = localize(idx, model, paths, root, t, cfg_r, gps, labels=labels, top_n=TOP_N,
                     progress=False, regime_sigma=[1.5])  # fmt: skip
    has = np.all(np.isfinite(loc_r.results.fix_xy), axis=1)
    want = kse.run_track(t, loc_r.results.fix_xy, loc_r.mixtures, cfg_r, gps,
                         error_sigma=np.where(has, 1.5, 1.0))  # fmt: skip
    np.testing.assert_array_equal(loc_r.states, want.states)
    assert not np.array_equal(loc_r.states, loc.states)
    with pytest.raises(ValueError, match=r"regime_sigma: must hold one size per regime .*\(1\)"):
        localize(idx, model, paths, root, t, cfg_r, gps, labels=labels, top_n=TOP_N,
                 progress=False, regime_sigma=[1.5, 2.0])  # fmt: skip
    # A recalibration with regimes by reference: each fix's regime is the traversal of its
    # reference image (all ref_sunny here), a frame without a fix falls in "*".
    from kse.net.recalibration import Recalibration

    byref = Recalibration(scale=[1.7, 0.8], floor=[0.3, 0.0], by="reference",
                          references=["ref_sunny", "*"])  # fmt: skip
    model2 = load_model(_tiny_kse_net(tmp_path / "byref.pt", byref))
    loc2 = localize(idx, model2, paths, root, t, cfg_r, gps, labels=labels, top_n=TOP_N,
                    progress=False, regime_sigma=[2.5, 0.5])  # fmt: skip
    has2 = np.all(np.isfinite(loc2.results.fix_xy), axis=1)
    refs = np.where(has2, "ref_sunny", "").astype(object)
    np.testing.assert_allclose(loc2.mixtures, byref.apply(loc.mixtures, references=refs),
                               rtol=1e-5)  # fmt: skip
    want2 = kse.run_track(t, loc2.results.fix_xy, loc2.mixtures, cfg_r, gps,
                          error_sigma=np.where(has2, 2.5, 1.0))  # fmt: skip
    np.testing.assert_array_equal(loc2.states, want2.states)


def test_extractor_registry_serves_cli_and_index() -> None:
    from kse.frontend.features import EXTRACTORS, extractor_from_spec, make_extractor

    ex = extractor_from_spec("sift", max_keypoints=123)
    assert isinstance(ex, SiftExtractor) and ex.max_keypoints == 123
    again = make_extractor(ex.config())  # as ReferenceIndex reloads it
    assert type(again) is SiftExtractor and again.config() == ex.config()
    assert set(EXTRACTORS) == {"sift", "xfeat", "torchscript"}
    for bad in ("sift:x", "torchscript", "orb"):
        with pytest.raises(ValueError, match="--features must be"):
            extractor_from_spec(bad)
    with pytest.raises(ValueError, match="not built in"):
        make_extractor({"name": "orb"})


class _ConstSeg(torch.nn.Module):
    """Every pixel is vegetation (8), at a quarter of the resolution."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[2] // 4, x.shape[3] // 4
        logits = torch.zeros(x.shape[0], 19, h, w)
        logits[:, 8] = 1.0
        return logits


def _check_ivf(root: Path) -> None:
    """kse index --backend faiss-ivf: the IVF index loads (memory-mapped) and, on a map this
    small (one cell), retrieves exactly what the numpy backend does."""
    from kse.frontend.ann import IvfIndex

    ivf = ReferenceIndex.load(root, backend="faiss-ivf")
    exact = ReferenceIndex.load(root, backend="numpy")
    assert isinstance(ivf.global_index, IvfIndex) and (root / "global.ivf.faiss").is_file()
    assert isinstance(ReferenceIndex.load(root).global_index, IvfIndex)  # auto
    g = exact.global_index.db
    np.testing.assert_array_equal(ivf.retrieve(g, 3)[0], exact.retrieve(g, 3)[0])


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_cli_index_match_with_torchscript_segmenter(drive: dict[str, Any], tmp_path: Path) -> None:
    out, m = drive["out"], drive["m"]
    seg = tmp_path / "seg.pt"
    torch.jit.script(_ConstSeg()).save(str(seg))
    ref = m.select("reference")[0]
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    write_manifest(tmp_path / "refs.csv", [_head(ref, 12)], frame=m.frame)
    write_manifest(tmp_path / "q.csv", [_head(q, 4)], frame=m.frame)
    common = ["--images", str(out), "--segmenter", str(seg), "--no-progress"]
    assert kse_main(["index", "--manifest", str(tmp_path / "refs.csv"), "--out",
                     str(tmp_path / "idx"), "--clusters", "8", "--pca", "16",
                     "--max-keypoints", "300", "--backend", "faiss-ivf", *common]) == 0  # fmt: skip
    _check_ivf(tmp_path / "idx")
    args = ["match", "--index", str(tmp_path / "idx"), "--manifest", str(tmp_path / "q.csv"),
            "--out", str(tmp_path / "ds"), "--top-n", "3", "--split", "train",
            "--export-hloc", str(tmp_path / "hl"), *common]  # fmt: skip
    assert kse_main(args) == 0
    tr = Dataset.open(tmp_path / "ds").load("eval_sunny")
    assert tr.split == "train" and len(tr) == 4 and int(tr.n_kpm.sum()) > 0
    assert set(tr.class_q.tolist()) == {8} and set(tr.class_r.tolist()) == {8}
    # the exported hloc files turn back into the same dataset
    assert kse_main(["match", "--manifest", str(tmp_path / "q.csv"), "--images", str(out),
                     "--out", str(tmp_path / "ds2"), "--references", str(tmp_path / "refs.csv"),
                     "--hloc-features", str(tmp_path / "hl" / "features.h5"),
                     "--hloc-matches", str(tmp_path / "hl" / "matches.h5"),
                     "--hloc-pairs", str(tmp_path / "hl" / "pairs.txt"),
                     "--split", "train"]) == 0  # fmt: skip
    tr2 = Dataset.open(tmp_path / "ds2").load("eval_sunny")
    for key in ("fix_xy", "ref_index", "match_offsets", "kp_q", "kp_r", "class_q", "class_r"):
        np.testing.assert_array_equal(getattr(tr2, key), getattr(tr, key), err_msg=key)
    np.testing.assert_allclose(tr2.scores, tr.scores, atol=1e-6)


@pytest.mark.filterwarnings("ignore:no semantic labels")
def test_cli_errors_are_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(3)
    for i, size in enumerate([(48, 64), (48, 64), (40, 64)]):
        cv2.imwrite(str(tmp_path / f"{i}.png"), rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    (tmp_path / "junk.png").write_bytes(b"\x89PNG broken")
    rows = "".join(f"{i}.png,{i},{i},0\n" for i in range(3))
    (tmp_path / "sizes.csv").write_text("path,timestamp,x,y\n" + rows)
    (tmp_path / "nocol.csv").write_text("path,x,y\n0.png,0,0\n")
    (tmp_path / "junk.csv").write_text("path,timestamp,x,y\njunk.png,0,0,0\n0.png,1,1,0\n")
    cases = [
        ("nocol.csv", "missing manifest column"),
        ("junk.csv", "unreadable image"),
    ]
    for name, message in cases:
        rc = kse_main(["index", "--manifest", str(tmp_path / name), "--out",
                       str(tmp_path / f"idx_{name}"), "--no-progress"])  # fmt: skip
        assert rc == 2
        assert message in capsys.readouterr().err
    # images of two sizes in one traversal are fine, as references and as queries
    (tmp_path / "q2.csv").write_text("path,timestamp,x,y\n0.png,0,0,0\n2.png,1,1,0\n")
    idx = str(tmp_path / "idx_sizes")
    assert kse_main(["index", "--manifest", str(tmp_path / "sizes.csv"), "--out", idx,
                     "--clusters", "4", "--pca", "0", "--no-progress"]) == 0  # fmt: skip
    assert kse_main(["match", "--index", idx, "--manifest", str(tmp_path / "q2.csv"), "--out",
                     str(tmp_path / "ds_q2"), "--no-progress"]) == 0  # fmt: skip
    q2 = Dataset.open(tmp_path / "ds_q2").load("q2")
    assert q2.frame_sizes().tolist() == [[64, 48], [64, 40]]
    rc = kse_main(["match", "--index", idx, "--manifest", str(tmp_path / "junk.csv"), "--out",
                   str(tmp_path / "ds_junk"), "--no-progress"])  # fmt: skip
    assert rc == 2
    assert "unreadable image" in capsys.readouterr().err


def test_user_global_descriptors(drive: dict[str, Any], tmp_path: Path) -> None:
    """Global descriptors the user brings (hloc h5) replace VLAD: here an RBF code of the true
    arc length, so the retrieved candidates are the nearest references by construction."""
    from kse.frontend.hloc import write_global_descriptors

    world, frames, m = drive["world"], drive["frames"], drive["m"]
    ref = _head(m.select("reference")[0], 20)
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    s_ref = world.traversal("ref_sunny").s[frames["ref_sunny"][:20]]
    s_q = world.traversal("eval_sunny").s[frames["eval_sunny"]]
    keep = (s_q > s_ref[2]) & (s_q < s_ref[-3])
    q = type(q)(
        q.name, q.condition, q.role, [p for p, k in zip(q.paths, keep, strict=True) if k],
        q.t[keep], q.xy[keep], q.heading[keep], q.heading_source,
    )  # fmt: skip
    s_q = s_q[keep]
    centres = np.linspace(s_ref[0], s_ref[-1], 40)

    def code(s: np.ndarray) -> np.ndarray:
        return np.exp(-0.5 * ((s[:, None] - centres[None]) / 1.5) ** 2)

    write_global_descriptors(tmp_path / "g.h5", ref.paths, code(s_ref))
    write_global_descriptors(tmp_path / "g.h5", q.paths, code(s_q))
    msub = type(m)(m.root, [ref], m.frame, m.source)
    idx = build_index(
        msub, tmp_path / "idx", SiftExtractor(max_keypoints=300),
        PngLabels(drive["out"] / "labels"), global_descriptors=tmp_path / "g.h5", progress=False,
    )  # fmt: skip
    assert idx.meta["global"]["kind"] == "user" and idx.vlad is None
    from kse.frontend.hloc import read_global_descriptors

    _, gq = read_global_descriptors(tmp_path / "g.h5", q.paths)
    lab = PngLabels(drive["out"] / "labels")
    res = localize_images(
        idx, q.paths, m.root, labels=lab, top_n=1, global_descriptors=gq, progress=False
    )
    nearest = np.argmin(np.abs(s_q[:, None] - s_ref[None]), axis=1)
    np.testing.assert_array_equal(res.ref, nearest)
    with pytest.raises(ValueError, match="user-supplied global descriptors"):
        localize_images(idx, q.paths[:1], m.root, progress=False)


# -- real photos: truncated files, mixed sizes, few references (issue 10) -----------------------


def _sub_manifest(m: Any, trs: list[Any], root: Path | None = None) -> Any:
    return type(m)(root or m.root, trs, m.frame, m.source)


def _with_paths(tr: Any, paths: list[str], n: int | None = None) -> Any:
    n = len(paths) if n is None else n
    return type(tr)(
        tr.name, tr.condition, tr.role, paths[:n], tr.t[:n], tr.xy[:n], tr.heading[:n],
        tr.heading_source,
    )  # fmt: skip


def _flip_png_byte(data: bytes) -> bytes:
    out = bytearray(data)
    out[data.index(b"IDAT") + 30] ^= 0x04
    return bytes(out)


def test_truncated_or_corrupt_images_fail_naming_the_file(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """A JPEG cut short (cv2.imread would return a partly grey image) and a PNG with a flipped
    byte are errors that name the file, as references (build_index) and as queries."""
    m = drive["m"]
    ref = _head(m.select("reference")[0], 6)
    paths = []
    for i, p in enumerate(ref.paths):
        ok, buf = cv2.imencode(".jpg", cv2.imread(str(m.resolve(p))))
        data = buf.tobytes()
        rel = f"jpg/{i:03d}.jpg"
        (tmp_path / "jpg").mkdir(exist_ok=True)
        (tmp_path / rel).write_bytes(data[: len(data) // 2] if i == 4 else data)
        paths.append(rel)
    msub = _sub_manifest(m, [_with_paths(ref, paths)], tmp_path)
    ext = SiftExtractor(max_keypoints=300)
    with pytest.raises(ValueError, match=r"truncated JPEG: .*jpg/004\.jpg"):
        build_index(msub, tmp_path / "idx", ext, vlad_config=VLAD, progress=False)
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    (tmp_path / "q").mkdir()
    (tmp_path / "q" / "cut.jpg").write_bytes((tmp_path / "jpg/004.jpg").read_bytes())
    (tmp_path / "q" / "bad.png").write_bytes(_flip_png_byte(m.resolve(q.paths[0]).read_bytes()))
    (tmp_path / "q" / "ok.png").write_bytes(m.resolve(q.paths[1]).read_bytes())
    idx = drive["idx"]
    for name, message in (("cut.jpg", "truncated JPEG"), ("bad.png", "corrupt PNG")):
        with pytest.raises(ValueError, match=message + r".*q/" + name.replace(".", r"\.")):
            localize_images(idx, ["ok.png", name], tmp_path / "q", top_n=2, progress=False)


def _mixed_images(drive: dict[str, Any], tr: Any, out: Path, kinds: list[int]) -> list[str]:
    """Copies of the traversal's images and label maps under out/, each as kind: 0 as rendered
    (480x300), 1 turned to portrait (300x480, rotated as a phone in portrait would store it),
    2 smaller (360x225)."""
    src = drive["out"]
    paths = []
    for p, kind in zip(tr.paths, kinds, strict=False):
        img = cv2.imread(str(src / p))
        lab = cv2.imread(str(src / "labels" / p), cv2.IMREAD_UNCHANGED)
        if kind == 1:
            img, lab = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE), cv2.rotate(lab, 0)
        elif kind == 2:
            img = cv2.resize(img, (360, 225), interpolation=cv2.INTER_AREA)
            lab = cv2.resize(lab, (360, 225), interpolation=cv2.INTER_NEAREST)
        for root, a in ((out, img), (out / "labels", lab)):
            (root / p).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / p), a)
        paths.append(p)
    return paths


def test_mixed_image_sizes_end_to_end(drive: dict[str, Any], tmp_path: Path) -> None:
    """Portrait, landscape and smaller photos in one reference and one query traversal: index,
    localise, dataset, D_kpm. Oracles: the sizes of the files themselves, keypoints divided by
    their own image's (W - 1, H - 1), the rendered drive's true positions."""
    from kse.dkpm import dkpm_for_traversal

    m, world, frames = drive["m"], drive["world"], drive["frames"]
    ref = _head(m.select("reference")[0], 24)
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    s_ref = world.traversal("ref_sunny").s[frames["ref_sunny"][:24]]
    s_q = world.traversal("eval_sunny").s[frames["eval_sunny"]]
    keep = np.flatnonzero((s_q > s_ref[1]) & (s_q < s_ref[-2]))[:9]
    q = type(q)(
        q.name, q.condition, q.role, [q.paths[i] for i in keep], q.t[keep], q.xy[keep],
        q.heading[keep], q.heading_source,
    )  # fmt: skip
    ref = _with_paths(ref, _mixed_images(drive, ref, tmp_path, [0, 1, 2] * 8))
    q = _with_paths(q, _mixed_images(drive, q, tmp_path, [1, 0, 2] * 3))
    labels = PngLabels(tmp_path / "labels")
    idx = build_index(
        _sub_manifest(m, [ref], tmp_path), tmp_path / "idx", SiftExtractor(max_keypoints=400),
        labels, VLAD, progress=False,
    )  # fmt: skip

    def size(p: str) -> list[int]:
        h, w = cv2.imread(str(tmp_path / p)).shape[:2]
        return [w, h]

    assert idx.refs.image_size is not None
    assert idx.refs.image_size.tolist() == [size(p) for p in ref.paths]
    again = ReferenceIndex.load(tmp_path / "idx")
    assert again.refs.image_size is not None
    np.testing.assert_array_equal(again.refs.image_size, idx.refs.image_size)
    res = localize_images(idx, q.paths, tmp_path, labels=labels, top_n=TOP_N, progress=False)
    assert res.image_size.tolist() == [size(p) for p in q.paths]
    ref_true = world.traversal("ref_sunny").xy[frames["ref_sunny"][:24]]
    q_true = world.traversal("eval_sunny").xy[frames["eval_sunny"][keep]]
    dist = np.hypot(*(ref_true[idx.refs.frame[res.ref]] - q_true).T)
    assert np.mean(dist < 5.0) >= 0.6, dist

    ds = write_dataset(tmp_path / "ds", idx.refs, [to_traversal(idx.refs, q, res)])
    tq, tr = Dataset.open(ds.root).load(q.name), Dataset.open(ds.root).load("ref_sunny")
    assert tq.image_sizes is not None and tr.image_sizes is not None
    assert tq.frame_sizes().tolist() == [size(p) for p in q.paths]
    assert tr.frame_sizes().tolist() == [size(p) for p in ref.paths]
    import h5py

    with h5py.File(ds.root / f"{q.name}.h5", "r") as f:
        assert int(f.attrs["version"]) == 2  # a kse reading version 1 refuses it, not misreads
    rows, mask, n_kpm = dkpm_for_traversal(tq, len=64, reference_sizes=[tr.frame_sizes()])
    portrait_y = []
    for i in range(len(tq)):
        mm = tq.matches(i)
        k = int(mask[i].sum())
        order = np.argsort(-mm["scores"], kind="stable")[:k]
        wq, hq = size(q.paths[i])
        wr, hr = size(ref.paths[int(tq.ref_index[i])])
        np.testing.assert_allclose(
            rows[i, :k, 0:2], mm["kp_q"][order] / [wq - 1, hq - 1], atol=1e-6
        )
        np.testing.assert_allclose(
            rows[i, :k, 2:4], mm["kp_r"][order] / [wr - 1, hr - 1], atol=1e-6
        )
        if hq > wq:
            portrait_y.append(float(mm["kp_q"][:, 1].max(initial=0)))
    assert max(portrait_y) > 300  # beyond a landscape frame: one size for all would not do


def test_vlad_pca_capped_by_the_reference_count(drive: dict[str, Any], tmp_path: Path) -> None:
    """pca_dim 256 with 11 references becomes 10 (a warning says so) and keeps every distance
    between the references' VLADs (11 centred points span 10 dimensions: the oracle); one
    reference builds an index with no PCA, and queries localise against it."""
    from kse.frontend.retrieval import VladPcaWarning

    m = drive["m"]
    ref = m.select("reference")[0]
    cfg = VladConfig(n_clusters=16, pca_dim=256, max_train_descriptors=20_000)
    ext = SiftExtractor(max_keypoints=300)
    with pytest.warns(VladPcaWarning, match="pca_dim 256 reduced to 10: only 11 reference images"):
        idx = build_index(_sub_manifest(m, [_head(ref, 11)]), tmp_path / "i11", ext, None, cfg,
                          progress=False)  # fmt: skip
    assert idx.global_index.dim == 10 and idx.vlad is not None
    raw = np.stack([idx.vlad.encode_raw(idx.features(i).descriptors) for i in range(11)])
    assert idx.vlad.pca_components is not None
    proj = (raw - raw.mean(0)) @ idx.vlad.pca_components.T
    d_raw = np.linalg.norm(raw[:, None] - raw[None], axis=2)
    d_proj = np.linalg.norm(proj[:, None] - proj[None], axis=2)
    # up to the components' rounding to 2^-10 (kse.frontend.exact): ~1e-3 of distances ~1.4
    np.testing.assert_allclose(d_proj, d_raw, atol=3e-3)

    with pytest.warns(VladPcaWarning, match=r"pca_dim 256 not applied \(no PCA\): only 1 refer"):
        one = build_index(_sub_manifest(m, [_head(ref, 1)]), tmp_path / "i1", ext, None, cfg,
                          progress=False)  # fmt: skip
    assert one.global_index.dim == 16 * 128 and one.vlad is not None
    assert one.vlad.pca_components is None
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    # min_inliers=0: the fix is the one reference, however few of the matches verify
    res = localize_images(one, q.paths[:2], m.root, top_n=TOP_N, min_inliers=0, progress=False)
    assert res.ref.tolist() == [0, 0]
    np.testing.assert_array_equal(res.fix_xy, np.repeat(one.refs.xy[:1], 2, axis=0))


def test_index_of_the_old_tangent_plane_frame_is_refused(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """An index.json of kse's tangent-plane frame (no 'projection'): its x/y would not match
    queries mapped with the azimuthal equidistant frame far from the origin, so it is refused
    with a message naming the file and asking for a rebuild."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(drive["idx"].root, old)
    meta = json.loads((old / "index.json").read_text())
    assert meta["version"] == 2 and meta["frame"]["projection"] == "aeqd"
    meta["version"] = 1
    meta["frame"] = {k: meta["frame"][k] for k in ("lat0", "lon0", "h0")}
    (old / "index.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"old/index\.json: frame: built with the tangent-plane"):
        ReferenceIndex.load(old)


def _right_place(
    drive: dict[str, Any], name: str, res: Any, best: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(inside the indexed stretch, at the right place: the chosen reference's true position
    within 5 m of the query's true position) per query, from the world's geometry. ``best``:
    the best-ranked candidate, whether or not it passed min_inliers."""
    world, frames, idx = drive["world"], drive["frames"], drive["idx"]
    q = world.traversal(name)
    s0, s1 = drive["s_index"]
    inside = (q.s[frames[name]] > s0) & (q.s[frames[name]] < s1)
    ref_true = world.traversal("ref_sunny").xy[frames["ref_sunny"]]
    rows = res.ref
    if best:
        rows = res.cand_ref[np.arange(len(res)), np.argmax(res.cand_inliers, axis=1)]
    chosen = ref_true[idx.refs.frame[np.clip(rows, 0, None)]]
    right = (rows >= 0) & (np.hypot(*(chosen - q.xy[frames[name]]).T) < 5.0)
    return inside, right


@pytest.mark.parametrize("name", ["eval_sunny", "eval_night", "eval_snowy"])
def test_verification_finds_the_right_place_at_least_as_often(
    drive: dict[str, Any], name: str
) -> None:
    # the ranking: the best candidate by verified inliers against the one by raw matches
    inside, right = _right_place(drive, name, drive["res"][name], best=True)
    _, right_raw = _right_place(drive, name, drive["raw"][name])
    assert inside.sum() >= 4
    assert right[inside].sum() >= right_raw[inside].sum()
    # the fixes that pass min_inliers: right at least as often as the raw ranking's fixes
    _, right_fix = _right_place(drive, name, drive["res"][name])
    fixed = drive["res"][name].ref >= 0
    assert right_fix[inside & fixed].mean() >= right_raw[inside & fixed].mean()
    if name == "eval_sunny":
        assert right_fix[inside].mean() >= 0.8
    # every fix's stored matches are its verified inliers
    res = drive["res"][name]
    np.testing.assert_array_equal(res.n_kpm[res.ref >= 0], res.n_inliers[res.ref >= 0])


def test_place_not_in_the_index_gets_no_fix(drive: dict[str, Any], tmp_path: Path) -> None:
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS

    res = drive["res"]["eval_snowy"]
    inside, _ = _right_place(drive, "eval_snowy", res)
    assert (~inside).sum() >= 5
    assert np.all(res.ref[~inside] == -1) and np.all(np.isnan(res.fix_xy[~inside]))
    assert np.all(res.n_inliers[~inside] < DEFAULT_MIN_INLIERS)
    assert np.all(res.n_kpm[~inside] == 0)
    # without verification or threshold, every one of them got a (wrong) fix
    raw = drive["raw"]["eval_snowy"]
    assert np.all(raw.ref[~inside] >= 0)
    # the dataset records them as no fix and keeps the inlier counts
    m = drive["m"]
    q = [t for t in m.select("query") if t.name == "eval_snowy"][0]
    ds = write_dataset(
        tmp_path / "ds", drive["idx"].refs, [to_traversal(drive["idx"].refs, q, res)]
    )
    tr = Dataset.open(ds.root).load("eval_snowy")
    assert np.all(tr.ref_index[~inside] == -1) and np.all(np.isnan(tr.fix_xy[~inside]))
    assert tr.n_inliers is not None and tr.inlier_ratio is not None
    np.testing.assert_array_equal(tr.n_inliers, res.n_inliers)


def test_parallel_and_serial_give_identical_datasets(drive: dict[str, Any], tmp_path: Path) -> None:
    import h5py

    m, idx = drive["m"], drive["idx"]
    labels = PngLabels(drive["out"] / "labels")
    q = [t for t in m.select("query") if t.name == "eval_night"][0]
    out = {}
    for jobs in (1, 2):
        res = localize_images(
            idx, q.paths, m.root, labels=labels, top_n=TOP_N, progress=False, jobs=jobs, chunk=3
        )
        ds = write_dataset(tmp_path / f"ds{jobs}", idx.refs, [to_traversal(idx.refs, q, res)])
        out[jobs] = ds.root / "eval_night.h5"
    with h5py.File(out[1], "r") as a, h5py.File(out[2], "r") as b:
        assert sorted(a) == sorted(b)
        for key in a:
            np.testing.assert_array_equal(a[key][()], b[key][()], err_msg=key)
    # and both equal the fixture's (default jobs) run
    want = drive["res"]["eval_night"]
    with h5py.File(out[2], "r") as b:
        np.testing.assert_array_equal(b["kp_q"][()], want.kp_q)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_cli_localize_starts_from_the_manifest_heading(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """A single image: without a heading column theta stays 0 (nothing else to go on); with
    the manifest's heading it is that heading, which is the world's true heading."""
    out = drive["out"]
    model = _tiny_kse_net(tmp_path / "net.pt")
    q = [t for t in drive["m"].select("query") if t.name == "eval_sunny"][0]
    one = _head(q, 1)
    assert one.heading_source == "manifest"
    world, frames = drive["world"], drive["frames"]
    truth = world.traversal("eval_sunny").heading[frames["eval_sunny"][0]]
    np.testing.assert_allclose(one.heading[0], truth, atol=1e-9)
    write_manifest(tmp_path / "q.csv", [one], frame=drive["m"].frame)
    folder = tmp_path / "folder" / Path(one.paths[0]).parent
    folder.mkdir(parents=True)
    shutil.copy(out / one.paths[0], folder)
    labels = tmp_path / "folder_labels" / Path(one.paths[0]).parent
    labels.mkdir(parents=True)
    shutil.copy(out / "labels" / one.paths[0], labels)
    sources = {
        "manifest": ["--manifest", str(tmp_path / "q.csv"), "--images", str(out),
                     "--labels", str(out / "labels")],
        "folder": ["--images", str(tmp_path / "folder"),
                   "--labels", str(tmp_path / "folder_labels")],
    }  # fmt: skip
    theta = {}
    for name, src in sources.items():
        rc = kse_main(
            ["localize", "--index", str(out / "index"), *src, "--model", str(model),
             "--out", str(tmp_path / name), "--top-n", str(TOP_N), "--no-progress"]
        )  # fmt: skip
        assert rc == 0
        with (tmp_path / name / "track.csv").open() as fh:
            theta[name] = float(next(csv.DictReader(fh))["theta"])
    assert abs(np.angle(np.exp(1j * (theta["manifest"] - truth)))) < 0.05
    assert theta["folder"] == 0.0 and abs(truth) > 0.5


class _PerPairMatcher(MnnRatioMatcher):
    """The matcher without match_many: the front end falls back to one match per pair."""

    match_many = None  # type: ignore[assignment]


def test_batched_matcher_equals_per_pair_on_the_drive(drive: dict[str, Any]) -> None:
    """match_many against match on rendered query / reference pairs (the top candidates of
    sunny and night queries, and references against themselves: exact copies, zero distances),
    then the whole front end with the per-pair matcher and without the feature cache: the same
    results field by field."""
    m, idx = drive["m"], drive["idx"]
    mt = MnnRatioMatcher()
    ext = SiftExtractor(max_keypoints=600)
    n_pairs = 0
    for q in m.select("query")[:2]:
        for i in (0, len(q) // 2):
            fq = ext.extract(cv2.imread(str(m.resolve(q.paths[i]))))
            cand, _ = idx.retrieve(idx.global_descriptor(fq)[None], TOP_N)
            refs = [idx.features(int(j)) for j in cand[0]] + [fq]
            got = mt.match_many(fq, refs)
            for a, b in zip(got, [mt.match(fq, r) for r in refs], strict=True):
                for k in ("idx_q", "idx_r", "scores"):
                    np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
                n_pairs += 1
            assert len(got[-1]) == len(fq)  # itself: every keypoint its own match
    assert n_pairs >= 4 * (TOP_N + 1)
    labels = PngLabels(drive["out"] / "labels")
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    plain = ReferenceIndex.load(drive["out"] / "index", cache_mb=0)
    res = localize_images(
        plain, q.paths, m.root, labels=labels, top_n=TOP_N, progress=False,
        matcher=_PerPairMatcher(), jobs=1,
    )  # fmt: skip
    want = drive["res"]["eval_sunny"]
    for key in (*PER_QUERY_FIELDS, "offsets", *PER_MATCH_FIELDS):
        np.testing.assert_array_equal(getattr(res, key), getattr(want, key), err_msg=key)


def test_reference_feature_cache(drive: dict[str, Any]) -> None:
    """The cached features equal features.h5's, are read-only, and the cache keeps within its
    size (least recently used out first)."""
    from kse.frontend.hloc import read_features
    from kse.frontend.index import _nbytes

    root = drive["out"] / "index"
    plain = ReferenceIndex.load(root, cache_mb=0)
    three = sum(_nbytes(plain.features(i)) for i in (3, 4, 5))
    idx = ReferenceIndex.load(root, cache_mb=(three + 0.5) / 2**20)
    disk = read_features(root / "features.h5", idx.refs.paths[:6])
    for _ in range(2):
        for i in range(6):
            f, g = idx.features(i), disk[idx.refs.paths[i]]
            for k in ("keypoints", "scores", "descriptors", "classes"):
                np.testing.assert_array_equal(getattr(f, k), getattr(g, k), err_msg=k)
            with pytest.raises(ValueError, match="read-only"):
                f.descriptors[0, 0] = 1.0
            assert idx._cache_size <= idx._cache_max
    assert list(idx._cache) == [3, 4, 5]
    idx.features(3)
    assert list(idx._cache) == [4, 5, 3]
    with pytest.raises(ValueError, match="cache_mb"):
        ReferenceIndex.load(root, cache_mb=-1)
    idx.close()
    assert not idx._cache and idx.features(0).image_size == disk[idx.refs.paths[0]].image_size


# -- the resolution policy: small images upsampled before SIFT ---------------------------------


def test_resolution_policy_maps_keypoints_back_and_threads_keep_it(drive: dict[str, Any]) -> None:
    """resize_min: SIFT on the image upsampled to a longer side of 480 (the oracle: the same
    upsampling by hand, then the keypoints mapped back to pixel centres), reported in the
    original's pixels; the per-thread copies keep every setting; a stored config without the
    key keeps its images' size; the CLI's SIFT gets the default policy."""
    from kse.frontend.features import DEFAULT_RESIZE_MIN, extractor_from_spec, make_extractor
    from kse.frontend.parallel import ThreadExtractors

    m = drive["m"]
    img = cv2.imread(str(m.resolve(m.select("reference")[0].paths[3])))
    small = cv2.resize(img, (160, 100), interpolation=cv2.INTER_AREA)
    got = SiftExtractor(resize_min=480).extract(small)
    big = cv2.resize(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), (480, 300), cv2.INTER_LINEAR)
    want = SiftExtractor(resize_min=None).extract(big)
    assert got.image_size == (160, 100) and len(got) == len(want) > 0
    np.testing.assert_allclose(got.keypoints, (want.keypoints + 0.5) / 3.0 - 0.5, atol=1e-4)
    np.testing.assert_array_equal(got.descriptors, want.descriptors)
    plain = SiftExtractor(resize_min=None).extract(small)
    assert len(got) > 2 * len(plain)  # what upsampling gives SIFT at this size
    plain_kp = SiftExtractor(resize_min=None).extract(img).keypoints
    assert len(plain_kp) > 0  # 480x300: unchanged by the default policy
    np.testing.assert_array_equal(SiftExtractor().extract(img).keypoints, plain_kp)
    ex = SiftExtractor(max_keypoints=77, resize_min=320, resize_max=800)
    assert ThreadExtractors(ex).get().config() == ex.config()
    old = {k: v for k, v in ex.config().items() if k not in ("resize_min", "resize_max")}
    assert make_extractor(old).config()["resize_min"] is None  # type: ignore[attr-defined]
    assert extractor_from_spec("sift").config()["resize_min"] == DEFAULT_RESIZE_MIN
    with pytest.raises(ValueError, match="resize_min must be >= 16"):
        SiftExtractor(resize_min=4)
    with pytest.raises(ValueError, match="must not exceed resize_max"):
        SiftExtractor(resize_min=900, resize_max=800)


def test_low_resolution_drive_gets_right_fixes(drive: dict[str, Any], tmp_path: Path) -> None:
    """The drive's sunny references and queries downscaled to 160x100: with the default
    resolution policy most queries get a fix and every fix is at the right place; without it
    (images at their size) far fewer do (issue 27: 0 of 111 on a real 160x120 route)."""
    m = drive["m"]
    ref = m.select("reference")[0]
    q = [t for t in m.select("query") if t.name == "eval_sunny"][0]
    root = tmp_path / "small"
    for tr in (ref, q):
        for p in tr.paths:
            img = cv2.imread(str(m.resolve(p)))
            (root / p).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / p), cv2.resize(img, (160, 100), interpolation=cv2.INTER_AREA))
    sm = _sub_manifest(m, [ref, q], root)
    rights = {}
    for policy in (480, None):
        idx = build_index(_sub_manifest(m, [ref], root), tmp_path / f"i{policy}",
                          SiftExtractor(resize_min=policy), None, VLAD, progress=False)  # fmt: skip
        res = localize_images(idx, q.paths, sm.root, top_n=TOP_N, progress=False)
        fixed = res.ref >= 0
        err = np.linalg.norm(np.asarray(idx.refs.xy)[np.maximum(res.ref, 0)] - q.xy, axis=1)
        assert not np.any(fixed & (err > 25.0)), err[fixed]  # no wrong fix (25 m, as VPR)
        rights[policy] = float(np.mean(fixed & (err <= 25.0)))
    assert rights[480] >= 0.75 and rights[480] >= rights[None] + 0.3, rights


def _localizer_run(drive: dict[str, Any], model: Any, cfg: Any) -> tuple[Any, list[Any], Any]:
    """kse.Localizer over eval_sunny frame by frame: (the query traversal, the FrameResults,
    the final tracker rows in frame order)."""
    from kse.app.localizer import Localizer

    q = [t for t in drive["m"].select("query") if t.name == "eval_sunny"][0]
    idx = ReferenceIndex.load(drive["out"] / "index", backend="numpy")
    loc = Localizer(idx, model, cfg, top_n=TOP_N, labels=PngLabels(drive["out"] / "labels"))
    frames, final = [], []
    for rel, t in zip(q.paths, q.t, strict=True):
        frames.append(loc.localize(rel, float(t), root=drive["m"].root))
        final += loc.final_rows()
    final += loc.finish()
    return q, frames, final


def test_localizer_frame_by_frame_equals_kse_localize(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """kse.app.localizer.Localizer (one image at a time, kse.Tracker) against the offline
    kse.app.localize.localize on the same drive: the same fixes and references (exact), the same
    gate decisions (exact), mixtures and tracks equal up to float rounding (KSE-Net on a batch of
    one and on the whole traversal may round differently: 1e-5 relative), every frame's final
    row exactly once and in order, and no frame's state before the filter starts."""
    import kse
    from kse.app.localize import localize
    from kse.net.predictor import load_model

    model = load_model(_tiny_kse_net(tmp_path / "net.pt"))
    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    q, frames, final = _localizer_run(drive, model, cfg)
    idx = ReferenceIndex.load(drive["out"] / "index", backend="numpy")
    off = localize(idx, model, list(q.paths), drive["m"].root, q.t, cfg,
                   labels=PngLabels(drive["out"] / "labels"), top_n=TOP_N,
                   progress=False)  # fmt: skip
    fix = np.array([f.fix if f.fix is not None else [np.nan, np.nan] for f in frames])
    np.testing.assert_array_equal(fix, off.results.fix_xy)
    refs = [f.reference for f in frames]
    assert refs == [idx.refs.paths[j] if j >= 0 else None for j in off.results.ref]
    has = np.isfinite(fix[:, 0])
    mix = np.stack([f.mixture_car for f in frames if f.mixture_car is not None])
    np.testing.assert_allclose(mix, off.mixtures[has], rtol=1e-5, atol=1e-7)
    assert [int(r.index) for r in final] == list(range(len(q)))
    assert all(r.final for r in final)
    np.testing.assert_array_equal([r.rejected for r in final], off.track.rejected)
    np.testing.assert_array_equal([r.initialized for r in final], off.track.initialized)
    states = np.array([r.state for r in final])
    np.testing.assert_allclose(states, off.track.states, rtol=1e-5, atol=1e-4)
    for f in frames:  # the step's own row: final, or provisional while the start is pending
        assert f.track.index == f.frame and (f.no_fix_reason is None) == (f.fix is not None)
        if f.mixture_enu is not None:  # rotated with the filter's predicted heading
            assert f.mixture_enu.shape == (len(f.mixture_car), 2, 2)
    line = json.loads(json.dumps(frames[-1].to_json()))
    assert line["track"]["final"] and len(line["track"]["state"]) == 5


def test_kse_follow_streams_ndjson_and_survives_a_bad_image(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """kse follow over the drive piped in line by line (PATH,T): one frame line per good image,
    with the fixes of the library's Localizer; a missing image gets an error line and the stream
    goes on; every provisional frame gets one final line."""
    import subprocess
    import sys

    import kse

    model = _tiny_kse_net(tmp_path / "net.pt")
    from kse.net.predictor import load_model

    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    q, frames, _ = _localizer_run(drive, load_model(model), cfg)
    lines = [f"{p},{float(t)!r}" for p, t in zip(q.paths, q.t, strict=True)]
    lines.insert(3, f"no_such_image.png,{float(q.t[2] + q.t[3]) / 2!r}")
    out = subprocess.run(
        [sys.executable, "-m", "kse", "follow", "--index", str(drive["out"] / "index"),
         "--model", str(model), "--root", str(drive["m"].root), "--top-n", str(TOP_N),
         "--labels", str(drive["out"] / "labels"), "--error-share", "0"],
        input="\n".join(lines) + "\n", capture_output=True, text=True, check=True,
    )  # fmt: skip
    rows = [json.loads(s) for s in out.stdout.splitlines()]
    kinds = [r["type"] for r in rows]
    assert kinds.count("error") == 1 and kinds.count("frame") == len(q), rows[:2]
    err = rows[kinds.index("error")]
    assert err["image"] == "no_such_image.png" and "no_such_image.png" in err["error"]
    got = [r for r in rows if r["type"] == "frame"]
    assert [r["fix"] for r in got] == [None if f.fix is None else list(f.fix) for f in frames]
    provisional = [r["frame"] for r in got if not r["track"]["final"]]
    finals = [r["frame"] for r in rows if r["type"] == "final"]
    assert finals == provisional  # each provisional frame's final row, in order
    assert [r["line"] for r in got] == [i + (i >= 3) for i in range(len(q))]
    assert "configuration: gsf, mixture_chi2 gate at 1 %" in out.stderr


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_cli_localize_writes_a_rerun_recording(drive: dict[str, Any], tmp_path: Path) -> None:
    """kse localize --rerun: the recording, read back through the SDK's reader, has a row per
    query, the fixes of fixes.csv marked as track.csv's gate marked them, the manifest's GPS as
    the ground truth, and the query's own image file with a match line per verified match."""
    from test_rerun import blob, cleared, read_rrd

    model = _tiny_kse_net(tmp_path / "net.pt")
    qcsv = tmp_path / "q.csv"
    q = [t for t in drive["m"].select("query") if t.name == "eval_sunny"][0]
    write_manifest(qcsv, [q], frame=drive["m"].frame)
    loc, rrd = tmp_path / "loc", tmp_path / "run.rrd"
    rc = kse_main(
        ["localize", "--index", str(drive["out"] / "index"), "--manifest", str(qcsv), "--images",
         str(drive["out"]), "--model", str(model), "--out", str(loc), "--labels",
         str(drive["out"] / "labels"), "--top-n", str(TOP_N), "--no-progress", "--rerun", str(rrd)]
    )  # fmt: skip
    assert rc == 0
    rows = read_rrd(rrd)
    fx = np.genfromtxt(loc / "fixes.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    rejected = np.genfromtxt(loc / "track.csv", delimiter=",", names=True)["rejected"] > 0
    assert [r["frame"] for r in rows["/world/track/pose"]] == list(range(len(q)))
    for i, row in enumerate(rows["/world/fix"]):
        if not np.isfinite(fx["x"][i]):
            assert cleared(row)
            continue
        np.testing.assert_allclose(row["Points3D:positions"], [[fx["x"][i], fx["y"][i], 0.0]])
        assert row["Points3D:labels"] == (["rejected"] if rejected[i] else ["fix"])
        lines = [r for r in rows["/camera/matches/lines"] if r["frame"] == i]
        assert len(lines[0]["LineStrips2D:strips"]) == fx["n_kpm"][i]
        (ref,) = [r for r in rows["/camera/reference"] if r["frame"] == i]
        assert blob(ref) == (drive["m"].root / fx["reference"][i]).read_bytes()
    assert np.isfinite(fx["x"]).sum() >= len(q) // 2  # the loop above saw fixes
    gt = np.array([r["Points3D:positions"][0][:2] for r in rows["/world/ground_truth/position"]])
    np.testing.assert_allclose(gt, q.xy, atol=1e-6)  # the manifest's GPS (lat/lon round trip)
    assert blob(rows["/camera/query"][0]) == (drive["m"].root / q.paths[0]).read_bytes()


def test_localizer_prior_skips_candidates_outside_its_region(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """Localizer.localize(prior=...): a prior at the frame's true position (25 m) keeps the
    fixes that lie inside it and equals no prior there; a prior 5 km away leaves no candidate
    (no fix, saying why); 'track' before the filter starts is no prior; a bad prior is a
    ValueError naming it."""
    import kse
    from kse.app.localizer import Localizer
    from kse.net.predictor import load_model

    model = load_model(_tiny_kse_net(tmp_path / "net.pt"))
    q = [t for t in drive["m"].select("query") if t.name == "eval_sunny"][0]
    idx = ReferenceIndex.load(drive["out"] / "index", backend="numpy")
    kw = {"top_n": TOP_N, "labels": PngLabels(drive["out"] / "labels")}
    cfg = kse.TrackConfig(filter="gsf", gating="none")
    plain, near, far = (Localizer(idx, model, cfg, **kw) for _ in range(3))
    cov = np.diag([25.0**2, 25.0**2])
    for i in range(6):
        rel, t, xy = q.paths[i], float(q.t[i]), q.xy[i]
        a = plain.localize(rel, t, root=drive["m"].root, prior="track" if i == 0 else None)
        b = near.localize(rel, t, root=drive["m"].root, prior=(xy, cov))
        c = far.localize(rel, t, root=drive["m"].root, prior=(xy + 5000.0, cov))
        if a.fix is not None and np.hypot(*(a.fix - xy)) < 25.0:
            np.testing.assert_array_equal(b.fix, a.fix)
            assert b.reference == a.reference and b.n_inliers == a.n_inliers
        if b.fix is not None:  # whatever it chose lies inside the prior's 99.7 % region
            d = b.fix - xy
            assert d @ np.linalg.inv(cov) @ d <= 11.62
        assert c.fix is None and "inside the prior's 99.7 % region" in str(c.no_fix_reason)
    for bad, msg in [("gps", "prior: must be None, 'track'"), (([0, 0], -cov), "positive def")]:
        with pytest.raises(ValueError, match=msg):
            plain.localize(q.paths[6], float(q.t[6]), root=drive["m"].root, prior=bad)


@pytest.mark.filterwarnings("ignore:no semantic labels")
def test_kse_evaluate_on_a_folder_that_kse_match_wrote(
    drive: dict[str, Any], tmp_path: Path
) -> None:
    """The confidence report on real-image output: ``kse match`` writes eval and val drives
    (with verified inlier counts and the retrieval fields), ``kse evaluate`` scores them with
    an exported model, every baseline included; n_kpm's and the inliers' AUC-PR equal
    scikit-learn's on the dataset's own fields, and the primary score is chosen on the val drive."""
    from sklearn.metrics import average_precision_score

    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model

    out, m = drive["out"], drive["m"]
    by = {t.name: t for t in m.select("query")}
    ds = tmp_path / "ds"
    common = ["--index", str(out / "index"), "--images", str(out), "--labels", str(out / "labels"),
              "--out", str(ds), "--top-n", str(TOP_N), "--no-progress"]  # fmt: skip
    for names, split in ((["eval_sunny", "eval_night"], "eval"), (["eval_snowy"], "val")):
        write_manifest(tmp_path / f"{split}.csv", [by[n] for n in names], frame=m.frame)
        assert kse_main(["match", "--manifest", str(tmp_path / f"{split}.csv"), "--split",
                         split, *common]) == 0  # fmt: skip
    torch.manual_seed(0)
    model = KseNet(ModelConfig(k=2, len=32, point_widths=(8, 16), head_widths=(16,))).eval()
    model_path = export_model(model, tmp_path / "m.pt")
    taus = ["--tau", "25", "--tau", "5", "--tau", "2"]
    assert kse_main(["evaluate", str(ds), "--model", str(model_path), "--out",
                     str(tmp_path / "o"), *taus]) == 0  # fmt: skip
    got = json.loads((tmp_path / "o" / "confidence.json").read_text())
    scores = {r["score"] for r in got["rows"]}
    assert {"n_kpm", "inliers", "inlier ratio", "L2 (-d1)", "PA (-d1/d2)"} <= scores
    assert {"KSE-Net K=2 mass", "KSE-Net K=2 -trace", "random"} <= scores
    data = Dataset.open(ds)
    # no reference states a GPS accuracy: the index and the dataset hold none (bytes as before)
    assert drive["idx"].refs.gps_sigma is None and data.load("eval_sunny").fix_gps_sigma is None
    with np.load(out / "index" / "refs.npz") as z:
        assert "gps_sigma" not in z
    checked = 0
    for name in ("eval_sunny", "eval_night"):
        tr = data.load(name)
        ok = np.all(np.isfinite(tr.fix_xy), axis=1)
        err = np.hypot(*(tr.gt_xy - tr.fix_xy)[ok].T)
        want = {"n_kpm": tr.n_kpm[ok].astype(float),
                "inliers": np.where(tr.n_inliers >= 0, tr.n_inliers, -np.inf)[ok]}  # fmt: skip
        for tau in (25.0, 5.0, 2.0):
            y = err <= tau
            if y.all() or not y.any():
                continue  # one class: AUC-PR says nothing
            for score, s in want.items():
                row = next(r for r in got["rows"] if r["traversal"] == name
                           and r["tau_m"] == tau and r["score"] == score)  # fmt: skip
                assert row["auc_pr"] == pytest.approx(average_precision_score(y, s), abs=1e-9)
                checked += 1
    assert checked >= 2  # a (drive, tau) with right and wrong fixes: both scores checked
    assert got["fit_split"] == "val" and set(got["primary"]) == {"25", "5", "2"}
    assert all(p is not None and p.startswith("KSE-Net K=2") for p in got["primary"].values())
    assert (tmp_path / "o" / "pr_sunny.png").is_file() and (
        tmp_path / "o" / "pr_night.png"
    ).is_file()
