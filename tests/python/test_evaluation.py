# SPDX-License-Identifier: Apache-2.0
import numpy as np
import pytest
from scipy import stats

import kse
from kse.eval import measurement as ev


def test_d2_gaussian_matches_scipy_mahalanobis(rng: np.random.Generator) -> None:
    a = rng.normal(size=(50, 2, 2))
    covs = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)
    e = rng.normal(size=(50, 2))
    want = [e[i] @ np.linalg.inv(covs[i]) @ e[i] for i in range(50)]
    np.testing.assert_allclose(ev.d2_gaussian(e, covs), want, rtol=1e-10)


def test_coverage_of_exact_gaussian_samples_matches_levels(rng: np.random.Generator) -> None:
    cov = np.array([[4.0, 1.2], [1.2, 1.0]])
    e = rng.multivariate_normal([0, 0], cov, size=200_000)
    cov_obs = ev.coverage(ev.d2_gaussian(e, cov))
    np.testing.assert_allclose(cov_obs, ev.LEVELS, atol=0.004)
    assert ev._chi2_2_ppf(0.954) == pytest.approx(stats.chi2.ppf(0.954, 2), rel=1e-12)


def test_params_round_trip_and_condensed_covariance(rng: np.random.Generator) -> None:
    params = np.array([[[0.7, 1.0, 2.0, 0.3], [0.3, 3.0, 0.5, -0.5]]])
    r1 = np.array([[1.0, 0.6], [0.6, 4.0]])
    r2 = np.array([[9.0, -0.75], [-0.75, 0.25]])
    np.testing.assert_allclose(kse.condense_batch(params)[0], 0.7 * r1 + 0.3 * r2, rtol=1e-12)
    back = ev.params_from_covs(r1)
    np.testing.assert_allclose(back[0, 0], [1.0, 1.0, 2.0, 0.3], rtol=1e-12)


def test_constant_covariance_is_quantile_matched(rng: np.random.Generator) -> None:
    cov = np.array([[9.0, 0.0], [0.0, 1.0]])
    e = rng.multivariate_normal([0, 0], cov, size=100_000)
    e[5] = np.nan
    # on Gaussian errors the quantile-matched covariance equals the true one
    np.testing.assert_allclose(ev.constant_covariance(e), cov, rtol=0.03, atol=0.03)
    # on heavy-tailed errors it still covers exactly 68.3 % of the validation set
    e[:5000] *= 30.0
    c = ev.constant_covariance(e)
    ok = e[np.isfinite(e).all(1)]
    assert np.mean(ev.d2_gaussian(ok, c) <= stats.chi2.ppf(0.683, 2)) == pytest.approx(
        0.683, abs=1e-3
    )
    with pytest.raises(ValueError, match="errors_val"):
        ev.constant_covariance(e[:2])


def test_nkpm_model_recovers_binned_sigma(rng: np.random.Generator) -> None:
    n = rng.integers(10, 500, size=40_000)
    true_sigma = np.where(n < 100, 8.0, 1.5)
    e = rng.normal(size=(n.size, 2)) * true_sigma[:, None]
    m = ev.NkpmModel.fit(n, e, bins=8)
    assert m.sigma(np.array([20]))[0] == pytest.approx(8.0, rel=0.05)
    assert m.sigma(np.array([450]))[0] == pytest.approx(1.5, rel=0.05)
    p = m.params(np.array([20, 450]))
    assert p.shape == (2, 1, 4) and np.all(p[:, 0, 0] == 1.0)
    with pytest.raises(ValueError, match="n_kpm"):
        ev.NkpmModel.fit(n[:5], e[:5], bins=8)


def test_hpd_level_of_one_gaussian_is_chi2_cdf_of_mahalanobis(rng: np.random.Generator) -> None:
    n = 300
    sx, sy = rng.uniform(0.5, 5, n), rng.uniform(0.5, 5, n)
    rho = rng.uniform(-0.9, 0.9, n)
    params = np.stack([np.ones(n), sx, sy, rho], axis=1)[:, None, :]
    e = rng.normal(size=(n, 2)) * 3
    d2 = ev.d2_gaussian(e, kse.condense_batch(params))
    want = stats.chi2.cdf(d2, 2)
    got = ev.hpd_level(e, params, samples=20_000, seed=1)
    assert np.max(np.abs(got - want)) < 5 * 0.5 / np.sqrt(20_000)


