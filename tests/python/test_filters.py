# SPDX-License-Identifier: Apache-2.0
"""Filters against independent oracles: FilterPy's UKF, a numpy Kalman filter, Monte Carlo
consistency (ANEES/ANIS), gating rates (binomial bounds), ill-conditioning and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy import stats

import kse

# ---- an independent numpy CTRV model ----------------------------------------------------------


def wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def ctrv_np(s: np.ndarray, dt: float) -> np.ndarray:
    x, y, th, v, w = s
    if abs(w) > 1e-9:
        x2 = x + v / w * (np.sin(th + w * dt) - np.sin(th))
        y2 = y + v / w * (np.cos(th) - np.cos(th + w * dt))
    else:
        x2 = x + v * dt * np.cos(th)
        y2 = y + v * dt * np.sin(th)
    return np.array([x2, y2, float(wrap(th + w * dt)), v, w])


def q_np(th: float, dt: float, sa: float, sw: float) -> np.ndarray:
    g = np.zeros((5, 2))
    g[0, 0] = 0.5 * dt**2 * np.cos(th) * sa
    g[1, 0] = 0.5 * dt**2 * np.sin(th) * sa
    g[3, 0] = dt * sa
    g[2, 1] = 0.5 * dt**2 * sw
    g[4, 1] = dt * sw
    return g @ g.T


def simulate(rng: np.random.Generator, n: int, dt: float, sa: float, sw: float, s0: np.ndarray):
    """Truth from the filter's own model (CTRV + piecewise-constant accelerations)."""
    s = np.empty((n, 5))
    s[0] = s0
    for i in range(1, n):
        a = rng.normal(size=2) * [sa, sw]
        g = np.zeros((5, 2))
        th = s[i - 1, 2]
        g[0, 0], g[1, 0], g[3, 0] = 0.5 * dt**2 * np.cos(th), 0.5 * dt**2 * np.sin(th), dt
        g[2, 1], g[4, 1] = 0.5 * dt**2, dt
        s[i] = ctrv_np(s[i - 1], dt) + g @ a
        s[i, 2] = wrap(s[i, 2])
    return s


def car_cov(row: np.ndarray, th: float) -> np.ndarray:
    """Car-frame (sx, sy, rho) -> inertial covariance (docs/design.md: M = [[s, c], [-c, s]])."""
    _, sx, sy, rho = row
    rc = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    m = np.array([[np.sin(th), np.cos(th)], [-np.cos(th), np.sin(th)]])
    return m @ rc @ m.T


# ---- FilterPy -----------------------------------------------------------------------------------


def mean_about_first(sigmas: np.ndarray, wm: np.ndarray) -> np.ndarray:
    """Weighted mean as residuals about the central point (theta wrapped). Same as FilterPy's
    sum(Wm * sigmas) up to rounding, but free of its cancellation when Wm[0] ~ -1/alpha^2."""
    d = sigmas - sigmas[0]
    if d.shape[1] == 5:
        d[:, 2] = wrap(d[:, 2])
    m = sigmas[0] + wm[1:] @ d[1:]
    if m.shape[0] == 5:
        m[2] = wrap(m[2])
    return m


