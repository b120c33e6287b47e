# SPDX-License-Identifier: Apache-2.0
"""kse.gmm against independent oracles: scipy.stats / scipy.special / scipy.integrate, numpy
reference formulas and seeded Monte Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, optimize, special, stats

import kse

REF_BETA = 2.4672979624672196


# ---- helpers (oracles written with scipy / numpy only) ------------------------------------------


def random_params(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """(n, k, 4) KSE-Net rows with weights on the simplex."""
    w = rng.dirichlet(np.ones(k), size=n)
    sx = rng.uniform(0.1, 5.0, size=(n, k))
    sy = rng.uniform(0.1, 5.0, size=(n, k))
    rho = rng.uniform(-0.95, 0.95, size=(n, k))
    return np.stack([w, sx, sy, rho], axis=-1)


def covs_of(params: np.ndarray) -> np.ndarray:
    sx, sy, rho = params[..., 1], params[..., 2], params[..., 3]
    c = np.empty(params.shape[:-1] + (2, 2))
    c[..., 0, 0] = sx * sx
    c[..., 1, 1] = sy * sy
    c[..., 0, 1] = c[..., 1, 0] = rho * sx * sy
    return c


def random_gmm2(rng: np.random.Generator, k: int, with_means: bool) -> tuple:
    p = random_params(rng, 1, k)[0]
    w, covs = p[:, 0], covs_of(p)
    means = rng.normal(0.0, 2.0, size=(k, 2)) if with_means else np.zeros((k, 2))
    return w, means, covs


def scipy_mixture_sf(w, m, s, x: float) -> float:
    return float(sum(wi * special.ndtr(-(x - mi) / si) for wi, mi, si in zip(w, m, s, strict=True)))


def scipy_beta(w, m, s, tail: float) -> float:
    """The peer path: brentq on the mixture sf written with scipy.special.ndtr."""
    lo = min(mi + si * special.ndtri(1 - tail) for mi, si in zip(m, s, strict=True)) - 1.0
    hi = max(mi + si * special.ndtri(1 - tail) for mi, si in zip(m, s, strict=True)) + 1.0
    return optimize.brentq(
        lambda x: scipy_mixture_sf(w, m, s, x) - tail, lo, hi, xtol=1e-15, rtol=1e-15
    )


def scipy_logpdf(w, means, covs, x: np.ndarray) -> np.ndarray:
    terms = [
        np.log(wi) + np.atleast_1d(stats.multivariate_normal(mean=mi, cov=ci).logpdf(x))
        for wi, mi, ci in zip(w, means, covs, strict=True)
    ]
    return special.logsumexp(np.stack(terms), axis=0)


# ---- Gmm1, tail threshold (eq. 14) --------------------------------------------------------------


def test_threshold_matches_reference() -> None:
    g = kse.Gmm1(weights=[0.6, 0.3, 0.1], means=[0, 0, 0], sigmas=[0.2, 0.5, 1.5])
    assert kse.tail_threshold(g, 0.005) == pytest.approx(REF_BETA, rel=1e-12)


def test_threshold_tail_mass_by_quad(rng: np.random.Generator) -> None:
    for _ in range(20):
        k = int(rng.integers(1, 5))
        w = rng.dirichlet(np.ones(k))
        m = rng.normal(0, 1, k)
        s = rng.uniform(0.1, 3.0, k)
        tail = float(rng.choice([0.25, 0.05, 0.005, 1e-4]))
        beta = kse.tail_threshold(kse.Gmm1(weights=w, means=m, sigmas=s), tail)
        pdf = lambda x, w=w, m=m, s=s: float(np.sum(w * stats.norm.pdf(x, m, s)))  # noqa: E731
        mass, _ = integrate.quad(pdf, beta, np.inf, epsabs=0, epsrel=1e-12, limit=200)
        assert mass == pytest.approx(tail, rel=1e-8)
        assert beta == pytest.approx(scipy_beta(w, m, s, tail), rel=1e-12, abs=1e-13)


def test_threshold_far_tail_matches_scipy_sf() -> None:
    w, m, s = [0.7, 0.3], [0.0, 0.5], [1.0, 4.0]
    g = kse.Gmm1(weights=w, means=m, sigmas=s)
    for tail in [1e-6, 1e-20, 1e-100]:
        beta = kse.tail_threshold(g, tail)
        oracle = float(np.sum(np.asarray(w) * stats.norm.sf(beta, m, s)))
        assert oracle == pytest.approx(tail, rel=1e-11)


def test_threshold_ignores_zero_weight_components() -> None:
    a = kse.Gmm1(weights=[1.0, 0.0], means=[0, 0], sigmas=[1.0, 1e6])
    assert kse.tail_threshold(a, 0.01) == pytest.approx(special.ndtri(0.99), rel=1e-14)


def test_gmm1_cdf_sf_pdf_moments_match_scipy(rng: np.random.Generator) -> None:
    w = rng.dirichlet(np.ones(3))
    m = rng.normal(0, 1, 3)
    s = rng.uniform(0.2, 2.0, 3)
    g = kse.Gmm1(weights=w, means=m, sigmas=s)
    x = np.linspace(-40, 40, 81)
    ref = lambda f: np.sum(w[:, None] * f(x[None, :], m[:, None], s[:, None]), axis=0)  # noqa: E731
    np.testing.assert_allclose(g.pdf(x), ref(stats.norm.pdf), rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(g.cdf(x), ref(stats.norm.cdf), rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(g.sf(x), ref(stats.norm.sf), rtol=1e-13, atol=1e-300)
    assert isinstance(g.sf(1.0), float)
    mean, _ = integrate.quad(lambda t: t * float(np.sum(w * stats.norm.pdf(t, m, s))), -50, 50)
    second, _ = integrate.quad(
        lambda t: t * t * float(np.sum(w * stats.norm.pdf(t, m, s))), -50, 50
    )
    assert g.mean() == pytest.approx(mean, rel=1e-10, abs=1e-12)
    assert g.variance() == pytest.approx(second - mean**2, rel=1e-9)
    assert len(g) == g.size == 3
    np.testing.assert_array_equal(g.weights, w)


def test_normal_quantile_matches_ndtri() -> None:
    p = np.concatenate(
        [
            10.0 ** -np.arange(1, 300, 7.0),
            np.linspace(0.01, 0.99, 99),
            1 - 10.0 ** -np.arange(1, 16),
        ]
    )
    ours = np.array([kse.normal_quantile(float(pi)) for pi in p])
    np.testing.assert_allclose(ours, special.ndtri(p), rtol=2e-15, atol=1e-15)


# ---- chi2 (eq. 12) ------------------------------------------------------------------------------


@pytest.mark.parametrize("nu", [1, 2, 3, 4, 5, 7, 10, 30, 101])
def test_chi2_matches_scipy(nu: int) -> None:
    for p in [1e-12, 1e-4, 0.05, 0.3, 0.5, 0.683, 0.954, 0.99, 0.997, 1 - 1e-9]:
        assert kse.chi2_quantile(p, nu) == pytest.approx(stats.chi2.ppf(p, nu), rel=1e-12)
    for x in [1e-8, 0.1, 1.0, 2.0, nu, 3.0 * nu, 10.0 * nu + 30]:
        assert kse.chi2_cdf(x, nu) == pytest.approx(stats.chi2.cdf(x, nu), rel=1e-12, abs=1e-300)
    assert kse.chi2_quantile(0.0, nu) == 0.0
    assert kse.chi2_cdf(-1.0, nu) == 0.0


def test_chi2_nu2_closed_form() -> None:
    assert kse.chi2_quantile(0.99) == pytest.approx(-2 * math.log(0.01), rel=1e-14)
    assert kse.chi2_quantile(0.99) == pytest.approx(special.chdtri(2, 0.01), rel=1e-15)


# ---- Gmm2: density, sampling, condensation, rotation, marginal ----------------------------------


@pytest.mark.parametrize("with_means", [False, True])
def test_log_pdf_matches_multivariate_normal(rng: np.random.Generator, with_means: bool) -> None:
    w, means, covs = random_gmm2(rng, 3, with_means)
    g = kse.Gmm2(weights=w, covs=covs, means=means if with_means else None)
    x = rng.normal(0, 5, size=(200, 2))
    np.testing.assert_allclose(g.log_pdf(x), scipy_logpdf(w, means, covs, x), rtol=1e-12)
    assert g.log_pdf(x[0]) == pytest.approx(scipy_logpdf(w, means, covs, x[:1])[0], rel=1e-12)


def test_from_params_builds_eq4(rng: np.random.Generator) -> None:
    p = random_params(rng, 1, 3)[0]
    g = kse.Gmm2.from_params(p)
    np.testing.assert_allclose(g.covs, covs_of(p), rtol=1e-15)
    np.testing.assert_array_equal(g.weights, p[:, 0])
    np.testing.assert_array_equal(g.means, np.zeros((3, 2)))


def test_sample_is_seeded_and_matches_condensed_moments(rng: np.random.Generator) -> None:
    w, means, covs = random_gmm2(rng, 3, True)
    g = kse.Gmm2(weights=w, covs=covs, means=means)
    a = g.sample(200_000, seed=7)
    np.testing.assert_array_equal(a, g.sample(200_000, seed=7))
    assert not np.array_equal(a[:10], g.sample(10, seed=8))
    c = g.condense()
    n = len(a)
    # sample mean within 5 standard errors; sample covariance within 5 % (heavy mixtures).
    se = np.sqrt(np.diag(c.cov) / n)
    assert np.all(np.abs(a.mean(axis=0) - c.mean) < 5 * se)
    np.testing.assert_allclose(np.cov(a.T), c.cov, rtol=0.05, atol=0.02 * np.trace(c.cov))
    # component weights: KS-free check of the mixture through the first marginal's cdf.
    marg = stats.kstest(
        a[:, 0],
        lambda t: np.sum(
            w[:, None] * stats.norm.cdf(t, means[:, 0:1], np.sqrt(covs[:, 0, 0:1])), 0
        ),
    )
    assert marg.pvalue > 1e-4


def test_condense_general_form_and_k1_identity(rng: np.random.Generator) -> None:
    w, means, covs = random_gmm2(rng, 4, True)
    c = kse.Gmm2(weights=w, covs=covs, means=means).condense()
    mu = w @ means
    ref = sum(
        wi * (ci + np.outer(mi - mu, mi - mu)) for wi, mi, ci in zip(w, means, covs, strict=True)
    )
    np.testing.assert_allclose(c.mean, mu, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(c.cov, ref, rtol=1e-13)
    for _ in range(10):
        g1 = kse.Gaussian2(mean=rng.normal(size=2), cov=covs_of(random_params(rng, 1, 1))[0, 0])
        back = kse.Gmm2.from_gaussian(g1).condense()
        np.testing.assert_allclose(back.mean, g1.mean, rtol=1e-15)
        np.testing.assert_allclose(back.cov, g1.cov, rtol=1e-15)


def test_rotation_preserves_det_and_trace_and_follows_design(rng: np.random.Generator) -> None:
    # docs/design.md: car (ex, ey) -> ex (sin t, -cos t) + ey (cos t, sin t).
    t = 0.7
    M = kse.inertial_from_car(t)
    np.testing.assert_allclose(M @ [1, 0], [math.sin(t), -math.cos(t)], atol=1e-16)
    np.testing.assert_allclose(M @ [0, 1], [math.cos(t), math.sin(t)], atol=1e-16)
    for _ in range(20):
        w, means, covs = random_gmm2(rng, 3, True)
        theta = float(rng.uniform(-math.pi, math.pi))
        g = kse.Gmm2(weights=w, covs=covs, means=means).car_to_inertial(theta)
        Mt = kse.inertial_from_car(theta)
        np.testing.assert_allclose(np.linalg.det(g.covs), np.linalg.det(covs), rtol=1e-12)
        np.testing.assert_allclose(np.trace(g.covs, axis1=1, axis2=2), np.trace(covs, 0, 1, 2))
        np.testing.assert_allclose(g.covs, Mt @ covs @ Mt.T, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(g.means, means @ Mt.T, rtol=1e-12, atol=1e-14)


def test_shifted_and_transformed(rng: np.random.Generator) -> None:
    w, means, covs = random_gmm2(rng, 2, True)
    g = kse.Gmm2(weights=w, covs=covs, means=means)
    np.testing.assert_allclose(g.shifted([1.0, -2.0]).means, means + [1.0, -2.0])
    R = np.array([[2.0, 0.5], [0.0, 1.0]])
    t = g.transformed(R)
    np.testing.assert_allclose(t.covs, R @ covs @ R.T, rtol=1e-13)
    x = rng.normal(size=(5, 2))
    # density of R X at R x = p(x) / |det R|
    np.testing.assert_allclose(t.log_pdf(x @ R.T), g.log_pdf(x) - math.log(2.0), rtol=1e-12)


def test_marginal_variance_is_dT_sigma_d(rng: np.random.Generator) -> None:
    for _ in range(20):
        w, means, covs = random_gmm2(rng, 3, True)
        g = kse.Gmm2(weights=w, covs=covs, means=means)
        a = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(a), math.sin(a)])
        p = g.marginal(d)
        c = g.condense()
        assert p.variance() == pytest.approx(d @ c.cov @ d, rel=1e-12)
        np.testing.assert_allclose(p.sigmas**2, np.einsum("i,kij,j->k", d, covs, d), rtol=1e-13)
        np.testing.assert_allclose(p.means, (means - w @ means) @ d, atol=1e-13)
        assert p.mean() == pytest.approx(0.0, abs=1e-13)


# ---- probability levels -------------------------------------------------------------------------


def test_probability_level_gaussian_is_chi2_cdf(rng: np.random.Generator) -> None:
    for _ in range(20):
        cov = covs_of(random_params(rng, 1, 1))[0, 0]
        mean = rng.normal(size=2)
        e = rng.normal(0, 3, 2)
        d2 = (e - mean) @ np.linalg.solve(cov, e - mean)
        g = kse.Gaussian2(mean=mean, cov=cov)
        assert kse.probability_level(g, e) == pytest.approx(stats.chi2.cdf(d2, 2), rel=1e-13)


def test_probability_level_gaussian_monte_carlo(rng: np.random.Generator) -> None:
    cov = np.array([[2.0, 0.6], [0.6, 0.5]])
    g = kse.Gaussian2(mean=[0.0, 0.0], cov=cov)
    x = rng.multivariate_normal([0, 0], cov, size=20_000)
    lv = np.array([kse.probability_level(g, xi) for xi in x[:4000]])
    # calibrated: the levels of true errors are uniform
    assert stats.kstest(lv, "uniform").pvalue > 1e-4


def test_probability_level_mixture_monte_carlo(rng: np.random.Generator) -> None:
    w, means, covs = random_gmm2(rng, 3, False)
    g = kse.Gmm2(weights=w, covs=covs)
    x = g.sample(400_000, seed=3)
    for _ in range(5):
        e = rng.normal(0, 2, 2)
        d = e / np.linalg.norm(e)
        mc = np.mean(np.abs(x @ d) <= np.linalg.norm(e))
        se = math.sqrt(mc * (1 - mc) / len(x))
        assert kse.probability_level(g, e) == pytest.approx(mc, abs=5 * se + 1e-12)


def test_probability_level_mixture_consistent_with_threshold(rng: np.random.Generator) -> None:
    for _ in range(10):
        w, means, covs = random_gmm2(rng, 3, True)
        g = kse.Gmm2(weights=w, covs=covs, means=means)
        a = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(a), math.sin(a)])
        for level in [0.683, 0.954, 0.997]:
            beta = kse.tail_threshold(g.marginal(d), (1 - level) / 2)
            e = w @ means + beta * d
            assert kse.probability_level(g, e) == pytest.approx(level, rel=1e-12)
    assert kse.probability_level(g, w @ means) == 0.0


# ---- exact HPD level ----------------------------------------------------------------------------

HPD_MC_DRAWS = 1_000_000


def numpy_mixture_draws(
    rng: np.random.Generator, w: np.ndarray, means: np.ndarray, covs: np.ndarray, n: int
) -> np.ndarray:
    """n draws of the mixture with numpy only (component by weight, then mean + L z)."""
    comp = rng.choice(len(w), size=n, p=w)
    z = rng.standard_normal((n, 2))
    chol = np.linalg.cholesky(covs)
    return means[comp] + np.einsum("nij,nj->ni", chol[comp], z)


def numpy_logpdf(w: np.ndarray, means: np.ndarray, covs: np.ndarray, x: np.ndarray) -> np.ndarray:
    """ln p at points x (N, 2), written out with numpy (vectorised for the 10^6 draws)."""
    inv = np.linalg.inv(covs)
    logc = np.log(w) - np.log(2.0 * np.pi) - 0.5 * np.log(np.linalg.det(covs))
    terms = np.empty((x.shape[0], len(w)))
    for k in range(len(w)):
        d0, d1 = x[:, 0] - means[k, 0], x[:, 1] - means[k, 1]
        q = inv[k, 0, 0] * d0 * d0 + 2.0 * inv[k, 0, 1] * d0 * d1 + inv[k, 1, 1] * d1 * d1
        terms[:, k] = logc[k] - 0.5 * q
    top = terms.max(axis=1)
    return top + np.log(np.exp(terms - top[:, None]).sum(axis=1))


def hpd_mixture(rng: np.random.Generator, k: int, with_means: bool) -> tuple:
    """Random weights, sigmas log-uniform over 3 orders of magnitude, |rho| <= 0.95."""
    w = rng.dirichlet(np.ones(k))
    sig = np.exp(rng.uniform(np.log(0.01), np.log(10.0), (k, 2)))
    rho = rng.uniform(-0.95, 0.95, k)
    params = np.stack([w, sig[:, 0], sig[:, 1], rho], axis=1)
    means = rng.normal(0.0, 2.0, (k, 2)) if with_means else np.zeros((k, 2))
    return w, means, covs_of(params), params


@pytest.mark.parametrize("with_means", [False, True])
def test_hpd_level_matches_monte_carlo(with_means: bool) -> None:
    """12 mixtures per case (K = 2, 3, 5), query points at the modes, between modes, typical
    and far: the exact level within 5 standard errors of a 10^6-draw Monte Carlo (numpy draws
    and densities; fixed seeds), and within 0.5 points everywhere."""
    rng = np.random.default_rng(2024 + with_means)
    worst = 0.0
    for trial in range(12):
        k = (2, 3, 5)[trial % 3]
        w, means, covs, params = hpd_mixture(rng, k, with_means)
        y = numpy_mixture_draws(rng, w, means, covs, HPD_MC_DRAWS)
        lp_y = np.sort(numpy_logpdf(w, means, covs, y))
        spread = np.sqrt(np.max(np.linalg.eigvalsh(covs)))
        x = np.concatenate(
            [
                means,
                0.5 * (means[:-1] + means[1:]),  # between modes
                y[:6],  # typical points
                means[0] + spread * rng.normal(0.0, 3.0, (3, 2)),  # far out
            ]
        )
        lp_x = numpy_logpdf(w, means, covs, x)
        mc = 1.0 - np.searchsorted(lp_y, lp_x, side="left") / HPD_MC_DRAWS
        if with_means:
            g = kse.Gmm2(weights=w, covs=covs, means=means)
            exact = np.array([kse.hpd_level(g, xi) for xi in x])
        else:
            exact = kse.hpd_level_batch(np.broadcast_to(params, (len(x), k, 4)), x)
        se = np.sqrt(mc * (1.0 - mc) / HPD_MC_DRAWS)
        err = np.abs(exact - mc)
        assert np.all(err <= 5.0 * se + 2e-6), (trial, k, x[np.argmax(err - 5 * se)], err.max())
        worst = max(worst, float(err.max()))
    assert worst <= 0.005


def test_hpd_level_of_one_gaussian_is_chi2_cdf(rng: np.random.Generator) -> None:
    for _ in range(20):
        p = random_params(rng, 1, 1)[0]
        cov = covs_of(p)[0]
        mean = rng.normal(0.0, 1.0, 2)
        x = mean + rng.normal(0.0, 3.0, 2)
        d2 = float((x - mean) @ np.linalg.solve(cov, x - mean))
        want = stats.chi2.cdf(d2, 2)
        assert kse.hpd_level(kse.Gaussian2(mean=mean, cov=cov), x) == pytest.approx(want, abs=1e-13)
        g = kse.Gmm2(weights=[1.0], covs=[cov], means=[mean])
        assert kse.hpd_level(g, x) == pytest.approx(want, abs=1e-13)
        lv = kse.hpd_level_batch(p[None], (x - mean)[None])
        assert lv[0] == pytest.approx(want, abs=1e-13)
    assert kse.hpd_level(kse.Gaussian2(), [1e300, -1e300]) == 1.0


def test_hpd_level_batch_equals_single_call(rng: np.random.Generator) -> None:
    for k in (1, 2, 3, 5):
        n = 12
        p = random_params(rng, n, k)
        e = rng.normal(0.0, 3.0, (n, 2))
        e[0] = 0.0
        lv = kse.hpd_level_batch(p, e)
        assert lv.shape == (n,) and np.all((lv >= 0.0) & (lv <= 1.0))
        assert lv[0] <= 1e-12  # the common centre is the mode
        single = [kse.hpd_level(kse.Gmm2.from_params(p[i]), e[i]) for i in range(n)]
        np.testing.assert_allclose(lv, single, rtol=0.0, atol=1e-9)
        np.testing.assert_array_equal(kse.hpd_level_batch(p, e), lv)  # deterministic
    assert kse.hpd_level_batch(np.zeros((0, 3, 4)), np.zeros((0, 2))).shape == (0,)


def test_hpd_level_bad_input_names_the_argument(rng: np.random.Generator) -> None:
    g = kse.Gmm2(weights=[0.5, 0.5], covs=[np.eye(2), 2 * np.eye(2)])
    for x in ([np.nan, 0.0], [0.0, np.inf]):
        with pytest.raises(ValueError, match="x: must be finite"):
            kse.hpd_level(g, x)
        with pytest.raises(ValueError, match="x: must be finite"):
            kse.hpd_level(kse.Gaussian2(), x)
    with pytest.raises(ValueError, match=r"x: must have shape \(2,\)"):
        kse.hpd_level(g, [1.0, 2.0, 3.0])
    p = random_params(rng, 5, 3)
    e = np.ones((5, 2))
    bad = e.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"errors\[3\].*finite"):
        kse.hpd_level_batch(p, bad)
    with pytest.raises(ValueError, match=r"errors: must have shape \(5, 2\)"):
        kse.hpd_level_batch(p, np.ones((4, 2)))
    badp = p.copy()
    badp[2, 1, 3] = -1.0
    with pytest.raises(ValueError, match=r"params\[2\].*rho"):
        kse.hpd_level_batch(badp, e)
    with pytest.raises(ValueError, match=r"params: must have shape \(N, K, 4\)"):
        kse.hpd_level_batch(p[..., :3], e)


# ---- gating (eqs. 12, 15) -----------------------------------------------------------------------


def test_chi2_gate_matches_scipy(rng: np.random.Generator) -> None:
    for _ in range(50):
        S = covs_of(random_params(rng, 1, 1))[0, 0]
        nu = rng.normal(0, 4, 2)
        r = kse.chi2_gate(nu, S, 0.01)
        d2 = nu @ np.linalg.solve(S, nu)
        assert r.d2 == pytest.approx(d2, rel=1e-12)
        assert r.threshold == pytest.approx(stats.chi2.ppf(0.99, 2), rel=1e-14)
        assert r.reject == (d2 > stats.chi2.ppf(0.99, 2))
    assert not kse.chi2_gate([1e3, 0], np.eye(2), 0.0).reject
    assert "Chi2GateResult(d2=" in repr(r)


def test_gm_gate_betas_match_scipy(rng: np.random.Generator) -> None:
    for _ in range(20):
        w, means, covs = random_gmm2(rng, 3, False)
        meas = kse.Gmm2(weights=w, covs=covs)
        pw, pm, pc = random_gmm2(rng, 2, True)
        pred = kse.Gmm2(weights=pw, covs=pc, means=pm)
        nu = rng.normal(0, 6, 2)
        r = kse.gm_gate(nu, meas, pred, 0.05)
        d = nu / np.linalg.norm(nu)
        bm = scipy_beta(w, np.zeros(3), np.sqrt(np.einsum("i,kij,j->k", d, covs, d)), 0.025)
        bp = scipy_beta(pw, (pm - pw @ pm) @ d, np.sqrt(np.einsum("i,kij,j->k", d, pc, d)), 0.025)
        assert r.distance == pytest.approx(np.linalg.norm(nu), rel=1e-15)
        assert r.beta_meas == pytest.approx(bm, rel=1e-12)
        assert r.beta_pred == pytest.approx(bp, rel=1e-12)
        assert r.reject == (np.linalg.norm(nu) > bm + bp)
    g = kse.Gaussian2(cov=np.diag([4.0, 1.0]))
    r = kse.gm_gate([0.0, 3.0], meas, g, 0.01)
    assert r.beta_pred == pytest.approx(1.0 * special.ndtri(0.995), rel=1e-13)
    zero = kse.gm_gate([0.0, 0.0], meas, g, 0.01)
    assert (zero.distance, zero.beta_meas, zero.beta_pred, zero.reject) == (0.0, 0.0, 0.0, False)
    assert not kse.gm_gate([1e6, 0.0], meas, g, 0.0).reject
    assert "GmGateResult(distance=" in repr(r)


def test_mixture_chi2_gate_d2_is_the_smallest_pair_distance(rng: np.random.Generator) -> None:
    # Oracle: numpy over every (prediction, measurement) pair, residuals about the pair means.
    for _ in range(30):
        mw, mm, mc = random_gmm2(rng, 3, True)
        pw, pm, pc = random_gmm2(rng, 2, True)
        meas = kse.Gmm2(weights=mw, covs=mc, means=mm)
        pred = kse.Gmm2(weights=pw, covs=pc, means=pm)
        nu = rng.normal(0, 6, 2)
        z = nu + pw @ pm + mw @ mm
        d2 = min(
            (z - pm[j] - mm[k]) @ np.linalg.solve(pc[j] + mc[k], z - pm[j] - mm[k])
            for j in range(2)
            for k in range(3)
        )
        r = kse.mixture_chi2_gate(nu, meas, pred, 0.01)
        assert r.d2 == pytest.approx(d2, rel=1e-11)
        assert r.threshold == pytest.approx(stats.chi2.ppf(0.99, 2), rel=1e-14)
        assert r.reject == (d2 > stats.chi2.ppf(0.99, 2))
    # One pair: exactly the chi2 gate on the summed covariance.
    g = kse.Gaussian2(cov=np.array([[4.0, 1.0], [1.0, 2.0]]))
    one = kse.Gmm2(weights=[1.0], covs=[np.diag([1.0, 3.0])])
    for nu in rng.normal(0, 4, (20, 2)):
        a = kse.mixture_chi2_gate(nu, one, g, 0.025)
        b = kse.chi2_gate(nu, np.array([[5.0, 1.0], [1.0, 5.0]]), 0.025)
        assert a.d2 == pytest.approx(b.d2, rel=1e-13) and a.reject == b.reject
    assert not kse.mixture_chi2_gate([1e6, 0.0], one, g, 0.0).reject
    with pytest.raises(ValueError, match="reject_level"):
        kse.mixture_chi2_gate([1.0, 0.0], one, g, 1.0)
    with pytest.raises(ValueError, match="innovation"):
        kse.mixture_chi2_gate([np.nan, 0.0], one, g, 0.01)


@pytest.mark.parametrize("level", [0.01, 0.025, 0.1])
def test_mixture_chi2_gate_never_rejects_more_than_its_level(
    rng: np.random.Generator, level: float
) -> None:
    """Data drawn from the predictive mixture itself (prediction x measurement pairs): the
    false-rejection rate is at most the level (one-sided binomial bound), unlike eq. (15)."""
    n = 20000
    for trial in range(3):
        mw, mm, mc = random_gmm2(rng, 3, trial > 0)
        pw, pm, pc = random_gmm2(rng, 2, True)
        meas = kse.Gmm2(weights=mw, covs=mc, means=mm)
        pred = kse.Gmm2(weights=pw, covs=pc, means=pm)
        j = rng.choice(2, size=n, p=pw)
        k = rng.choice(3, size=n, p=mw)
        chol = np.linalg.cholesky(pc[j] + mc[k])
        z = pm[j] + mm[k] + np.einsum("nij,nj->ni", chol, rng.normal(size=(n, 2)))
        centre = pw @ pm + mw @ mm
        rejected = sum(kse.mixture_chi2_gate(zi - centre, meas, pred, level).reject for zi in z)
        hi = stats.binom.ppf(0.999, n, level)
        assert 0 < rejected <= hi, f"{rejected}/{n} rejected at level {level}"


# ---- batched ------------------------------------------------------------------------------------


def test_tail_threshold_batch_matches_scalar_and_scipy(rng: np.random.Generator) -> None:
    n, k = 300, 3
    w = rng.dirichlet(np.ones(k), size=n)
    m = rng.normal(0, 1, (n, k))
    s = rng.uniform(0.05, 4.0, (n, k))
    b = kse.tail_threshold_batch(w, m, s, 0.005)
    assert b.shape == (n,)
    for i in range(0, n, 10):
        g = kse.Gmm1(weights=w[i], means=m[i], sigmas=s[i])
        assert b[i] == kse.tail_threshold(g, 0.005)
        assert b[i] == pytest.approx(scipy_beta(w[i], m[i], s[i], 0.005), rel=1e-12)
    b0 = kse.tail_threshold_batch(w, None, s, 0.005)
    assert b0[0] == kse.tail_threshold(kse.Gmm1(weights=w[0], sigmas=s[0]), 0.005)


def test_params_batches_match_scipy(rng: np.random.Generator) -> None:
    n, k = 200, 3
    p = random_params(rng, n, k)
    e = rng.normal(0, 3, (n, 2))
    covs = covs_of(p)
    cond = np.einsum("nk,nkij->nij", p[..., 0], covs)
    np.testing.assert_allclose(kse.condense_batch(p), cond, rtol=1e-14, atol=1e-14)
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(cond, e[..., None])[..., 0])
    np.testing.assert_allclose(kse.mahalanobis2_batch(p, e), d2, rtol=1e-12)
    lp = [scipy_logpdf(p[i, :, 0], np.zeros((k, 2)), covs[i], e[i : i + 1])[0] for i in range(n)]
    np.testing.assert_allclose(kse.log_pdf_batch(p, e), lp, rtol=1e-12)
    lv = kse.probability_level_batch(p, e)
    for i in range(0, n, 7):
        g = kse.Gmm2.from_params(p[i])
        assert lv[i] == pytest.approx(kse.probability_level(g, e[i]), rel=1e-14, abs=1e-16)
        d = e[i] / np.linalg.norm(e[i])
        sd = np.sqrt(np.einsum("i,kij,j->k", d, covs[i], d))
        oracle = 1 - 2 * scipy_mixture_sf(p[i, :, 0], np.zeros(k), sd, np.linalg.norm(e[i]))
        assert lv[i] == pytest.approx(oracle, rel=1e-12)
    heads = rng.uniform(-math.pi, math.pi, n)
    M = np.stack([kse.inertial_from_car(h) for h in heads])
    rot = kse.car_to_inertial_batch(cond, heads)
    np.testing.assert_allclose(rot, M @ cond @ np.transpose(M, (0, 2, 1)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kse.covs_from_params_batch(p), covs, rtol=1e-15)
    np.testing.assert_allclose(
        kse.car_to_inertial_batch(p, heads), kse.car_to_inertial_batch(covs, heads)
    )
    rot_k = kse.car_to_inertial_batch(covs, heads)
    assert rot_k.shape == (n, k, 2, 2)
    np.testing.assert_allclose(rot_k, M[:, None] @ covs @ np.transpose(M, (0, 2, 1))[:, None])


def test_batch_errors_name_the_row(rng: np.random.Generator) -> None:
    p = random_params(rng, 10, 3)
    e = np.ones((10, 2))
    bad = p.copy()
    bad[4, 1, 3] = 1.0
    for fn in (kse.probability_level_batch, kse.mahalanobis2_batch, kse.log_pdf_batch):
        with pytest.raises(ValueError, match=r"params\[4\].*rho"):
            fn(bad, e)
    with pytest.raises(ValueError, match=r"params\[4\].*rho"):
        kse.condense_batch(bad)
    bad = p.copy()
    bad[7, 0, 0] += 0.1
    with pytest.raises(ValueError, match=r"params\[7\].*sum to 1"):
        kse.condense_batch(bad)
    with pytest.raises(ValueError, match=r"errors\[2\].*finite"):
        e2 = e.copy()
        e2[2, 1] = np.nan
        kse.probability_level_batch(p, e2)
    with pytest.raises(ValueError, match=r"errors: must have shape \(10, 2\)"):
        kse.probability_level_batch(p, np.ones((9, 2)))
    with pytest.raises(ValueError, match=r"params: must have shape \(N, K, 4\)"):
        kse.condense_batch(p[..., :3])
    w = np.full((5, 2), 0.5)
    s = np.ones((5, 2))
    s[3, 1] = 0.0
    with pytest.raises(ValueError, match=r"sigmas\[3\].*> 0"):
        kse.tail_threshold_batch(w, None, s, 0.01)
    with pytest.raises(ValueError, match=r"sigmas: must have the shape"):
        kse.tail_threshold_batch(w, None, s[:4], 0.01)
    with pytest.raises(ValueError, match=r"headings: must have shape \(5,\)"):
        kse.car_to_inertial_batch(np.tile(np.eye(2), (5, 1, 1)), np.zeros(4))
    c = np.tile(np.eye(2), (5, 1, 1))
    c[2] = [[1, 2], [2, 1]]
    with pytest.raises(ValueError, match=r"covs\[2\].*positive definite"):
        kse.car_to_inertial_batch(c, np.zeros(5))


# ---- bad input: one test per rule ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"weights": [0.5, 0.6], "sigmas": [1, 1]}, "weights.*sum to 1"),
        ({"weights": [1.2, -0.2], "sigmas": [1, 1]}, "weights.*>= 0"),
        ({"weights": [1.0], "sigmas": [0.0]}, "sigmas.*> 0"),
        ({"weights": [1.0], "sigmas": [-1.0]}, "sigmas.*> 0"),
        ({"weights": [1.0], "sigmas": [np.inf]}, "sigmas.*finite"),
        ({"weights": [np.nan], "sigmas": [1.0]}, "weights.*finite"),
        ({"weights": [1.0], "means": [np.nan], "sigmas": [1.0]}, "means.*finite"),
        ({"weights": [0.5, 0.5], "sigmas": [1.0]}, "sizes must agree"),
        ({"weights": [], "sigmas": []}, "at least one component"),
        ({"weights": [[1.0]], "sigmas": [1.0]}, r"weights: must have shape \(K,\)"),
    ],
)
def test_gmm1_rejects(kwargs: dict, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        kse.Gmm1(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"weights": [0.5, 0.4], "covs": [np.eye(2)] * 2}, "weights.*sum to 1"),
        ({"weights": [-0.5, 1.5], "covs": [np.eye(2)] * 2}, "weights.*>= 0"),
        ({"weights": [1.0], "covs": [[[1, 2], [2, 1]]]}, r"covs\[0\].*positive definite"),
        ({"weights": [1.0], "covs": [[[1, 0.5], [0.1, 1]]]}, r"covs\[0\].*symmetric"),
        ({"weights": [1.0], "covs": [[[-1, 0], [0, 1]]]}, r"covs\[0\].*positive definite"),
        ({"weights": [1.0], "covs": [[[np.nan, 0], [0, 1]]]}, r"covs\[0\].*finite"),
        ({"weights": [1.0], "covs": [np.eye(2)], "means": [[np.inf, 0]]}, "means.*finite"),
        ({"weights": [1.0], "covs": [np.eye(2)] * 2}, "covs: must have one matrix per weight"),
        ({"weights": [1.0], "covs": np.eye(2)}, r"covs: must have shape \(K, 2, 2\)"),
        ({"weights": [1.0], "covs": [np.eye(2)], "means": [[0, 0, 0]]}, r"means: must have shape"),
    ],
)
def test_gmm2_rejects(kwargs: dict, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        kse.Gmm2(**kwargs)


@pytest.mark.parametrize(
    ("row", "pattern"),
    [
        ([1.0, 0.0, 1.0, 0.0], r"sigma_x must lie in \[1e-50, 1e\+50\] m"),
        ([1.0, 1.0, -1.0, 0.0], r"sigma_y must lie in \[1e-50, 1e\+50\] m"),
        ([1.0, 1e51, 1.0, 0.0], r"sigma_x must lie in \[1e-50, 1e\+50\] m"),
        ([1.0, 1.0, 1e-51, 0.0], r"sigma_y must lie in \[1e-50, 1e\+50\] m"),
        ([1.0, 1.0, 1.0, 1.0], r"\|rho\| <= 1 - 1e-12"),
        ([1.0, 1.0, 1.0, -(1 - 1e-16)], r"\|rho\| <= 1 - 1e-12"),
        ([1.0, 1.0, 1.0, -1.5], r"\|rho\| <= 1 - 1e-12"),
        ([0.9, 1.0, 1.0, 0.0], "sum to 1"),
        ([1.0, np.nan, 1.0, 0.0], "finite"),
    ],
)
def test_from_params_rejects(row: list, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        kse.Gmm2.from_params(np.array([row]))


def test_other_argument_rules() -> None:
    g1 = kse.Gmm1(weights=[1.0], sigmas=[1.0])
    g2 = kse.Gmm2(weights=[1.0], covs=[np.eye(2)])
    for tail in [0.0, 0.5, -0.1, 0.7, np.nan]:
        with pytest.raises(ValueError, match="tail: must satisfy 0 < tail < 0.5"):
            kse.tail_threshold(g1, tail)
        with pytest.raises(ValueError, match="tail"):
            kse.tail_threshold_batch([[1.0]], None, [[1.0]], tail)
    with pytest.raises(ValueError, match="d: must be a unit vector"):
        g2.marginal([0.0, 0.0])
    with pytest.raises(ValueError, match="d: must be a unit vector"):
        g2.marginal([1.0, 1.0])
    with pytest.raises(ValueError, match=r"d: must have shape \(2,\)"):
        g2.marginal([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="d: must be finite"):
        g2.marginal([np.nan, 1.0])
    with pytest.raises(ValueError, match="x: must be finite"):
        g2.log_pdf([np.nan, 0.0])
    with pytest.raises(ValueError, match=r"x: must have shape \(2,\) or \(N, 2\)"):
        g2.log_pdf(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="e: must be finite"):
        kse.probability_level(g2, [np.inf, 0.0])
    with pytest.raises(ValueError, match="cov: must be symmetric positive definite"):
        kse.Gaussian2(cov=[[1.0, 0.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="S: must be symmetric positive definite"):
        kse.chi2_gate([1.0, 0.0], [[0.0, 0.0], [0.0, 1.0]], 0.01)
    with pytest.raises(ValueError, match="reject_level"):
        kse.chi2_gate([1.0, 0.0], np.eye(2), 1.0)
    with pytest.raises(ValueError, match="reject_level"):
        kse.gm_gate([1.0, 0.0], g2, g2, -0.1)
    with pytest.raises(ValueError, match="innovation: must be finite"):
        kse.gm_gate([np.nan, 0.0], g2, g2, 0.01)
    with pytest.raises(ValueError, match="p: must satisfy 0 <= p < 1"):
        kse.chi2_quantile(1.0)
    with pytest.raises(ValueError, match=r"nu: must be an integer in \[1, 1000000\]"):
        kse.chi2_cdf(1.0, 0)
    with pytest.raises(ValueError, match="heading: must be finite"):
        g2.car_to_inertial(np.inf)
    with pytest.raises(ValueError, match="R: must be invertible"):
        g2.transformed(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"n: must be an integer in \[0, 100000000\]"):
        g2.sample(-1, seed=0)
    with pytest.raises(ValueError, match="p: must satisfy 0 < p < 1"):
        kse.normal_quantile(0.0)


def test_reprs_are_readable() -> None:
    g1 = kse.Gmm1(weights=[0.6, 0.4], means=[0, 1], sigmas=[0.2, 0.5])
    assert repr(g1) == "Gmm1(weights=[0.6, 0.4], means=[0, 1], sigmas=[0.2, 0.5])"
    g2 = kse.Gmm2.from_params([[1.0, 2.0, 1.0, 0.5]])
    assert repr(g2) == "Gmm2(weights=[1], covs=[[[4, 1], [1, 1]]])"
    assert repr(kse.Gaussian2()) == "Gaussian2(mean=[0, 0], cov=[[1, 0], [0, 1]])"
    assert "means=" in repr(g2.shifted([1.0, 0.0]))


@pytest.mark.parametrize(
    ("w", "m", "s", "tail"),
    [
        # narrow, well-separated components: sf has plateaus between them (Newton-hostile)
        (
            [0.7183065685, 0.0798216577, 0.2018717738],
            [-0.978, 1.750, 0.193],
            [0.0106, 0.0082, 0.0037],
            0.25,
        ),
        (
            [0.99978078, 2.5741896e-05, 0.00019347806],
            [-0.9376, 1.1919, 1.6700],
            [0.00234, 0.00135, 0.00882],
            0.005,
        ),
        (
            [0.999994425, 3.1e-13, 5.574634e-06],
            [-1.4908, 0.4528, 0.9686],
            [0.0456, 0.00563, 0.0329],
            0.005,
        ),
        # sigma ratio 1e4 and a weight far below the tail
        ([0.5, 0.5 - 1e-12, 1e-12], [0.0, 0.0, 0.0], [1e-3, 10.0, 1e3], 1e-3),
    ],
)
def test_threshold_hard_mixtures_match_brentq(w: list, m: list, s: list, tail: float) -> None:
    w = list(np.asarray(w) / np.sum(w))
    beta = kse.tail_threshold(kse.Gmm1(weights=w, means=m, sigmas=s), tail)
    assert beta == pytest.approx(scipy_beta(w, m, s, tail), rel=1e-12, abs=1e-14)