def test_hpd_level_exact_and_monte_carlo_agree(rng: np.random.Generator) -> None:
    n = 40
    w = rng.dirichlet(np.ones(3), size=n)
    sig = rng.uniform(0.2, 4.0, size=(n, 3, 2))
    rho = rng.uniform(-0.9, 0.9, size=(n, 3))
    params = np.stack([w, sig[..., 0], sig[..., 1], rho], axis=-1)
    e = rng.normal(size=(n, 2)) * 2
    exact = ev.hpd_level(e, params)
    mc = ev.hpd_level(e, params, samples=20_000, seed=5, method="monte_carlo")
    assert np.max(np.abs(exact - mc)) < 5 * 0.5 / np.sqrt(20_000)
    # samples and seed only apply to the Monte Carlo estimate
    np.testing.assert_array_equal(ev.hpd_level(e, params, samples=10, seed=99), exact)
    with pytest.raises(ValueError, match="method"):
        ev.hpd_level(e, params, method="quadrature")
    with pytest.raises(ValueError, match="samples"):
        ev.hpd_level(e, params, samples=5, method="monte_carlo")
    far = np.full((n, 2), 1e6)
    d2 = ev.d2_hpd(far, params)  # level 1: clipped below 1, d^2 finite
    assert np.all(np.isfinite(d2)) and np.all(d2 > 70.0)


def test_hpd_level_is_uniform_for_errors_from_the_mixture(rng: np.random.Generator) -> None:
    n = 4000
    params = np.array([[0.7, 1.0, 1.5, 0.2], [0.3, 8.0, 20.0, -0.5]])
    p = np.tile(params, (n, 1, 1))
    comp = rng.random(n) < 0.3
    covs = kse.covs_from_params_batch(params[None])[0]
    e = np.where(
        comp[:, None],
        rng.multivariate_normal([0, 0], covs[1], n),
        rng.multivariate_normal([0, 0], covs[0], n),
    )
    lv = ev.hpd_level(e, p, samples=2000, seed=2)
    assert stats.kstest(lv, "uniform").pvalue > 0.01
    np.testing.assert_allclose(ev.coverage(ev.d2_hpd(e, p, 2000, 3)), ev.LEVELS, atol=0.025)
    # the paper's 1-D marginalised level is not: well below 68.3 % inside its 68.3 % region
    assert ev.coverage(ev.d2_marginalised(e, p))[0] < 0.62
    with pytest.raises(ValueError, match="params"):
        ev.hpd_level(e, p[:5])


def test_coverage_standard_error_against_closed_forms() -> None:
    """Independent draws: n_eff ~ N and both standard errors ~ sqrt(p (1 - p) / N). Each value
    repeated 50 times in a row (blocks of identical fixes): n_eff ~ N / 50 (the autocorrelation
    falls linearly to 0 over 50 lags: 1 + 2 * sum_{k<50} (1 - k/50) = 50), the standard error
    ~ sqrt(50) times larger, and the bootstrap agrees once its blocks are several times the
    dependence length (200 fixes; 50-fix blocks straddle two runs and read ~18 % low)."""
    from kse.eval.metrics import coverage_standard_error

    rng = np.random.default_rng(4)
    x = rng.random(20_000) < 0.683
    r = coverage_standard_error(x, block=1)
    se = np.sqrt(0.683 * 0.317 / 20_000)
    assert r["coverage"] == pytest.approx(x.mean())
    assert r["n_eff"] == pytest.approx(20_000, rel=0.05)
    assert r["se_acf"] == pytest.approx(se, rel=0.05)
    assert r["se_block"] == pytest.approx(se, rel=0.1)
    y = np.repeat(rng.random(400) < 0.683, 50)
    r = coverage_standard_error(y, block=200)
    assert r["n_eff"] == pytest.approx(400, rel=0.1)
    assert r["se_acf"] == pytest.approx(np.sqrt(50) * se, rel=0.1)
    assert r["se_block"] == pytest.approx(np.sqrt(50) * se, rel=0.15)
    with pytest.raises(ValueError, match="inside"):
        coverage_standard_error([0.5, 1.0])