def residual_x(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    d[2] = wrap(d[2])
    return d


def state_add(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    s = a + b
    s[2] = wrap(s[2])
    return s


@pytest.mark.parametrize("alpha", [1e-3, 0.1, 1.0])
def test_spf_matches_filterpy_ukf(rng: np.random.Generator, alpha: float) -> None:
    # A loop about the origin (radius ~4 m): with alpha = 1e-3 the sigma points sit 2e-3 sigma
    # from the mean, so both filters lose ~ulp(|x|) / (alpha^2) in the mean; small |x| keeps that
    # rounding (not a difference of method) below the 1e-8 tolerance.
    n, dt, sa, sw = 1200, 0.1, 0.3, 0.05
    truth = simulate(rng, n, dt, sa, sw, np.array([0.0, -4.0, 0.0, 2.0, 0.5]))
    t = np.arange(n) * dt
    mix = np.empty((n, 1, 4))
    mix[:, 0] = np.c_[
        np.ones(n), rng.uniform(0.5, 3, n), rng.uniform(0.5, 3, n), rng.uniform(-0.8, 0.8, n)
    ]
    fixes = truth[:, :2] + rng.normal(size=(n, 2)) * 1.5
    fixes[rng.random(n) < 0.2] = np.nan  # some steps have no fix
    s0 = truth[0] + np.array([0.5, -0.5, 0.05, 0.3, 0.01])
    p0 = np.diag([4.0, 4.0, 0.1, 1.0, 0.01])
    beta, kappa = 2.0, 0.0
    cfg = kse.TrackConfig(
        process_noise=kse.CtrvNoise(sigma_accel=sa, sigma_yaw_accel=sw),
        sigma_points=kse.SigmaPointParams(alpha=alpha, beta=beta, kappa=kappa),
        initial_state=s0,
        initial_cov=p0,
    )
    res = kse.run_track(t, fixes, mix, cfg)

    pts = MerweScaledSigmaPoints(5, alpha=alpha, beta=beta, kappa=kappa, subtract=residual_x)
    ukf = UnscentedKalmanFilter(
        dim_x=5,
        dim_z=2,
        dt=dt,
        fx=ctrv_np,
        hx=lambda s: s[:2],
        points=pts,
        x_mean_fn=mean_about_first,
        z_mean_fn=mean_about_first,
        residual_x=residual_x,
    )
    ukf.state_add = state_add  # type: ignore[method-assign]
    ukf.x, ukf.P = s0.copy(), p0.copy()
    ukf.sigmas_f = pts.sigma_points(ukf.x, ukf.P)  # step 0: update the initial state directly
    worst_x = worst_p = 0.0
    for i in range(n):
        if i > 0:
            ukf.Q = q_np(ukf.x[2], dt, sa, sw)
            ukf.predict(dt=dt)
        if not np.isnan(fixes[i, 0]):
            ukf.update(fixes[i], R=car_cov(mix[i, 0], ukf.x[2]))
        dx = residual_x(res.states[i].copy(), ukf.x)
        worst_x = max(worst_x, float(np.max(np.abs(dx) / (1 + np.abs(ukf.x)))))
        worst_p = max(worst_p, float(np.max(np.abs(res.covs[i] - ukf.P) / (1 + np.abs(ukf.P)))))
    assert worst_x < 1e-8, f"alpha={alpha}: states differ by {worst_x:.3g}"
    assert worst_p < 1e-8, f"alpha={alpha}: covariances differ by {worst_p:.3g}"


# ---- linear model, GSF = SPF, GSF product -------------------------------------------------------


def test_linear_model_equals_kalman_filter(rng: np.random.Generator) -> None:
    dt = 0.1
    f = np.eye(5)
    f[0, 3] = dt  # x += v dt
    f[1, 4] = dt  # y += w dt (index 4 used as a second velocity)
    f[2, 2] = 0.9  # the 'angle' decays and stays far from +-pi
    sq = rng.normal(size=(5, 3)) * 0.05
    q = sq @ sq.T
    x = np.array([1.0, 2.0, 0.3, 1.0, -0.5])
    p = np.diag([2.0, 3.0, 0.2, 0.5, 0.4])
    ukf = kse.SquareRootUkf(x, p, kse.SigmaPointParams(alpha=0.3, beta=2.0, kappa=0.0))
    for i in range(300):
        ukf.predict_linear(f, sq)
        x, p = f @ x, f @ p @ f.T + q
        if i % 3:
            a = rng.normal(size=(2, 2))
            r = a @ a.T + 0.1 * np.eye(2)
            z = x[:2] + rng.normal(size=2)
            info = ukf.update(z, r)
            s = p[:2, :2] + r
            k = p[:, :2] @ np.linalg.inv(s)
            nu = z - x[:2]
            assert info.nis == pytest.approx(nu @ np.linalg.solve(s, nu), rel=1e-9)
            x, p = x + k @ nu, p - k @ s @ k.T
        np.testing.assert_allclose(ukf.state, x, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(ukf.cov, p, rtol=1e-9, atol=1e-10)


def traversal(
    rng: np.random.Generator,
    n: int,
    k: int,
    dt: float = 0.1,
    sa: float = 0.5,
    sw: float = 0.1,
    sigma: float = 1.5,
):
    """A CTRV traversal (v ~ 8 m/s, kept away from zero), car-frame K-mixtures and fixes drawn
    from those mixtures (rotated with the true heading)."""
    truth = simulate(rng, n, dt, sa, sw, np.array([0.0, 0.0, 0.4, 8.0, 0.05]))
    w = rng.dirichlet(np.ones(k) * 2.0, size=n)
    sx = rng.uniform(0.3, 1.0, (n, k)) * sigma * (1 + 2 * np.arange(k))
    sy = rng.uniform(0.3, 1.0, (n, k)) * sigma * (1 + 2 * np.arange(k))
    rho = rng.uniform(-0.7, 0.7, (n, k))
    mix = np.stack([w, sx, sy, rho], axis=-1)
    fixes = np.empty((n, 2))
    for i in range(n):
        j = rng.choice(k, p=w[i])
        fixes[i] = truth[i, :2] + rng.multivariate_normal(
            np.zeros(2), car_cov(mix[i, j], truth[i, 2])
        )
    return np.arange(n) * dt, truth, fixes, mix


def test_gsf_with_one_component_equals_spf(rng: np.random.Generator) -> None:
    t, truth, fixes, mix = traversal(rng, 800, 1)
    fixes[::7] = np.nan
    base = dict(
        process_noise={"sigma_accel": 0.5, "sigma_yaw_accel": 0.1}, sigma_points={"alpha": 0.2}
    )
    spf = kse.run_track(t, fixes, mix, kse.TrackConfig(filter="spf", **base))
    gsf = kse.run_track(
        t, fixes, mix, kse.TrackConfig(filter="gsf", gsf={"max_components": 1}, **base)
    )
    np.testing.assert_allclose(gsf.states, spf.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gsf.covs, spf.covs, rtol=0, atol=1e-12)


def test_both_filters_speak_one_vocabulary(rng: np.random.Generator) -> None:
    """state / cov / predicted_measurement() on the SPF and the GSF (issue 25); a one-component
    GSF equals the SPF under these names, and the 0.2 names (SPF predict_measurement, GSF mean)
    still give the same values."""
    a = rng.normal(size=(5, 5))
    x0, p0 = rng.normal(size=5), a @ a.T + 5 * np.eye(5)
    spf = kse.SquareRootUkf(x0, p0)
    gsf = kse.GaussianSumFilter(x0, p0)
    noise = kse.CtrvNoise(sigma_accel=0.5, sigma_yaw_accel=0.1)
    r = np.array([[2.0, 0.3], [0.3, 1.0]])
    z = x0[:2] + rng.normal(size=2)
    for f in (spf, gsf):
        f.predict(0.1, noise)
    spf.update(z, r)
    gsf.update(z, kse.Gmm2(weights=[1.0], covs=r[None]))
    np.testing.assert_allclose(gsf.state, spf.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gsf.cov, spf.cov, rtol=0, atol=1e-12)
    mp, mix = spf.predicted_measurement(), gsf.predicted_measurement()
    np.testing.assert_allclose(mp.mean, spf.state[:2], rtol=0, atol=0)
    np.testing.assert_allclose(mp.cov, spf.cov[:2, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(mix.means[0], mp.mean, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(spf.predict_measurement().mean, mp.mean)
    np.testing.assert_array_equal(gsf.mean, gsf.state)


def test_gsf_update_is_the_exact_mixture_posterior(rng: np.random.Generator) -> None:
    """One update of a one-component bank with a K = 3 mixture, no reduction: the moment-matched
    posterior of the exact Gaussian-sum posterior (per-component Kalman updates, weights by
    w_k N(z; H x, H P H^T + R_k))."""
    x0 = np.array([3.0, -2.0, 0.7, 6.0, 0.1])
    p0 = np.diag([4.0, 2.0, 0.05, 1.0, 0.01])
    p0[0, 1] = p0[1, 0] = 0.5
    mix = np.array([[[0.5, 0.8, 1.2, 0.3], [0.3, 2.0, 3.0, -0.4], [0.2, 6.0, 5.0, 0.1]]])
    z = np.array([[5.0, 1.0]])
    cfg = kse.TrackConfig(
        filter="gsf",
        gsf={"max_components": 10, "prune_weight": 0.0},
        initial_state=x0,
        initial_cov=p0,
    )
    res = kse.run_track([0.0], z, mix, cfg)
    ws, ms, ps = [], [], []
    for row in mix[0]:
        r = car_cov(row, x0[2])
        s = p0[:2, :2] + r
        k = p0[:, :2] @ np.linalg.inv(s)
        ws.append(row[0] * stats.multivariate_normal(x0[:2], s).pdf(z[0]))
        ms.append(x0 + k @ (z[0] - x0[:2]))
        ps.append(p0 - k @ s @ k.T)
    w = np.array(ws) / sum(ws)
    m = sum(wi * mi for wi, mi in zip(w, ms, strict=True))
    p = sum(wi * (pi + np.outer(mi - m, mi - m)) for wi, mi, pi in zip(w, ms, ps, strict=True))
    np.testing.assert_allclose(res.states[0], m, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res.covs[0], p, rtol=1e-10, atol=1e-12)


def test_gsf_reduction_stays_finite_spd_and_accurate(rng: np.random.Generator) -> None:
    t, truth, fixes, mix = traversal(rng, 400, 3)
    for cap, merge in ((1, "runnalls"), (2, "runnalls"), (4, "runnalls"), (2, "salmond")):
        res = kse.run_track(
            t,
            fixes,
            mix,
            kse.TrackConfig(filter="gsf", gsf={"max_components": cap, "merge": merge}),
            truth[:, :2],
        )
        assert np.all(np.isfinite(res.states)) and np.all(np.isfinite(res.covs))
        assert res.merges > 0
        assert np.all(np.linalg.eigvalsh(res.covs) > 0)
        assert res.d_err < 3.0


# ---- Monte Carlo consistency ---------------------------------------------------------------------


def test_monte_carlo_anees_anis_in_band(rng: np.random.Generator) -> None:
    runs, n, dt, sa, sw = 40, 150, 0.1, 0.5, 0.1
    p0 = np.diag([1.0, 1.0, 0.01, 0.25, 0.0025])
    nees_all = np.empty((runs, n))
    nis_all = np.empty((runs, n))
    for r in range(runs):
        t, truth, fixes, mix = traversal(rng, n, 1, dt, sa, sw)
        s0 = truth[0] + rng.multivariate_normal(np.zeros(5), p0)
        cfg = kse.TrackConfig(
            process_noise={"sigma_accel": sa, "sigma_yaw_accel": sw},
            initial_state=s0,
            initial_cov=p0,
        )
        res = kse.run_track(t, fixes, mix, cfg)
        nees_all[r] = kse.nees(res.states, res.covs, truth)
        nis_all[r] = res.nis
    for name, val, dof in (("ANEES", nees_all, 5), ("ANIS", nis_all, 2)):
        lo, hi = stats.chi2.ppf([0.025, 0.975], dof * runs) / runs
        per_step = val.mean(axis=0)
        frac = np.mean((per_step >= lo) & (per_step <= hi))
        overall = val.mean()
        lo_all, hi_all = stats.chi2.ppf([0.025, 0.975], dof * runs * 10) / (runs * 10)
        assert 0.88 <= frac <= 1.0, f"{name}: {frac:.3f} of steps inside [{lo:.2f}, {hi:.2f}]"
        assert lo_all <= overall <= hi_all, (
            f"{name} {overall:.3f} not in [{lo_all:.3f}, {hi_all:.3f}]"
        )


# ---- gating --------------------------------------------------------------------------------------


def model_config(filt: str, gating: str, level: float, start: np.ndarray) -> kse.TrackConfig:
    """The filter matched to traversal()'s model, started at the truth."""
    return kse.TrackConfig(
        filter=filt,
        gating=gating,
        reject_level=level,
        process_noise=kse.CtrvNoise(sigma_accel=0.5, sigma_yaw_accel=0.1),
        gsf=kse.GsfOptions(max_components=3),
        initial_state=start,
        initial_cov=np.diag([1.0, 1.0, 0.01, 0.25, 0.0025]),
    )


def test_chi2_gating_false_rejection_rate(rng: np.random.Generator) -> None:
    level, n, runs = 0.025, 1500, 4
    rejected = offered = 0
    for _ in range(runs):
        t, truth, fixes, mix = traversal(rng, n, 1)
        cfg = model_config("spf", "chi2", level, truth[0])
        res = kse.run_track(t, fixes, mix, cfg)
        assert res.n_fixes == n and res.n_rejected == int(res.rejected.sum())
        rejected += res.n_rejected
        offered += res.n_fixes
    lo, hi = stats.binom.interval(0.999, offered, level)
    assert lo <= rejected <= hi, f"{rejected}/{offered} rejected, expected ~{level}"


@pytest.mark.parametrize("filt", ["gsf", "spf"])
@pytest.mark.parametrize("level", [0.01, 0.025])
def test_gm_gating_rate_bound(rng: np.random.Generator, filt: str, level: float) -> None:
    """GSF and SPF with GM gating, data drawn from the filter's own K = 3 model. Eq. (15)
    compares the 2-D innovation norm with sums of 1-D tail
    thresholds; when one of the two distributions dominates (here the measurement: the
    prediction is tight), the false-rejection rate tends to the Rayleigh tail exp(-z^2 / 2)
    with z = Phi^-1(1 - (1 - alpha) / 2), above the nominal level (documented in
    docs/filters.md). Check the rate stays under that bound and that the gate does reject."""
    n = 3000
    t, truth, fixes, mix = traversal(rng, n, 3)
    cfg = model_config(filt, "gm", level, truth[0])
    res = kse.run_track(t, fixes, mix, cfg)
    z = stats.norm.isf(level / 2)
    bound = np.exp(-0.5 * z * z)
    hi = stats.binom.ppf(0.999, res.n_fixes, bound)
    assert 0 < res.n_rejected <= hi, f"{res.n_rejected}/{res.n_fixes} rejected, bound {bound:.3f}"


@pytest.mark.parametrize("filt", ["gsf", "spf"])
@pytest.mark.parametrize("level", [0.01, 0.025])
def test_mixture_chi2_gating_stays_within_its_level(
    rng: np.random.Generator, filt: str, level: float
) -> None:
    """The runner's mixture chi2 gate on data drawn from the filter's own K = 3 model: the
    false-rejection rate stays at or below the level (one-sided binomial bound over three
    traversals), where eq. (15) reaches exp(-z^2 / 2) (test above)."""
    rejected = offered = 0
    for _ in range(3):
        t, truth, fixes, mix = traversal(rng, 2000, 3)
        cfg = model_config(filt, "mixture_chi2", level, truth[0])
        res = kse.run_track(t, fixes, mix, cfg)
        rejected += res.n_rejected
        offered += res.n_fixes
    hi = stats.binom.ppf(0.999, offered, level)
    assert 0 < rejected <= hi, f"{rejected}/{offered} rejected at level {level}"


def test_mixture_chi2_gating_with_one_component_is_chi2_gating(rng: np.random.Generator) -> None:
    t, truth, fixes, mix = traversal(rng, 1500, 1)
    fixes[100::50] += 15.0  # some outliers so that both gates reject
    flags = {}
    for gating in ("chi2", "mixture_chi2"):
        cfg = kse.TrackConfig(gating=gating, reject_level=0.025, initial_state=truth[0])
        flags[gating] = kse.run_track(t, fixes, mix, cfg).rejected
    assert flags["chi2"].sum() > 0
    np.testing.assert_array_equal(flags["chi2"], flags["mixture_chi2"])


@pytest.mark.parametrize(
    ("filt", "gating"),
    [("spf", "chi2"), ("spf", "gm"), ("gsf", "gm"), ("gsf", "mixture_chi2")],
)
def test_gating_rejects_gross_outliers(rng: np.random.Generator, filt: str, gating: str) -> None:
    n = 600
    t, truth, fixes, mix = traversal(rng, n, 3)
    bad = np.zeros(n, bool)
    bad[50::20] = True
    fixes[bad] += rng.choice([-1, 1], size=(bad.sum(), 2)) * 200.0
    cfg = model_config(filt, gating, 0.01, truth[0])
    res = kse.run_track(t, fixes, mix, cfg, truth[:, :2])
    assert np.all(res.rejected[bad]), "every 200 m outlier must be rejected"
    ungated = kse.run_track(
        t,
        fixes,
        mix,
        kse.TrackConfig(filter=filt, gsf={"max_components": 3}, initial_state=truth[0]),
        truth[:, :2],
    )
    assert res.d_err < ungated.d_err
    assert ungated.n_rejected == 0


# ---- numerics ------------------------------------------------------------------------------------


def test_ill_conditioned_start(rng: np.random.Generator) -> None:
    t, truth, fixes, mix = traversal(rng, 600, 1)
    # Condition number 1e12: converges. All 1e12 (heading, yaw rate meaningless): may diverge
    # (large errors are allowed) but never produces NaN or a non-SPD covariance.
    for p0, converges in (
        (np.diag([1e12, 1e12, 10.0, 1e4, 1.0]), True),
        (np.diag([1e12] * 5), False),
    ):
        for filt in ("spf", "gsf"):
            cfg = kse.TrackConfig(filter=filt, initial_state=np.zeros(5), initial_cov=p0)
            res = kse.run_track(t, fixes, mix, cfg, truth[:, :2])
            assert np.all(np.isfinite(res.states)) and np.all(np.isfinite(res.covs))
            np.testing.assert_allclose(res.covs, np.swapaxes(res.covs, 1, 2), rtol=1e-12, atol=0)
            np.linalg.cholesky(res.covs)  # raises unless every covariance is SPD
            if converges:
                assert np.median(res.error[-100:]) < 3.0


def test_factor_stays_lower_triangular_with_unobserved_states(rng: np.random.Generator) -> None:
    """theta_dot on a long straight, very precise fixes (R << P): the factor stays lower
    triangular with positive diagonal, and a state the model never couples to the measurement
    keeps exactly its predicted variance."""
    ukf = kse.SquareRootUkf(
        np.array([0.0, 0.0, 0.0, 10.0, 0.0]), np.diag([1e6, 1e6, 1.0, 25.0, 1.0])
    )
    noise = kse.CtrvNoise(sigma_accel=0.01, sigma_yaw_accel=1e-4)
    for i in range(2000):
        ukf.predict(0.1, noise)
        ukf.update(np.array([i * 1.0 + 1.0, 0.0]) + rng.normal(size=2) * 1e-4, np.eye(2) * 1e-8)
        s = ukf.factor
        assert np.all(np.triu(s, 1) == 0.0)
        assert np.all(np.diag(s) > 0)
    assert np.all(np.linalg.eigvalsh(ukf.cov) > 0)
    assert abs(ukf.state[4]) < 1e-3
    # Unobserved by construction: F = I, so indices 2..4 never correlate with (x, y).
    lin = kse.SquareRootUkf(np.zeros(5), np.diag([4.0, 4.0, 0.5, 2.0, 3.0]))
    sq = np.diag([0.1, 0.1, 0.2, 0.3, 0.4])
    for _ in range(50):
        lin.predict_linear(np.eye(5), sq)
        lin.update(rng.normal(size=2), np.eye(2))
    np.testing.assert_allclose(
        np.diag(lin.cov)[2:], [0.5, 2.0, 3.0] + 50 * np.diag(sq)[2:] ** 2, rtol=1e-12
    )
    assert np.all(np.triu(lin.factor, 1) == 0.0)


# ---- bad input -----------------------------------------------------------------------------------


def _good(n: int = 5):
    t = np.arange(n) * 0.1
    fixes = np.c_[np.arange(n) * 1.0, np.zeros(n)]
    mix = np.tile([[1.0, 1.0, 2.0, 0.1]], (n, 1, 1))
    return t, fixes, mix


@pytest.mark.parametrize(
    ("mutate", "name"),
    [
        (lambda t, f, m, g: (t[::-1].copy(), f, m, g), "t"),
        (lambda t, f, m, g: (np.r_[t[:2], t[1], t[3:]], f, m, g), "t"),
        (lambda t, f, m, g: (np.r_[np.nan, t[1:]], f, m, g), "t"),
        (lambda t, f, m, g: (t, f[:3], m, g), "fixes"),
        (lambda t, f, m, g: (t, np.r_[[[np.inf, 0.0]], f[1:]], m, g), "fixes"),
        (lambda t, f, m, g: (t, np.r_[[[np.nan, 0.0]], f[1:]], m, g), "fixes"),
        (lambda t, f, m, g: (t, f, m[:, :, :3], g), "mixtures"),
        (lambda t, f, m, g: (t, f, m[:3], g), "mixtures"),
        (lambda t, f, m, g: (t, f, np.where(np.arange(4) == 1, -1.0, m), g), "mixtures"),
        (lambda t, f, m, g: (t, f, np.where(np.arange(4) == 3, 1.0, m), g), "mixtures"),
        (lambda t, f, m, g: (t, f, np.where(np.arange(4) == 0, 0.5, m), g), "mixtures"),
        (lambda t, f, m, g: (t, f, np.where(np.arange(4) == 2, np.nan, m), g), "mixtures"),
        (lambda t, f, m, g: (t, f, m, g[:2]), "ground_truth"),
        (lambda t, f, m, g: (t, f, m, np.full_like(g, np.nan)), "ground_truth"),
    ],
)
def test_bad_input_names_the_argument(mutate, name: str) -> None:  # type: ignore[no-untyped-def]
    t, f, m = _good()
    args = mutate(t, f, m, f.copy())
    with pytest.raises(ValueError, match=name):
        kse.run_track(args[0], args[1], args[2], kse.TrackConfig(), args[3])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"filter": "ekf"}, "filter"),
        ({"gating": "maybe"}, "gating"),
        ({"reject_level": 1.0}, "reject_level"),
        ({"reject_level": -0.1}, "reject_level"),
        ({"process_noise": {"sigma_accel": -1.0}}, "process_noise.sigma_accel"),
        ({"sigma_points": {"alpha": 0.0}}, "alpha"),
        ({"sigma_points": {"kappa": -6.0}}, "kappa"),
        ({"gsf": {"max_components": 0}}, "gsf.max_components"),
        ({"gsf": {"merge": "nearest"}}, "gsf.merge"),
        ({"initial_state": np.zeros(4)}, "initial_state"),
        ({"initial_state": np.zeros(5), "initial_cov": -np.eye(5)}, "initial_cov"),
        ({"initial_state": np.full(5, np.inf)}, "initial_state"),
    ],
)
def test_bad_config_names_the_argument(kwargs: dict, name: str) -> None:  # type: ignore[type-arg]
    t, f, m = _good()
    with pytest.raises(ValueError, match=name):
        kse.run_track(t, f, m, kse.TrackConfig(**kwargs))


def test_no_fix_without_initial_state_is_an_error() -> None:
    t, f, m = _good()
    with pytest.raises(ValueError, match="fixes"):
        kse.run_track(t, np.full_like(f, np.nan), m)


def test_initialisation_from_first_fixes() -> None:
    t, f, m = _good(8)
    f[:2] = np.nan  # the first fix is at step 2
    res = kse.run_track(t, f, m, kse.TrackConfig(), ground_truth=np.c_[np.arange(8.0), np.zeros(8)])
    assert list(res.initialized) == [False, False] + [True] * 6
    np.testing.assert_allclose(res.states[2, :4], [2.0, 0.0, 0.0, 10.0], atol=1e-12)
    np.testing.assert_array_equal(res.states[0], res.states[2])
    assert res.n_fixes == 5  # the fix at step 2 initialises, it is not offered to the gate
    assert np.all(np.isnan(res.nis[:3])) and np.all(np.isfinite(res.nis[3:]))
    assert res.credibility.shape == (3,) and res.inside.shape == (8, 3)


# ---- robustness: long predictions, re-initialisation, initialisation, canonical speed ----------


def car_drive(rng: np.random.Generator, stop_frames: bool, stop_s: float = 30.0):
    """A kinematic car drive independent of the filter's model: 40 s at 10 m/s, braking at
    2 m/s^2, a stop of stop_s seconds, accelerating at 1.5 m/s^2, 40 s at 10 m/s; the yaw rate is
    the speed times a slowly varying curvature (a stopped car does not turn). Frames every metre
    of travel (so no time stamps during the stop), or also one per second while stopped. Fixes
    with i.i.d. Gaussian noise of a stated sigma in [1, 3] m."""
    dt = 0.01
    v = np.r_[
        np.full(4000, 10.0),
        10.0 - 2.0 * dt * np.arange(500),
        np.zeros(int(stop_s / dt)),
        1.5 * dt * np.arange(667),
        np.full(4000, 10.0),
    ]
    tt = np.arange(v.size) * dt
    w = v * 0.01 * np.sin(2 * np.pi * tt / 60.0 + rng.uniform(0, 2 * np.pi))
    th = 0.3 + np.cumsum(w) * dt
    x, y = np.cumsum(v * np.cos(th)) * dt, np.cumsum(v * np.sin(th)) * dt
    dist = np.cumsum(v) * dt
    idx = [0]
    for k in range(1, v.size):
        if dist[k] - dist[idx[-1]] >= 1.0:
            idx.append(k)
    sel = np.array(idx)
    if stop_frames:
        sel = np.unique(np.r_[sel, np.flatnonzero(v == 0)[::100]])
    truth = np.c_[x, y, wrap(th), v, w][sel]
    sig = rng.uniform(1.0, 3.0, sel.size)
    fixes = truth[:, :2] + rng.normal(size=(sel.size, 2)) * sig[:, None]
    mix = np.c_[np.ones(sel.size), sig, sig, np.zeros(sel.size)]
    return tt[sel], truth, fixes, mix


def position_nees(res, truth: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    e = truth[:, :2] - res.states[:, :2]
    return np.einsum("ni,ni->n", e, np.linalg.solve(res.covs[:, :2, :2], e[..., None])[..., 0])


#: The robust options switched off and the old process-noise defaults: the runner as it was.
NOT_ROBUST = dict(
    max_predict_dt=1e9,
    reinit_gap=np.inf,
    init_window=1e-9,
    canonical_speed=False,
    process_noise={"sigma_accel": 1.0, "sigma_yaw_accel": 0.5},
)


@pytest.mark.parametrize("stop_frames", [False, True])
def test_stop_and_go_drive_beats_the_fixes_and_is_credible(stop_frames: bool) -> None:
    """Default configuration on the car drive: better than the raw fixes in every run, bounded
    yaw rate, never reversed, a re-initialisation after the 30 s gap (none when frames arrive
    during the stop), position errors consistent with the reported covariance (2-dof NEES per
    step over the runs inside the chi2 95 % band for most steps, overall mean inside it), and
    never overconfident in the full state (5-dof ANEES at most the band's upper end: the truth's
    speed and yaw rate are smoother than the random-walk model). The not-robust runner fails."""
    rng = np.random.default_rng(7 + stop_frames)
    runs = 12
    pos = []
    full = []
    worst_old_yaw = 0.0
    for _ in range(runs):
        t, truth, fixes, mix = car_drive(rng, stop_frames)
        res = kse.run_track(t, fixes, mix, kse.TrackConfig(), truth[:, :2])
        ok = res.initialized
        fix_err = np.linalg.norm(fixes - truth[:, :2], axis=1).mean()
        assert res.d_err < 0.6 * fix_err, f"d_err {res.d_err:.2f} vs fixes {fix_err:.2f}"
        assert np.max(np.abs(res.states[ok, 4])) < 3.0
        assert np.all(res.states[ok, 3] > -0.5)
        assert res.n_reinit == (0 if stop_frames else 1)
        assert res.credibility[1] > 0.9
        pos.append(position_nees(res, truth))
        full.append(np.where(ok, kse.nees(res.states, res.covs, truth), np.nan))
        old = kse.run_track(t, fixes, mix, kse.TrackConfig(**NOT_ROBUST), truth[:, :2])
        worst_old_yaw = max(worst_old_yaw, float(np.max(np.abs(old.states[:, 4]))))
    p = np.array(pos)
    f = np.array(full)
    steps = ~np.isnan(f).any(axis=0)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * runs) / runs
    per_step = p[:, steps].mean(axis=0)
    assert np.mean((per_step >= lo) & (per_step <= hi)) >= 0.75
    assert lo <= per_step.mean() <= hi
    assert np.nanmean(f) <= stats.chi2.ppf(0.975, 5 * runs) / runs
    assert worst_old_yaw > 3.0, "the drive must be hard for the not-robust runner"


def _simulate_substeps(rng, t, s0, sa, sw, h_max):  # type: ignore[no-untyped-def]
    """Truth from the sub-stepped model: every interval cut into ceil(dt / h_max) equal steps,
    each CTRV plus a piecewise-constant acceleration (numpy, independent of libkse)."""
    s = np.empty((t.size, 5))
    s[0] = s0
    cur = s0.copy()
    for i in range(1, t.size):
        dt = t[i] - t[i - 1]
        m = int(np.ceil(dt / h_max * (1 - 1e-9)))
        h = dt / m
        for _ in range(m):
            a = rng.normal(size=2) * [sa, sw]
            g = np.zeros((5, 2))
            g[0, 0], g[1, 0], g[3, 0] = (
                0.5 * h * h * np.cos(cur[2]),
                0.5 * h * h * np.sin(cur[2]),
                h,
            )
            g[2, 1], g[4, 1] = 0.5 * h * h, h
            cur = ctrv_np(cur, h) + g @ a
            cur[2] = wrap(cur[2])
        s[i] = cur
    return s


def test_long_predictions_are_substeps_and_stay_consistent(rng: np.random.Generator) -> None:
    """Time stamps with gaps of 0.5 to 3 s among 0.1 s steps: truth drawn from the sub-stepped
    model (numpy); ANEES and ANIS inside their 95 % bands (as in the dt = 0.1 s test)."""
    runs, n, sa, sw = 40, 150, 0.5, 0.1
    p0 = np.diag([1.0, 1.0, 0.01, 0.25, 0.0025])
    dts = np.full(n - 1, 0.1)
    dts[::10] = rng.uniform(0.5, 3.0, dts[::10].size)
    t = np.r_[0.0, np.cumsum(dts)]
    nees_all = np.empty((runs, n))
    nis_all = np.empty((runs, n))
    for r in range(runs):
        truth = _simulate_substeps(rng, t, np.array([0.0, 0.0, 0.4, 8.0, 0.05]), sa, sw, 0.2)
        sig = rng.uniform(0.5, 1.5, n)
        mix = np.c_[np.ones(n), sig, sig, np.zeros(n)]
        fixes = truth[:, :2] + rng.normal(size=(n, 2)) * sig[:, None]
        s0 = truth[0] + rng.multivariate_normal(np.zeros(5), p0)
        cfg = kse.TrackConfig(
            process_noise={"sigma_accel": sa, "sigma_yaw_accel": sw},
            initial_state=s0,
            initial_cov=p0,
        )
        res = kse.run_track(t, fixes, mix, cfg)
        assert res.n_reinit == 0
        nees_all[r] = kse.nees(res.states, res.covs, truth)
        nis_all[r] = res.nis
    for name, val, dof in (("ANEES", nees_all, 5), ("ANIS", nis_all[:, 1:], 2)):
        lo, hi = stats.chi2.ppf([0.025, 0.975], dof * runs) / runs
        per_step = val.mean(axis=0)
        frac = np.mean((per_step >= lo) & (per_step <= hi))
        lo_all, hi_all = stats.chi2.ppf([0.025, 0.975], dof * runs * 10) / (runs * 10)
        assert frac >= 0.88, f"{name}: {frac:.3f} of steps inside [{lo:.2f}, {hi:.2f}]"
        assert lo_all <= val.mean() <= hi_all, f"{name} {val.mean():.3f}"


def test_reinitialisation_after_a_gap(rng: np.random.Generator) -> None:
    """A 20 s gap after which the car drives off at right angles: one re-initialisation at the
    first fix whose line fit is complete, the steps before it flagged (no fixes offered), the
    track right after it close to the truth; with reinit_gap = inf there is none and the
    turn is not followed as well."""
    n1, n2 = 100, 150
    t = np.r_[np.arange(n1) * 0.1, 10.0 + 20.0 + np.arange(n2) * 0.1]
    truth = np.zeros((n1 + n2, 5))
    truth[:n1] = np.c_[
        np.arange(n1) * 1.0, np.zeros(n1), np.zeros(n1), np.full(n1, 10.0), 0 * t[:n1]
    ]
    truth[n1:] = np.c_[
        np.full(n2, 100.0),
        np.arange(n2) * 0.8,
        np.full(n2, np.pi / 2),
        np.full(n2, 8.0),
        np.zeros(n2),
    ]
    sig = 1.5
    fixes = truth[:, :2] + rng.normal(size=(n1 + n2, 2)) * sig
    mix = np.tile([1.0, sig, sig, 0.0], (n1 + n2, 1))
    res = kse.run_track(t, fixes, mix, kse.TrackConfig(), truth[:, :2])
    assert res.n_reinit == 1
    k = int(np.flatnonzero(res.reinit)[0])
    assert k > n1 and np.all(res.coasted[n1:k]) and not np.any(res.coasted[k:])
    assert not np.any(res.coasted[:n1])
    offered = int(res.has_fix.sum())
    # Not offered: the fixes up to the first start, those of the bridged steps, the restart's own.
    assert res.n_fixes == offered - (int(np.argmax(res.initialized)) + 1) - (k - n1) - 1
    err = res.error[n1:]
    assert np.median(err) < sig and np.max(err) < 4 * sig
    assert abs(wrap(res.states[k, 2] - np.pi / 2)) < 0.2 and abs(res.states[k, 3] - 8.0) < 2.0
    off = kse.run_track(t, fixes, mix, kse.TrackConfig(reinit_gap=np.inf), truth[:, :2])
    assert off.n_reinit == 0 and not np.any(off.coasted)
    assert off.error[n1 : n1 + 20].mean() > res.error[n1 : n1 + 20].mean()


def test_initial_speed_and_heading_are_accurate_and_consistent() -> None:
    """Straight drives at 10 m/s, a fix every 0.1 s with 1-3 m noise: the initial speed within
    a few m/s (the old two-fix start was off by tens of m/s), and its error consistent with the
    reported covariance (mean squared normalised error of heading and speed at most chi2_2's
    and not far below: the lag terms make it slightly conservative)."""
    rng = np.random.default_rng(11)
    z2 = []
    dv = []
    for _ in range(200):
        n = 80
        th = rng.uniform(-np.pi, np.pi)
        truth = np.c_[
            np.arange(n) * np.cos(th), np.arange(n) * np.sin(th), np.full(n, th), np.full(n, 10.0)
        ]
        sig = rng.uniform(1.0, 3.0, n)
        fixes = truth[:, :2] + rng.normal(size=(n, 2)) * sig[:, None]
        mix = np.c_[np.ones(n), sig, sig, np.zeros(n)]
        t = np.arange(n) * 0.1
        res = kse.run_track(t, fixes, mix, kse.TrackConfig())
        i = int(np.argmax(res.initialized))
        e = np.array([float(wrap(res.states[i, 2] - th)), res.states[i, 3] - 10.0])
        assert abs(e[1]) < 4.0 * np.sqrt(res.covs[i, 3, 3]) and abs(e[1]) < 6.0
        dv.append(e[1])
        z2.append(e @ np.linalg.solve(res.covs[i, 2:4, 2:4], e))
        old = kse.run_track(t, fixes, mix, kse.TrackConfig(init_window=1e-9))
        assert int(np.argmax(old.initialized)) == 0
    assert np.sqrt(np.mean(np.square(dv))) < 2.5
    hi = stats.chi2.ppf(0.999, 2 * len(z2)) / len(z2)
    assert 1.0 <= np.mean(z2) <= hi, f"initial heading/speed NEES {np.mean(z2):.2f}"


def test_canonical_speed_is_an_exact_reparametrisation(rng: np.random.Generator) -> None:
    """Started with v < 0: the flipped run equals the unflipped one mapped by (-v, theta + pi),
    P -> J P J (J = diag(1, 1, 1, -1, 1)); positions and their covariances are identical."""
    t, truth, fixes, mix = traversal(rng, 300, 1)
    s0 = truth[0].copy()
    s0[2] = float(wrap(s0[2] + np.pi))
    s0[3] = -s0[3]
    p0 = np.diag([1.0, 1.0, 0.01, 0.25, 0.0025])
    for filt in ("spf", "gsf"):
        cfg = dict(filter=filt, gsf={"max_components": 1}, initial_state=s0, initial_cov=p0)
        flip = kse.run_track(t, fixes, mix, kse.TrackConfig(canonical_speed=True, **cfg))
        keep = kse.run_track(t, fixes, mix, kse.TrackConfig(canonical_speed=False, **cfg))
        assert flip.n_flips >= 1 and keep.n_flips == 0
        assert np.all(keep.states[:, 3] < 0) and np.all(flip.states[:, 3] > 0)
        j = np.diag([1.0, 1.0, 1.0, -1.0, 1.0])
        mapped = keep.states @ j
        mapped[:, 2] = wrap(mapped[:, 2] + np.pi)
        d = flip.states - mapped
        d[:, 2] = wrap(d[:, 2])
        np.testing.assert_allclose(d, 0.0, atol=1e-8)
        np.testing.assert_allclose(flip.covs, j @ keep.covs @ j, rtol=1e-8, atol=1e-10)


def test_ou_yaw_rate_transition_and_bounded_variance() -> None:
    """OU yaw rate: the transition against its closed form, tau = inf against the CTRV, and the
    yaw-rate variance of a long coast against the geometric series g^2 / (1 - phi^2)."""
    s = np.array([1.0, 2.0, 0.3, 5.0, 0.4])
    dt, tau = 0.2, 1.5
    out = kse.ctrv_transition(s, dt, yaw_rate_tau=tau)
    phi = np.exp(-dt / tau)
    assert out[4] == pytest.approx(phi * 0.4, rel=1e-14)
    assert out[2] == pytest.approx(0.3 + tau * (1 - phi) * 0.4, rel=1e-14)
    turn = tau * (1 - phi) * 0.4  # the arc with that total turn
    assert out[0] == pytest.approx(1.0 + 5.0 * dt / turn * (np.sin(0.3 + turn) - np.sin(0.3)))
    np.testing.assert_array_equal(
        kse.ctrv_transition(s, dt, yaw_rate_tau=np.inf), kse.ctrv_transition(s, dt)
    )
    noise = kse.CtrvNoise(sigma_accel=0.5, sigma_yaw_accel=0.3, yaw_rate_tau=tau)
    ukf = kse.SquareRootUkf(
        np.array([0.0, 0.0, 0.0, 0.0, 0.0]), np.diag([1.0, 1.0, 0.1, 0.1, 0.0]) + 1e-6
    )
    for _ in range(400):
        ukf.predict(dt, noise)
    g = tau * (1 - phi) * 0.3
    assert ukf.cov[4, 4] == pytest.approx(g * g / (1 - phi * phi) + 1e-6 * phi**800, rel=1e-6)
    ctrv = kse.SquareRootUkf(np.zeros(5), np.eye(5) * 1e-6)
    for _ in range(400):
        ctrv.predict(dt, kse.CtrvNoise(sigma_accel=0.5, sigma_yaw_accel=0.3))
    assert ctrv.cov[4, 4] == pytest.approx(400 * (dt * 0.3) ** 2 + 1e-6, rel=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"process_noise": {"yaw_rate_tau": 0.0}}, "yaw_rate_tau"),
        ({"max_predict_dt": 0.0}, "max_predict_dt"),
        ({"reinit_gap": -1.0}, "reinit_gap"),
        ({"init_window": 0.0}, "init_window"),
        ({"init_baseline": -1.0}, "init_baseline"),
        ({"init_baseline": np.nan}, "init_baseline"),
    ],
)
def test_bad_robustness_config_names_the_argument(kwargs: dict, name: str) -> None:  # type: ignore[type-arg]
    t, f, m = _good()
    with pytest.raises(ValueError, match=name):
        kse.run_track(t, f, m, kse.TrackConfig(**kwargs))


