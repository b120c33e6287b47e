# SPDX-License-Identifier: Apache-2.0
"""Track outputs for other tools: TUM trajectories, GeoJSON, and the per-fix covariance in the
east-north frame that the ROS bag (kse.io.rosbag) and GeoJSON carry (docs/frontend.md, Outputs).

Frames (docs/design.md): the inertial frame is x east, y north, metres; the heading theta is
counter-clockwise from east, so it is REP-103's yaw of a base_link with x forward, y left. A
KSE-Net mixture is in the car frame (x lateral right, y forward); ``fix_covariances_enu``
condenses it to one Gaussian (eq. 9) and rotates it out of the car frame with the heading,
R_enu = M(theta) R_car M(theta)^T, M(theta) = [[sin, cos], [-cos, sin]].
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from kse.io.atomic import atomic_write

__all__ = [
    "fix_covariances_enu",
    "quaternion_yaw",
    "read_tum",
    "track_geojson",
    "write_tum",
    "yaw_quaternion",
]


def yaw_quaternion(theta: npt.ArrayLike) -> np.ndarray:
    """(N, 4) unit quaternions (qx, qy, qz, qw) of a rotation by theta (rad) about z."""
    th = np.asarray(theta, np.float64).reshape(-1)
    if not np.all(np.isfinite(th)):
        raise ValueError("theta: must be finite (rad)")
    h = 0.5 * th
    z = np.zeros_like(h)
    return np.stack([z, z, np.sin(h), np.cos(h)], axis=1)


def quaternion_yaw(q: npt.ArrayLike) -> np.ndarray:
    """The yaw (rad, in (-pi, pi]) of (N, 4) quaternions (qx, qy, qz, qw) (ZYX convention)."""
    a = np.asarray(q, np.float64).reshape(-1, 4)
    x, y, z, w = a.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _steps(states: npt.ArrayLike, t: npt.ArrayLike, initialized: npt.ArrayLike | None) -> Any:
    s = np.asarray(states, np.float64)
    tt = np.asarray(t, np.float64)
    if s.ndim != 2 or s.shape[1] < 3:
        raise ValueError(f"states: must have shape (N, >=3) (x, y, theta, ...), got {s.shape}")
    if tt.shape != (len(s),):
        raise ValueError(f"t: must have shape ({len(s)},), got {tt.shape}")
    ok = np.ones(len(s), bool) if initialized is None else np.asarray(initialized, bool)
    if ok.shape != (len(s),):
        raise ValueError(f"initialized: must have shape ({len(s)},), got {ok.shape}")
    return s, tt, ok


def write_tum(
    path: str | os.PathLike[str],
    t: npt.ArrayLike,
    states: npt.ArrayLike,
    initialized: npt.ArrayLike | None = None,
) -> Path:
    """The track as a TUM trajectory: ``timestamp tx ty tz qx qy qz qw`` per step (space
    separated, seconds and metres; x east, y north, z = 0; the quaternion of the yaw theta).
    Steps with ``initialized`` False (before the filter started) are left out. Atomic."""
    s, tt, ok = _steps(states, t, initialized)
    if not np.all(np.isfinite(s[ok, :3])) or not np.all(np.isfinite(tt[ok])):
        raise ValueError("states, t: must be finite where initialized")
    q = yaw_quaternion(s[ok, 2])
    rows = np.column_stack([tt[ok], s[ok, 0], s[ok, 1], np.zeros(int(ok.sum())), q])
    path = Path(path)
    with atomic_write(path, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw (kse: x east, y north, m; yaw CCW from east)\n")
        for r in rows:
            fh.write(" ".join(repr(float(v)) for v in r) + "\n")
    return path


def read_tum(path: str | os.PathLike[str]) -> np.ndarray:
    """(N, 8) rows of a TUM trajectory file ('#' lines are comments)."""
    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        v = line.split()
        if len(v) != 8:
            raise ValueError(f"{path}:{i}: a TUM line has 8 numbers, got {len(v)}")
        rows.append([float(x) for x in v])
    return np.array(rows, np.float64).reshape(-1, 8)


def fix_covariances_enu(mixtures: npt.ArrayLike, headings: npt.ArrayLike) -> np.ndarray:
    """(N, 2, 2) east-north covariances (m^2) of (N, K, 4) car-frame mixtures: each condensed
    to one zero-mean Gaussian (sum_k w_k C_k) and rotated with its heading (rad)."""
    from kse.gmm import car_to_inertial_batch, condense_batch

    mix = np.asarray(mixtures, np.float64)
    th = np.asarray(headings, np.float64)
    if mix.ndim != 3 or mix.shape[2] != 4:
        raise ValueError(f"mixtures: must have shape (N, K, 4), got {mix.shape}")
    if th.shape != (len(mix),):
        raise ValueError(f"headings: must have shape ({len(mix)},), got {th.shape}")
    if len(mix) == 0:
        return np.zeros((0, 2, 2))
    return np.asarray(car_to_inertial_batch(condense_batch(mix), th))


def _num(v: float) -> float | None:
    """JSON has no NaN: None (null) instead."""
    return float(v) if math.isfinite(v) else None


def _sigma(c: np.ndarray) -> float | None:
    """sqrt(trace) of a 2x2 covariance: the RMS radial spread, metres."""
    return _num(float(np.sqrt(max(c[0, 0] + c[1, 1], 0.0))))


def track_geojson(
    t: npt.ArrayLike,
    track_latlon: npt.ArrayLike,
    track_covs: npt.ArrayLike,
    initialized: npt.ArrayLike,
    fix_latlon: npt.ArrayLike,
    fix_covs: npt.ArrayLike,
    rejected: npt.ArrayLike,
    properties: dict[str, Any] | None = None,
    fix_properties: dict[str, npt.ArrayLike] | None = None,
) -> dict[str, Any]:
    """An RFC 7946 FeatureCollection ([lon, lat], WGS84) of a track of any length: the
    initialised track states as a LineString (two or more) or a Point (one; none: no feature)
    with per-vertex ``t`` and ``sigma_m``; each frame with a fix as a Point with ``t``,
    ``sigma_m`` (of the fix's condensed covariance), ``track_sigma_m`` and ``rejected``.
    ``fix_properties``: more per-frame values for the fix Points (e.g. n_kpm). No NaN is
    written (JSON has none): unknown values are null."""
    tt = np.asarray(t, np.float64)
    n = len(tt)
    tl, fl = np.asarray(track_latlon, np.float64), np.asarray(fix_latlon, np.float64)
    tc, fc = np.asarray(track_covs, np.float64), np.asarray(fix_covs, np.float64)
    ok = np.asarray(initialized, bool) & np.all(np.isfinite(tl), axis=1)
    rej = np.asarray(rejected, bool)
    for name, a, shape in (("track_latlon", tl, (n, 2)), ("fix_latlon", fl, (n, 2))):
        if a.shape != shape:
            raise ValueError(f"{name}: must have shape {shape}, got {a.shape}")
    for name, a in (("track_covs", tc), ("fix_covs", fc)):
        if a.ndim != 3 or len(a) != n or a.shape[1] < 2 or a.shape[2] < 2:
            raise ValueError(f"{name}: must have shape ({n}, >=2, >=2), got {a.shape}")
    coords = [[float(lo), float(la)] for la, lo in tl[ok]]
    props = {"name": "filtered track", **(properties or {})}
    props["t"] = [float(v) for v in tt[ok]]
    props["sigma_m"] = [_sigma(c) for c in tc[ok]]
    feats: list[dict[str, Any]] = []
    if len(coords) >= 2:
        feats.append(_feature({"type": "LineString", "coordinates": coords}, props))
    elif len(coords) == 1:
        props["t"], props["sigma_m"] = props["t"][0], props["sigma_m"][0]
        feats.append(_feature({"type": "Point", "coordinates": coords[0]}, props))
    extra = {k: np.asarray(v) for k, v in (fix_properties or {}).items()}
    for i in np.flatnonzero(np.all(np.isfinite(fl), axis=1)):
        p: dict[str, Any] = {"t": float(tt[i]), "kind": "fix"}
        p.update({k: v[i].item() for k, v in extra.items()})
        p["sigma_m"] = _sigma(fc[i])
        p["track_sigma_m"] = _sigma(tc[i])
        p["rejected"] = bool(rej[i])
        feats.append(_feature({"type": "Point", "coordinates": [fl[i, 1], fl[i, 0]]}, p))
    return {"type": "FeatureCollection", "features": feats}


def _feature(geometry: dict[str, Any], properties: dict[str, Any]) -> dict[str, Any]:
    if geometry["type"] == "Point":
        geometry = {"type": "Point", "coordinates": [float(v) for v in geometry["coordinates"]]}
    return {"type": "Feature", "geometry": geometry, "properties": properties}
