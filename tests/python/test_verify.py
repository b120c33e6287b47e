# SPDX-License-Identifier: Apache-2.0
"""Geometric verification (kse.frontend.verify) against known two-view geometry: points seen by
two known pinhole cameras plus random outliers; a plane seen by two cameras; pure noise."""

from __future__ import annotations

import numpy as np
import pytest

from kse.frontend.verify import VerifyConfig, verify_matches

K = np.array([[400.0, 0.0, 480.0], [0.0, 400.0, 300.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _project(x: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    p = (K @ (r @ x.T + t[:, None])).T
    return p[:, :2] / p[:, 2:]


def _scene(rng: np.random.Generator, n_in: int, n_out: int, planar: bool) -> tuple:
    """Matches of two cameras (the second 1.5 m ahead and 0.5 m aside, turned 5 degrees) on
    points 8-40 m ahead (or on a facade plane 15 m ahead), 0.5 px noise, plus random pairs."""
    z = np.full(n_in, 15.0) if planar else rng.uniform(8, 40, n_in)
    x = np.c_[rng.uniform(-0.6, 0.6, n_in) * z, rng.uniform(-0.35, 0.35, n_in) * z, z]
    r2, t2 = _rot_y(np.deg2rad(5.0)), np.array([0.5, 0.0, -1.5])
    a = _project(x, np.eye(3), np.zeros(3)) + rng.normal(0, 0.5, (n_in, 2))
    b = _project(x, r2, t2) + rng.normal(0, 0.5, (n_in, 2))
    # the true fundamental matrix F = K^-T [t]x R K^-1 (x2^T F x1 = 0)
    tx = np.array([[0, -t2[2], t2[1]], [t2[2], 0, -t2[0]], [-t2[1], t2[0], 0]])
    ki = np.linalg.inv(K)
    f_true = ki.T @ tx @ r2 @ ki
    oa = rng.uniform([0, 0], [960, 600], (n_out, 2))
    ob = rng.uniform([0, 0], [960, 600], (n_out, 2))
    return np.r_[a, oa], np.r_[b, ob], n_in, f_true


def _epipolar_px(f: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of b to the epipolar line of a (pixels)."""
    ha, hb = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    line = ha @ f.T
    return np.abs(np.sum(hb * line, axis=1)) / np.hypot(line[:, 0], line[:, 1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_the_inliers_of_known_cameras(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b, n_in, f_true = _scene(rng, 120, 80, planar=False)
    v = verify_matches(a, b, VerifyConfig())
    assert v.model == "F"
    # the oracle: the known cameras; their inliers lie on their true epipolar lines
    truly = np.arange(len(a)) < n_in
    assert np.percentile(_epipolar_px(f_true, a[truly], b[truly]), 95) < 2.0
    assert np.mean(v.inliers[truly]) >= 0.95
    assert np.mean(v.inliers[~truly]) <= 0.05


def test_planar_scene_gets_the_homography() -> None:
    rng = np.random.default_rng(4)
    a, b, n_in, _ = _scene(rng, 80, 40, planar=True)
    v = verify_matches(a, b, VerifyConfig())
    truly = np.arange(len(a)) < n_in
    assert v.model == "H"
    assert np.mean(v.inliers[truly]) >= 0.95 and np.mean(v.inliers[~truly]) <= 0.05


@pytest.mark.parametrize("n", [12, 30, 60])
def test_random_matches_stay_below_the_fix_threshold(n: int) -> None:
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS

    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        a = rng.uniform([0, 0], [960, 600], (n, 2))
        b = rng.uniform([0, 0], [960, 600], (n, 2))
        v = verify_matches(a, b, VerifyConfig())
        assert v.n_inliers < DEFAULT_MIN_INLIERS, (n, seed, v.n_inliers, v.model)


def test_deterministic_and_off_and_too_few() -> None:
    rng = np.random.default_rng(7)
    a, b, _, _ = _scene(rng, 40, 40, planar=False)
    v1 = verify_matches(a, b, VerifyConfig())
    v2 = verify_matches(a, b, VerifyConfig())
    np.testing.assert_array_equal(v1.inliers, v2.inliers)
    off = verify_matches(a, b, VerifyConfig(method="none"))
    assert off.inliers.all() and off.model == ""
    few = verify_matches(a[:11], b[:11], VerifyConfig())
    assert few.n_inliers == 0 and few.model == ""


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"method": "ransac"}, "method must be one of"),
        ({"threshold": 0.0}, "threshold must be > 0"),
        ({"confidence": 1.0}, "confidence must lie in"),
        ({"max_iterations": 0}, "max_iterations must be >= 1"),
        ({"min_matches": 7}, "min_matches must be >= 8"),
        ({"h_share": 1.5}, "h_share must lie in"),
        ({"seed": -1}, "seed must be >= 0"),
    ],
)
def test_config_errors_name_the_field(kw: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        VerifyConfig(**kw)
    with pytest.raises(ValueError, match="one shape"):
        verify_matches(np.zeros((12, 2)), np.zeros((11, 2)), VerifyConfig())