def test_config_repr_shows_the_robustness_options() -> None:
    r = repr(
        kse.TrackConfig(reinit_gap=7.0, process_noise={"yaw_rate_tau": 2.0}, canonical_speed=False)
    )
    for part in (
        "reinit_gap=7",
        "yaw_rate_tau=2",
        "max_predict_dt=0.2",
        "init_baseline=5",
        "init_window=10",
        "canonical_speed=False",
    ):
        assert part in r, r


def test_restart_after_gap_does_not_wait_for_a_clean_line_fit() -> None:
    """Regression: with a wide predicted mixture (a rare 1.5 km outlier component, condensed
    sigma ~ 106 m) no constant-velocity fit qualifies; the restart after a gap must then fall
    back to the two-fix start within init_window instead of coasting until one does."""
    rng = np.random.default_rng(7)
    t = np.concatenate([np.arange(0, 40, 0.1), np.arange(70, 200, 0.1)])
    gt = np.stack([10.0 * t, np.zeros_like(t)], axis=1)  # 10 m/s east; no frames in (40, 70)
    fixes = gt + rng.normal(size=gt.shape) * 2.0
    row = [[0.995, 2.0, 2.0, 0.0], [0.005, 1500.0, 1500.0, 0.0]]
    mix = np.tile(np.array(row), (t.size, 1, 1))
    mix[t > 130, 1, 1:3] = 2.0  # a clean line fit becomes possible only 60 s after the gap
    cfg = kse.TrackConfig()
    res = kse.run_track(t, fixes, mix, cfg, ground_truth=gt)
    coasted_t = t[np.asarray(res.coasted, bool) & (t > 40)]
    assert res.n_reinit >= 1
    assert coasted_t.size == 0 or coasted_t.max() - 70.0 <= cfg.init_window + 0.2
    after = t > 70.0 + cfg.init_window + 5.0
    err = np.asarray(res.error)
    assert np.all(np.isfinite(err)) and np.mean(err[after]) < 2.0  # the fixes' own sigma
