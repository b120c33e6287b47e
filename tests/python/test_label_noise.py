# SPDX-License-Identifier: Apache-2.0
"""A reference image's stated GPS accuracy as the noise of the fixes it gives (issue 27):
``kse.app.localize.with_label_noise`` against the sum of covariances and Monte Carlo; the
optional dataset fields ``fix_gps_sigma`` and ``other_inliers`` round-trip, older files read,
bad values are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kse.app.localize import with_label_noise
from kse.frontend.index import ReferenceTable
from kse.frontend.pipeline import fix_gps_sigma
from kse.gmm import covs_from_params_batch
from kse.io.dataset import Traversal, read_traversal, write_traversal


def _params(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    w = rng.dirichlet(np.ones(k), n)
    sig = rng.uniform(0.3, 20.0, (n, k, 2))
    rho = rng.uniform(-0.95, 0.95, (n, k))
    return np.concatenate([w[..., None], sig, rho[..., None]], axis=-1)


def test_label_noise_adds_sigma_squared_to_every_component_covariance() -> None:
    rng = np.random.default_rng(3)
    par = _params(rng, 40, 3)
    sigma = rng.uniform(0.5, 15.0, 40)
    sigma[[4, 9]] = np.nan  # no accuracy stated: the row stays as it is
    got = with_label_noise(par, sigma)
    want = covs_from_params_batch(par) + np.where(np.isnan(sigma), 0, sigma**2)[
        :, None, None, None
    ] * np.eye(2)
    np.testing.assert_allclose(covs_from_params_batch(got), want, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(got[..., 0], par[..., 0])  # the weights are kept
    np.testing.assert_array_equal(got[[4, 9]], par[[4, 9]])
    np.testing.assert_array_equal(with_label_noise(par, None), par)
    assert with_label_noise(par, sigma) is not par  # a copy: the input is not changed


def test_label_noise_matches_monte_carlo_of_the_summed_errors() -> None:
    """The fix error is the network's error plus an independent isotropic label error; the
    covariance of draws of that sum matches the returned component's (5 standard errors)."""
    rng = np.random.default_rng(11)
    sx, sy, rho, s = 3.0, 0.8, 0.6, 2.5
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    n = 400_000
    e = rng.multivariate_normal([0, 0], cov, n) + rng.normal(0, s, (n, 2))
    got = covs_from_params_batch(with_label_noise(np.array([[[1.0, sx, sy, rho]]]), np.array([s])))
    emp = np.cov(e.T)
    se = np.sqrt((got[0, 0] ** 2 + np.outer(np.diag(got[0, 0]), np.diag(got[0, 0]))) / n)
    assert np.all(np.abs(emp - got[0, 0]) < 5 * se)


def test_label_noise_bad_sigma_is_named() -> None:
    par = np.array([[[1.0, 2.0, 2.0, 0.0]], [[1.0, 2.0, 2.0, 0.0]]])
    with pytest.raises(ValueError, match=r"sigma: must have shape \(2,\)"):
        with_label_noise(par, np.ones(3))
    with pytest.raises(ValueError, match="sigma: must be metres > 0"):
        with_label_noise(par, np.array([1.0, -1.0]))


def test_fix_gps_sigma_reads_the_fixing_reference() -> None:
    def table(sigma: np.ndarray | None) -> ReferenceTable:
        n = 3
        return ReferenceTable(
            np.zeros(n, np.int32), np.arange(n), np.arange(n, dtype=float), np.zeros((n, 2)),
            np.zeros(n), ["a", "b", "c"], [{"name": "r", "image_size": [8, 8]}],
            np.full((n, 2), 8, np.int32), sigma,
        )  # fmt: skip

    refs = table(np.array([1.5, np.nan, 4.0]))
    got = fix_gps_sigma(refs, np.array([2, -1, 0, 1]))
    np.testing.assert_array_equal(got, [4.0, np.nan, 1.5, np.nan])  # type: ignore[arg-type]
    assert fix_gps_sigma(table(None), np.array([0])) is None
    with pytest.raises(ValueError, match="gps_sigma: must hold one value per reference"):
        table(np.array([1.0, 0.0, 2.0]))


def _query(n: int = 4, **extra: object) -> Traversal:
    return Traversal(
        "q", "query", "sunny", "eval", np.arange(n, dtype=float), np.zeros((n, 2)), np.zeros(n),
        fix_xy=np.ones((n, 2)), ref_traversal=np.zeros(n, np.int32),
        ref_index=np.zeros(n, np.int64), match_offsets=np.zeros(n + 1, np.int64),
        kp_q=np.zeros((0, 2), np.float32), kp_r=np.zeros((0, 2), np.float32),
        scores=np.zeros(0, np.float32), class_q=np.zeros(0, np.uint8),
        class_r=np.zeros(0, np.uint8), **extra,  # type: ignore[arg-type]
    )  # fmt: skip


def test_dataset_fields_round_trip_older_files_read_and_bad_values_are_named(
    tmp_path: Path,
) -> None:
    sig = np.array([2.0, np.nan, 5.5, 1.0])
    other = np.array([0, -1, 12, 3], np.int64)
    write_traversal(tmp_path / "new.h5", _query(fix_gps_sigma=sig, other_inliers=other))
    back = read_traversal(tmp_path / "new.h5")
    np.testing.assert_array_equal(back.fix_gps_sigma, sig)  # type: ignore[arg-type]
    np.testing.assert_array_equal(back.other_inliers, other)  # type: ignore[arg-type]
    write_traversal(tmp_path / "old.h5", _query())
    old = read_traversal(tmp_path / "old.h5")
    assert old.fix_gps_sigma is None and old.other_inliers is None
    with pytest.raises(ValueError, match=r"fix_gps_sigma must have shape \(4,\)"):
        _query(fix_gps_sigma=sig[:3]).validate()
    with pytest.raises(ValueError, match="fix_gps_sigma must be metres > 0"):
        _query(fix_gps_sigma=np.array([1.0, 0.0, 1.0, 1.0])).validate()
    with pytest.raises(ValueError, match=r"other_inliers must be >= 0 \(or -1"):
        _query(other_inliers=np.array([0, -2, 0, 0])).validate()
