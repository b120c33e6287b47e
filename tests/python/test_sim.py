# SPDX-License-Identifier: Apache-2.0
"""kse.sim: camera geometry, matches encoding the pose offset, reproducibility, dataset
round trip, calibration sanity (quick profile), config errors, CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.stats import spearmanr

from kse.io.dataset import Dataset
from kse.sim import CLASS_ID, Camera, SimConfig, build_world, error_summary, simulate
from kse.sim.config import CameraConfig
from kse.sim.retrieval import match_pairs, observe

DEFAULT = json.loads(
    Path(__file__).resolve().parents[2].joinpath("python/kse/configs/sim.json").read_text()
)


def tiny_raw(**over: Any) -> dict[str, Any]:
    raw = json.loads(json.dumps(DEFAULT))
    raw["profiles"]["tiny"] = {
        "route": {
            "length_m": 260.0,
            "stretch_length_m": {"urban": [90, 100], "residential": [80, 90], "highway": [80, 90]},
        },
        "traversals": {
            "reference_conditions": ["sunny", "night"],
            "train_conditions": ["sunny"],
            "eval_conditions": ["night"],
            "val_conditions": [],
            "query_spacing_m": {"urban": 2.0, "residential": 2.0, "highway": 4.0},
        },
    }
    for k, v in over.items():
        raw["profiles"]["tiny"][k] = v
    return raw


def tiny(seed: int = 0, **over: Any) -> SimConfig:
    return SimConfig.from_dict(tiny_raw(**over), profile="tiny", seed=seed)


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    cfg = SimConfig.load(profile="quick", seed=3)
    return simulate(cfg, tmp_path_factory.mktemp("quick"), progress=False)


def _rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


@pytest.mark.parametrize("pitch", [0.0, 4.0])
def test_projection_inverts_on_ground(rng: np.random.Generator, pitch: float) -> None:
    cam = Camera.from_config(CameraConfig(pitch_deg=pitch, height_m=1.4))
    xy, th = np.array([10.0, -3.0]), 0.7
    fwd, right = np.array([np.cos(th), np.sin(th)]), np.array([np.sin(th), -np.cos(th)])
    ahead = rng.uniform(4, 40, 200)
    side = rng.uniform(-6, 6, 200)
    pts = np.column_stack([xy + ahead[:, None] * fwd + side[:, None] * right, np.zeros(200)])
    uv, depth, vis = cam.project(pts, xy, np.full(200, th))
    assert vis.sum() > 100
    back = cam.ground_point(uv[vis], xy, th)
    np.testing.assert_allclose(back, pts[vis], atol=1e-9)
    if pitch == 0.0:  # closed form: u = cx + fx·side/ahead, v = cy + fy·h/ahead
        np.testing.assert_allclose(uv[:, 0], cam.cx + cam.fx * side / ahead, rtol=1e-12)
        np.testing.assert_allclose(uv[:, 1], cam.cy + cam.fy * 1.4 / ahead, rtol=1e-12)
        np.testing.assert_allclose(depth, ahead, rtol=1e-12)


def test_matches_encode_the_pose_offset() -> None:
    """Noise-free matches of ground landmarks: back-projecting kp_q in the query car frame and
    kp_r in the reference car frame and aligning the two point sets (Kabsch) recovers the true
    relative pose of the reference camera in the query frame."""
    quiet = {
        c: {"pixel_noise_px": 0.0, "seg_error_prob": 0.0, "outlier_rate": 0.0}
        for c in ("sunny", "night")
    }
    cfg = tiny(seed=5, conditions=quiet)
    world = build_world(cfg)
    cam = Camera.from_config(cfg.camera)
    ref, qry = world.plan("ref_sunny"), world.plan("train_sunny")
    rng = np.random.default_rng(0)
    ro, qo = observe(world, cam, ref, rng), observe(world, cam, qry, rng)
    checked = 0
    for i in range(5, len(qry.s) - 5, 17):
        j = int(np.argmin(np.abs(ref.s - (qry.s[i] + 2.5))))  # a reference a few metres ahead
        m = match_pairs(qo, np.array([i]), ro, np.array([j]), np.ones(1), cfg, 0.0, 0.0, rng)
        same = (m["landmark_q"] == m["landmark_r"]) & (m["landmark_q"] >= 0)
        ground = same.copy()
        ground[same] = world.positions[m["landmark_q"][same], 2] == 0.0
        if ground.sum() < 3:
            continue
        pq = cam.ground_point(m["kp_q"][ground], np.zeros(2), np.pi / 2)[:, :2]  # query car frame
        pr = cam.ground_point(m["kp_r"][ground], np.zeros(2), np.pi / 2)[:, :2]  # ref car frame
        # Kabsch: pq ≈ R pr + t
        cq, cr = pq.mean(0), pr.mean(0)
        u, _, vt = np.linalg.svd((pr - cr).T @ (pq - cq))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1, d]) @ u.T
        t = cq - rot @ cr
        # truth: the reference camera's pose in the query's car frame (car frame drawn with
        # heading pi/2 so that x right, y forward are the plot's axes)
        dth = ref.heading[j] - qry.heading[i]
        dxy = _rot(np.pi / 2 - qry.heading[i]) @ (ref.xy[j] - qry.xy[i])
        np.testing.assert_allclose(t, dxy, atol=1e-6)
        np.testing.assert_allclose(rot, _rot(dth), atol=1e-8)
        checked += 1
    assert checked >= 5


def test_same_seed_same_dataset_other_seed_differs(tmp_path: Path) -> None:
    a = simulate(tiny(seed=1), tmp_path / "a", progress=False)
    b = simulate(tiny(seed=1), tmp_path / "b", progress=False)
    c = simulate(tiny(seed=2), tmp_path / "c", progress=False)
    assert a.names() == b.names() == c.names()
    keys = ("t", "gt_xy", "gt_heading", "gps_xy", "fix_xy", "ref_index", "match_offsets", "kp_q",
            "kp_r", "scores", "class_q", "class_r")  # fmt: skip
    differs = 0
    for name in a.names():
        ta, tb, tc = a.load(name), b.load(name), c.load(name)
        for k in keys:
            va, vb, vc = getattr(ta, k), getattr(tb, k), getattr(tc, k)
            if va is None:
                continue
            np.testing.assert_array_equal(va, vb, err_msg=f"{name}.{k}")
            differs += int(va.shape != vc.shape or not np.array_equal(va, vc))
    assert differs > 10


def test_dataset_round_trip_and_fix_is_the_reference_gps(quick: Dataset) -> None:
    ds = Dataset.open(quick.root)
    refs = [ds.load(n) for n in ds.references()]
    assert [r.condition for r in refs] == ["sunny", "night", "snowy"]
    assert len(ds.names(role="query", split="train")) == 3
    assert len(ds.names(role="query", split="eval")) == 3
    for r in refs:
        r.validate()
        assert np.all(np.diff(r.t) > 0)
        step = np.hypot(*np.diff(r.gt_xy, axis=0).T)
        assert 0.5 < np.median(step) < 1.5  # about every metre
        assert 0.1 < np.mean(np.hypot(*(r.gps_xy - r.gt_xy).T)) < 3.0  # GPS noise present
    for q in ds.queries():
        q.validate()
        assert 200 <= len(q) <= 600
        w, h = q.image_size
        assert (w, h) == (960, 600)
        for kp in (q.kp_q, q.kp_r):
            assert np.all(
                (kp[:, 0] >= 0) & (kp[:, 0] <= w - 1) & (kp[:, 1] >= 0) & (kp[:, 1] <= h - 1)
            )
        ok = np.isin(q.class_q, [*range(19), 255]) & np.isin(q.class_r, [*range(19), 255])
        assert ok.all()
        assert np.all((q.scores >= 0) & (q.scores <= 1))
        expect = np.array(
            [refs[a].gps_xy[b] for a, b in zip(q.ref_traversal, q.ref_index, strict=True)]
        )
        np.testing.assert_array_equal(q.fix_xy, expect)
        # rows of a frame come sorted by score, descending
        for i in range(0, len(q), 50):
            s = q.matches(i)["scores"]
            assert np.all(np.diff(s) <= 0)


def test_calibration_sanity_quick(quick: Dataset) -> None:
    s = error_summary(quick)
    for split in ("train", "eval"):
        sunny, night, snowy = (s[f"{split}_{c}"] for c in ("sunny", "night", "snowy"))
        assert night["mean_m"] > sunny["mean_m"]
        assert night["mean_m"] > snowy["mean_m"]
        assert sunny["median_m"] < 5.0
        assert night["mean_n_kpm"] < sunny["mean_n_kpm"]
        for v in (sunny, night, snowy):
            assert v["along_share"] > 0.5  # errors mostly along the track
            assert v["p95_m"] > v["median_m"]
    # n_kpm carries information about the error: fewer matches, larger errors (Spearman)
    n = np.concatenate([q.n_kpm for q in quick.queries()])
    d = np.concatenate([np.hypot(*q.error_car().T) for q in quick.queries()])
    rho, p = spearmanr(n, d)
    assert rho < -0.05 and p < 1e-3


def test_world_aliasing_and_dynamics() -> None:
    world = build_world(tiny(seed=0))
    b = world.classes == CLASS_ID["building"]
    app, pos = world.appearance[b], world.positions[b]
    # the same façade design appears at places far apart
    order = np.argsort(app, kind="stable")
    app_s, pos_s = app[order], pos[order]
    same = app_s[1:] == app_s[:-1]
    far = np.hypot(*(pos_s[1:, :2] - pos_s[:-1, :2]).T) > 50
    assert np.any(same & far)
    # dynamic objects belong to one traversal each; parked-car occupancy differs
    cars = world.obj_class == CLASS_ID["car"]
    assert np.all(world.obj_traversal[cars] >= 0)
    per = np.bincount(world.obj_traversal[cars], minlength=len(world.traversals))
    assert np.all(per > 0)
    xy0, th0 = world.pose_at(10.0)
    xy1, _ = world.pose_at(10.0, lateral=2.0)
    np.testing.assert_allclose(xy1 - xy0, 2.0 * np.array([np.sin(th0), -np.cos(th0)]), atol=1e-12)


def test_config_errors_name_the_knob(tmp_path: Path) -> None:
    raw = tiny_raw()
    raw["route"]["lenght_m"] = 3
    with pytest.raises(ValueError, match="lenght_m"):
        SimConfig.from_dict(raw, profile="tiny")
    with pytest.raises(ValueError, match="profile"):
        SimConfig.from_dict(tiny_raw(), profile="nope")
    raw = tiny_raw()
    raw["traversals"]["eval_conditions"] = ["foggy"]
    raw["profiles"]["tiny"]["traversals"].pop("eval_conditions")
    with pytest.raises(ValueError, match="condition"):
        SimConfig.from_dict(raw, profile="tiny")
    with pytest.raises(ValueError, match="seed"):
        SimConfig.from_dict(tiny_raw(), profile="tiny", seed=-1)
    with pytest.raises(FileNotFoundError):
        SimConfig.load(tmp_path / "missing.json")
    cfg = SimConfig.load(profile="quick", seed=9)
    assert cfg.route.length_m == DEFAULT["profiles"]["quick"]["route"]["length_m"]
    assert cfg.seed == 9 and cfg.profile == "quick"


def test_cli_simulate_and_histograms(tmp_path: Path) -> None:
    from kse.cli import main

    cfg_path = tmp_path / "sim.json"
    cfg_path.write_text(json.dumps(tiny_raw()))
    png = tmp_path / "err.png"
    rc = main(["simulate", str(cfg_path), "--out", str(tmp_path / "ds"), "--profile", "tiny",
               "--seed", "4", "--no-progress", "--histograms", str(png)])  # fmt: skip
    assert rc == 0
    ds = Dataset.open(tmp_path / "ds")
    assert ds.manifest["meta"]["config"]["seed"] == 4
    assert set(ds.manifest["meta"]["summary"]) == {"train_sunny", "eval_night"}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["simulate", str(cfg_path), "--out", str(tmp_path / "x"), "--profile", "nope"]) == 2


def test_val_drives_come_last_and_leave_the_other_plans_unchanged() -> None:
    """The held-out val drives (split "val") are planned after every other drive, so a world
    with them plans the other drives exactly as a world without them (same samples, times,
    poses); the val drives are new, independent drives of their condition."""

    def world(val: list[str]) -> Any:
        raw = tiny_raw()
        raw["profiles"]["tiny"]["traversals"]["val_conditions"] = val
        return build_world(SimConfig.from_dict(raw, profile="tiny", seed=2))

    with_val, without = world(["sunny", "night"]), world([])
    names = [p.name for p in with_val.traversals]
    assert names[-2:] == ["val_sunny", "val_night"]
    assert [p.split for p in with_val.traversals[-2:]] == ["val", "val"]
    assert [p.name for p in without.traversals] == names[:-2]
    for a, b in zip(without.traversals, with_val.traversals, strict=False):
        for key in ("s", "t", "xy", "heading", "lateral", "speed"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    v, e = with_val.traversal("val_night"), with_val.traversal("eval_night")
    assert not np.array_equal(v.t, e.t[: len(v.t)])
    # a condition listed twice: a second, independent val drive after the first ones
    twice = world(["sunny", "night", "sunny"])
    assert [p.name for p in twice.traversals[-3:]] == ["val_sunny", "val_night", "val_sunny_2"]
    assert twice.traversal("val_sunny_2").condition == "sunny"
    for a, b in zip(with_val.traversals, twice.traversals, strict=False):
        np.testing.assert_array_equal(a.xy, b.xy)
    v2 = twice.traversal("val_sunny_2")
    assert not np.array_equal(v2.t[:10], twice.traversal("val_sunny").t[:10])


def test_second_world_config_is_the_default_with_the_documented_changes() -> None:
    """scripts/second_world.json (docs/experiment.md, "Second world") loads, and differs from
    the built-in config in exactly the knobs the docs name."""
    root = Path(__file__).resolve().parents[2]
    alt = SimConfig.load(root / "scripts" / "second_world.json", profile="demo").to_dict()
    base = SimConfig.load(profile="demo").to_dict()

    def flat(d: Any, pre: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out |= flat(v, f"{pre}{k}.")
            else:
                out[f"{pre}{k}"] = v
        return out

    fa, fb = flat(alt), flat(base)
    changed = {k for k in fa if fa[k] != fb.get(k)}
    assert changed == {
        "seed",
        "route.pattern",
        "traversals.gps_bias_m",
        "traversals.gps_bias_time_s",
        "traversals.stops_per_km",
        "traversals.query_spacing_m.urban",
        "traversals.query_spacing_m.residential",
        "traversals.query_spacing_m.highway",
        "traversals.speed_mps.urban",
        "traversals.speed_mps.residential",
        "traversals.speed_mps.highway",
    }, changed
    assert fa["seed"] == 3 and fa["traversals.stops_per_km"] == 3.0
    # the demo profile holds three val drives per condition (docs/simulator.md)
    assert fb["traversals.val_conditions"] == ["sunny", "night", "snowy"] * 3
