# SPDX-License-Identifier: Apache-2.0
"""One Gaussian whose update respects the mixture (issue 31 item 4; docs/filters.md "One
Gaussian, mixture update"): the GSF with its bank capped at one component is the sigma-point
filter updated with every noise component and moment-matched back to one Gaussian (an
assumed-density filter). Checked against a Kalman update per component written in numpy (the
position measurement is linear, so the unscented update is the Kalman update exactly) and
against the eq. 9 SPF that the paper's rows use."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import kse

W = np.array([0.6, 0.3, 0.1])
R = np.array([[[2.0, 0.3], [0.3, 4.0]], [[8.0, -1.0], [-1.0, 12.0]], [[400.0, 0.0], [0.0, 900.0]]])


def numpy_adf(m: np.ndarray, p: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per noise component the Kalman update of the position measurement H = [I 0], weighted by
    w_k N(z; H m, H P H^T + R_k), then one Gaussian with the mixture's first two moments."""
    h = np.zeros((2, 5))
    h[0, 0] = h[1, 1] = 1.0
    means, covs, logw = [], [], []
    for w, r in zip(W, R, strict=True):
        s = h @ p @ h.T + r
        k = p @ h.T @ np.linalg.inv(s)
        means.append(m + k @ (z - h @ m))
        covs.append((np.eye(5) - k @ h) @ p)
        logw.append(np.log(w) + stats.multivariate_normal(h @ m, s).logpdf(z))
    a = np.exp(np.array(logw) - max(logw))
    a /= a.sum()
    mean = sum(ai * mi for ai, mi in zip(a, means, strict=True))
    cov = sum(
        ai * (ci + np.outer(mi - mean, mi - mean))
        for ai, mi, ci in zip(a, means, covs, strict=True)
    )
    return mean, cov


@pytest.mark.parametrize("z", [[3.0, -2.0], [40.0, 25.0], [0.1, 0.2]])
def test_the_capped_bank_is_the_moment_matched_mixture_update(z: list[float]) -> None:
    m = np.array([1.0, 2.0, 0.3, 8.0, 0.01])
    p = np.diag([9.0, 16.0, 0.04, 1.0, 0.001])
    p[0, 1] = p[1, 0] = 3.0
    f = kse.GaussianSumFilter(m, p, options=kse.GsfOptions(max_components=1))
    f.update(np.array(z), kse.Gmm2(weights=W, covs=R))
    assert f.size == 1
    mean, cov = numpy_adf(m, p, np.array(z))
    np.testing.assert_allclose(f.mean, mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(f.cov, cov, rtol=1e-8, atol=1e-9)


def test_a_far_fix_moves_the_one_gaussian_less_than_the_condensed_update() -> None:
    """A fix 60 m off: the mixture update explains it by the 20-30 m component and moves the
    position by what that component allows; the eq. 9 update (one Gaussian with the condensed
    covariance, dominated by the narrow components' weight) moves it further towards the fix
    than the mixture's posterior mean says (both against the numpy oracle)."""
    m = np.array([0.0, 0.0, 0.0, 8.0, 0.0])
    p = np.diag([4.0, 4.0, 0.04, 1.0, 0.001])
    z = np.array([60.0, 0.0])
    mean, _ = numpy_adf(m, p, z)
    f = kse.GaussianSumFilter(m, p, options=kse.GsfOptions(max_components=1))
    f.update(z, kse.Gmm2(weights=W, covs=R))
    np.testing.assert_allclose(f.mean, mean, rtol=1e-9, atol=1e-9)
    rc = sum(w * r for w, r in zip(W, R, strict=True))  # eq. 9 (zero means)
    k = p[:2, :2] @ np.linalg.inv(p[:2, :2] + rc)
    condensed_x = (k @ z)[0]
    assert abs(f.mean[0]) < abs(condensed_x)
