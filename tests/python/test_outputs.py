# SPDX-License-Identifier: Apache-2.0
"""The interchange outputs (docs/frontend.md, Outputs): TUM trajectories, RFC 7946 GeoJSON, the
ROS 2 bag (read back with rosbags' own Reader and checked against the track CSV), the car-frame
to ENU rotation against docs/design.md's M(theta), and the framing of track.png."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kse.frontend.geodesy import LocalFrame
from kse.io.outputs import (
    fix_covariances_enu,
    quaternion_yaw,
    read_tum,
    track_geojson,
    write_tum,
    yaw_quaternion,
)
from kse.io.plotting import plot_track, track_limits

ORIGIN = (42.2936, -83.7134)


def _drive(rng: np.random.Generator, n: int = 60, k: int = 2) -> dict[str, Any]:
    t = 100.0 + np.arange(n) * 0.1
    th = 0.4 + 0.02 * np.arange(n)
    gt = np.c_[np.cumsum(1.0 * np.cos(th)), np.cumsum(1.0 * np.sin(th))]
    fixes = gt + rng.normal(size=(n, 2))
    fixes[7] = np.nan
    fixes[30] += [5000.0, 0.0]  # a 5 km outlier: the gate rejects it
    mix = np.stack(
        [np.full((n, k), 1.0 / k), rng.uniform(0.5, 2, (n, k)), rng.uniform(0.5, 3, (n, k)),
         rng.uniform(-0.5, 0.5, (n, k))], axis=-1,
    )  # fmt: skip
    return {"t": t, "gt": gt, "fixes": fixes, "mix": mix}


def _write_track_csv(path: Path, d: dict[str, Any]) -> None:
    k = d["mix"].shape[1]
    cols = ["t", "x", "y"] + [f"{c}{j}" for j in range(k) for c in ("w", "sx", "sy", "rho")]
    lines = [",".join([*cols, "gt_x", "gt_y"])]
    for i in range(len(d["t"])):
        f = ["" if np.isnan(v) else repr(float(v)) for v in d["fixes"][i]]
        vals = [repr(float(d["t"][i])), *f, *(repr(float(v)) for v in d["mix"][i].ravel())]
        lines.append(",".join([*vals, *(repr(float(v)) for v in d["gt"][i])]))
    path.write_text("\n".join(lines) + "\n")


# -- TUM -------------------------------------------------------------------------------------


def test_tum_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    n = 50
    th = rng.uniform(-3 * np.pi, 3 * np.pi, n)
    states = np.c_[rng.normal(size=(n, 2)) * 100, th, rng.normal(size=(n, 2))]
    t = 1.7e9 + np.arange(n) * 0.1
    init = np.ones(n, bool)
    init[:3] = False
    rows = read_tum(write_tum(tmp_path / "a.tum", t, states, init))
    assert rows.shape == (n - 3, 8)
    np.testing.assert_array_equal(rows[:, 0], t[3:])  # repr: exact
    np.testing.assert_array_equal(rows[:, 1:3], states[3:, :2])
    assert np.all(rows[:, 3] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-15)
    assert np.all(rows[:, 4:6] == 0.0)  # a pure yaw
    dyaw = np.angle(np.exp(1j * (quaternion_yaw(rows[:, 4:]) - th[3:])))
    assert np.abs(dyaw).max() < 1e-12
    # the closed form: yaw pi/2 is (0, 0, sin pi/4, cos pi/4)
    np.testing.assert_allclose(yaw_quaternion([np.pi / 2])[0], [0, 0, 0.5**0.5, 0.5**0.5])
    with pytest.raises(ValueError, match="theta"):
        yaw_quaternion([np.nan])


def test_tum_read_by_evo(tmp_path: Path, rng: np.random.Generator) -> None:
    """evo (the test extra installs it; GPL: run as a program, never imported) reads the file
    and finds APE 0 against itself."""
    exe = shutil.which("evo_ape") or str(Path(sys.executable).parent / "evo_ape")
    n = 40
    states = np.c_[np.arange(n) * 1.0, np.sin(np.arange(n)), np.linspace(0, 1, n), np.zeros((n, 2))]
    a = write_tum(tmp_path / "a.tum", np.arange(n) * 0.1, states)
    states[:, 1] += 2.0  # 2 m north everywhere: APE RMSE 2 m without alignment
    b = write_tum(tmp_path / "b.tum", np.arange(n) * 0.1, states)
    out = subprocess.run(
        [exe, "tum", str(a), str(b), "--no_warnings"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    rmse = [ln.split()[-1] for ln in out.stdout.splitlines() if ln.strip().startswith("rmse")]
    assert rmse and abs(float(rmse[0]) - 2.0) < 1e-6


# -- car frame -> ENU --------------------------------------------------------------------------


def test_fix_covariances_enu_against_the_design_rotation(rng: np.random.Generator) -> None:
    n, k = 30, 3
    w = rng.dirichlet(np.ones(k), n)
    mix = np.stack(
        [
            w,
            rng.uniform(0.5, 3, (n, k)),
            rng.uniform(0.5, 3, (n, k)),
            rng.uniform(-0.9, 0.9, (n, k)),
        ],
        axis=-1,
    )
    th = rng.uniform(-np.pi, np.pi, n)
    got = fix_covariances_enu(mix, th)
    for i in range(n):
        c = sum(
            wk * np.array([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]])
            for wk, sx, sy, r in mix[i]
        )  # zero-mean components: the condensed covariance is the weighted sum
        m = np.array([[np.sin(th[i]), np.cos(th[i])], [-np.cos(th[i]), np.sin(th[i])]])
        np.testing.assert_allclose(got[i], m @ c @ m.T, rtol=1e-12, atol=1e-12)
    # heading east: forward (car y) is east, lateral right (car x) is south
    one = fix_covariances_enu(np.array([[[1.0, 1.0, 3.0, 0.0]]]), np.array([0.0]))[0]
    np.testing.assert_allclose(one, np.diag([9.0, 1.0]), atol=1e-12)


# -- GeoJSON -----------------------------------------------------------------------------------


def _check_rfc7946(gj: dict[str, Any]) -> None:
    """Structure per RFC 7946: a FeatureCollection of Features, positions [lon, lat] with lon in
    [-180, 180] and lat in [-90, 90], a LineString of two or more positions, JSON without NaN."""
    text = json.dumps(gj)

    def no_nan(c: str) -> None:
        raise AssertionError(f"non-JSON number {c}")

    json.loads(text, parse_constant=no_nan)
    assert gj["type"] == "FeatureCollection" and isinstance(gj["features"], list)
    for f in gj["features"]:
        assert f["type"] == "Feature" and isinstance(f["properties"], dict)
        g = f["geometry"]
        pos = [g["coordinates"]] if g["type"] == "Point" else g["coordinates"]
        assert g["type"] in ("Point", "LineString")
        if g["type"] == "LineString":
            assert len(pos) >= 2
        for p in pos:
            assert len(p) == 2 and all(isinstance(v, float) for v in p)
            assert -180.0 <= p[0] <= 180.0 and -90.0 <= p[1] <= 90.0


@pytest.mark.parametrize("n", [0, 1, 2, 25])
def test_geojson_valid_for_any_length(n: int, rng: np.random.Generator) -> None:
    frame = LocalFrame(*ORIGIN)
    xy = np.cumsum(rng.normal(size=(n, 2)), axis=0)
    fixes = xy + rng.normal(size=(n, 2))
    if n > 2:
        fixes[1] = np.nan
    ll, fl = frame.to_latlon(xy.reshape(-1, 2)), frame.to_latlon(fixes.reshape(-1, 2))
    covs = np.tile(np.diag([4.0, 9.0, 0.1, 1, 1]), (n, 1, 1))
    fcov = np.tile(np.diag([1.0, 3.0]), (n, 1, 1))
    rej = np.zeros(n, bool)
    rej[n // 2 :] = n > 2
    gj = track_geojson(
        np.arange(n) * 0.1, ll, covs, np.ones(n, bool), fl, fcov, rej, {"filter": "gsf"},
        {"n_kpm": np.arange(n)},
    )  # fmt: skip
    _check_rfc7946(gj)
    feats = gj["features"]
    if n == 0:
        assert feats == []
        return
    track = feats[0]
    assert track["geometry"]["type"] == ("Point" if n == 1 else "LineString")
    coords = np.array(track["geometry"]["coordinates"]).reshape(-1, 2)
    np.testing.assert_allclose(coords, ll[:, ::-1], rtol=0, atol=1e-12)  # [lon, lat]
    assert np.allclose(track["properties"]["sigma_m"], np.sqrt(13.0))
    pts = feats[1:]
    assert len(pts) == int(np.isfinite(fixes).all(axis=1).sum())
    for p in pts:
        i = round(p["properties"]["t"] / 0.1)
        assert p["properties"]["rejected"] == bool(rej[i]) and p["properties"]["n_kpm"] == i
        assert p["properties"]["sigma_m"] == pytest.approx(2.0)


def test_geojson_no_nan_when_uninitialised() -> None:
    frame = LocalFrame(*ORIGIN)
    ll = frame.to_latlon(np.array([[0.0, 0.0], [1.0, 1.0]]))
    gj = track_geojson(
        [0.0, 0.1], ll, np.full((2, 5, 5), np.nan), [False, True], ll, np.full((2, 2, 2), np.nan),
        [False, False],
    )  # fmt: skip
    _check_rfc7946(gj)
    assert gj["features"][0]["geometry"]["type"] == "Point"  # the one initialised step
    assert gj["features"][1]["properties"]["sigma_m"] is None  # NaN -> null


# -- track.png framing -------------------------------------------------------------------------


def test_plot_limits_ignore_outlier_fix_and_huge_ellipse(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    import matplotlib.pyplot as plt

    d = _drive(rng)
    n = len(d["t"])
    states = np.c_[d["gt"] + 0.5 * rng.normal(size=(n, 2)), np.zeros((n, 3))]
    covs = np.tile(np.eye(5), (n, 1, 1))
    covs[20, :2, :2] = np.diag([500.0**2, 500.0**2])  # a +-1 km (95 %) ellipse
    rejected = np.zeros(n, bool)
    rejected[30] = True
    lo = np.r_[states[:, :2], d["gt"]].min(axis=0)
    hi = np.r_[states[:, :2], d["gt"]].max(axis=0)
    (x0, x1), (y0, y1) = track_limits(states, d["gt"])
    fig, ax = plt.subplots()
    plot_track(ax, d["t"], states, covs, gt=d["gt"], fixes=d["fixes"], rejected=rejected)
    for (a0, a1), (b0, b1) in zip(
        [(x0, x1), (y0, y1), ax.get_xlim(), ax.get_ylim()],
        [(lo[0], hi[0]), (lo[1], hi[1])] * 2,
        strict=True,
    ):
        assert a0 <= b0 + 1.0 and a1 >= b1 - 1.0  # frames (nearly) all of the track
        assert b0 - a0 < 300.0 and a1 - b1 < 300.0  # and not the fix 5 km off or the 1 km ellipse
    plt.close(fig)
    png = plot_track(tmp_path / "t.png", d["t"], states, covs, gt=d["gt"], fixes=d["fixes"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="point_sets"):
        track_limits(np.full((3, 2), np.nan))


# -- ROS 2 bag via kse track -----------------------------------------------------------------


def _read_bag(path: Path) -> dict[str, list[tuple[int, Any]]]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    out: dict[str, list[tuple[int, Any]]] = {}
    with Reader(path) as r:
        for conn, stamp, raw in r.messages():
            out.setdefault(conn.topic, []).append((stamp, ts.deserialize_cdr(raw, conn.msgtype)))
    return out


def test_cli_track_writes_tum_and_rosbag(tmp_path: Path, rng: np.random.Generator) -> None:
    import kse

    d = _drive(rng)
    _write_track_csv(tmp_path / "in.csv", d)
    bag = tmp_path / "bag"
    cmd = [sys.executable, "-m", "kse", "track", str(tmp_path / "in.csv"), str(tmp_path / "o.csv"),
           "--filter", "gsf", "--gating", "gm", "--level", "0.01", "--rosbag", str(bag),
           "--origin", f"{ORIGIN[0]},{ORIGIN[1]}"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    tr = np.genfromtxt(tmp_path / "o.csv", delimiter=",", names=True)
    ok = tr["initialized"] > 0
    tum = read_tum(tmp_path / "o.tum")
    np.testing.assert_array_equal(tum[:, 0], tr["t"][ok])
    np.testing.assert_allclose(tum[:, 1:3], np.c_[tr["x"], tr["y"]][ok], rtol=1e-15)
    cfg = kse.TrackConfig(filter="gsf", gating="gm", reject_level=0.01)
    ref = kse.run_track(d["t"], d["fixes"], d["mix"], cfg)
    assert ref.rejected[30]  # the outlier
    msgs = _read_bag(bag)
    frame = LocalFrame(*ORIGIN)
    _check_fixes(msgs["/kse/fix"], d, frame, ref)
    _check_poses(msgs["/kse/pose"], tr, ok, ref)
    # rewriting replaces the bag; a folder that is not a bag is refused
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "x").write_text("keep")
    cmd[cmd.index(str(bag))] = str(tmp_path / "notabag")
    out = subprocess.run(cmd, capture_output=True, text=True)
    assert out.returncode == 2 and "is not a ROS 2 bag" in out.stderr
    from kse.cli import main

    assert main(["track", str(tmp_path / "in.csv"), str(tmp_path / "o.tum")]) == 2  # not the CSV
    assert (
        main(["track", str(tmp_path / "in.csv"), str(tmp_path / "p.csv"), "--origin", "1,2"]) == 2
    )


def _check_fixes(fixes: list[tuple[int, Any]], d: dict[str, Any], frame: Any, ref: Any) -> None:
    assert len(fixes) == len(d["t"])
    want_ll = frame.to_latlon(d["fixes"])
    want_cov = fix_covariances_enu(d["mix"], np.asarray(ref.states)[:, 2])
    for i, (stamp, m) in enumerate(fixes):
        assert stamp == round(d["t"][i] * 1e9)
        assert m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 == pytest.approx(d["t"][i])
        c = np.asarray(m.position_covariance).reshape(3, 3)
        if not np.isfinite(d["fixes"][i]).all():
            assert m.status.status == -1 and np.isnan(m.latitude)
            assert m.position_covariance_type == 0
            continue
        assert m.status.status == (-1 if ref.rejected[i] else 0)
        assert m.position_covariance_type == 3  # COVARIANCE_TYPE_KNOWN
        np.testing.assert_allclose([m.latitude, m.longitude], want_ll[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(c[:2, :2], want_cov[i], rtol=1e-12)
        assert c[2, 2] == 1e6 and np.isnan(m.altitude)


def _check_poses(poses: list[tuple[int, Any]], tr: Any, ok: np.ndarray, ref: Any) -> None:
    assert len(poses) == int(ok.sum())
    covs = np.asarray(ref.covs)[ok]
    for j, (_, m) in enumerate(poses):
        i = np.flatnonzero(ok)[j]
        assert m.header.frame_id == "map"
        p, q = m.pose.pose.position, m.pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], [tr["x"][i], tr["y"][i], 0.0], rtol=1e-15)
        yaw = quaternion_yaw([[q.x, q.y, q.z, q.w]])[0]
        assert abs(np.angle(np.exp(1j * (yaw - tr["theta"][i])))) < 1e-12
        c = np.asarray(m.pose.covariance).reshape(6, 6)
        sel = [0, 1, 5]
        np.testing.assert_allclose(c[np.ix_(sel, sel)], covs[j][:3, :3], rtol=1e-15)
        pxy = [[tr["p_xx"][i], tr["p_xy"][i]], [tr["p_xy"][i], tr["p_yy"][i]]]
        np.testing.assert_allclose(c[:2, :2], pxy, rtol=1e-12)
        assert np.all(np.diag(c)[2:5] == 1e6)
