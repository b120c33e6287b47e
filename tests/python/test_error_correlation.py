# SPDX-License-Identifier: Apache-2.0
"""kse.track.error_correlation against simulated traversals whose error correlation is known.

The oracle is the simulation's truth: e_k = L_k (sqrt(c) u_k + sqrt(1 - c) v_k) with u_k an exact
unit-variance OU process sampled at the fix times (AR(1), phi = exp(-dt / tau)), v_k white, L_k
the Cholesky factor of the fix's dominant component, and 5 % gross outliers drawn from the wide
second component. The statistical error of the estimate is set by the record length in units of
tau (measured: sd(tau_hat / tau) ~ sqrt(2.7 tau / T_total)), so the traversals are 2,000 tau long
each (at least 3,000 steps): sd ~ 2 % (30 seeds), against the 10 % tolerance.
"""

import math
from typing import Any

import numpy as np
import pytest

from kse.track.error_correlation import (
    INLIER_D2_99,
    CorrelationDiagnostics,
    ErrorCorrelation,
    Segment,
    estimate_error_correlation,
    gate_map,
    normalised_errors,
)

RATE_HZ = 10.0
WIDE = 8.0  # the outlier component's sigmas, in units of the dominant component's


def ou_unit(t: np.ndarray, tau: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) exact unit-variance OU samples at times t,
    u_k = phi_k u_{k-1} + sqrt(1 - phi_k^2) n_k, by blocks of cumulative sums (each block's
    total decay stays representable)."""
    n = t.shape[0]
    out = np.empty((n, 2))
    out[0] = rng.standard_normal(2)
    if math.isinf(tau):
        out[:] = out[0]
        return out
    phi = np.exp(-np.diff(t) / tau)
    innov = np.sqrt(1.0 - phi * phi)[:, None] * rng.standard_normal((n - 1, 2))
    decay = np.concatenate([[0.0], np.cumsum(np.log(phi))])  # log prod phi_1..k
    start = 0
    while start < n - 1:
        stop = min(max(int(np.searchsorted(decay[start] - decay, 600.0)), start + 2), n)
        a = np.exp(decay[start + 1 : stop] - decay[start])[:, None]
        out[start + 1 : stop] = (out[start] + np.cumsum(innov[start : stop - 1] / a, axis=0)) * a
        start = stop - 1
    return out


def segment(
    rng: np.random.Generator,
    n: int,
    share: float,
    tau: float,
    *,
    irregular: bool = False,
    outliers: float = 0.05,
    missing: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One traversal: (t, car-frame errors, (N, 2, 4) mixtures), fixes at 10 Hz (or irregular
    0.05-0.15 s steps with 1-8 s gaps after 1 % of them)."""
    if irregular:
        steps = rng.uniform(0.05, 0.15, n - 1)
        gaps = rng.random(n - 1) < 0.01
        steps[gaps] += rng.uniform(1.0, 8.0, int(gaps.sum()))
        t = 50.0 + np.concatenate([[0.0], np.cumsum(steps)])
    else:
        t = 50.0 + np.arange(n) / RATE_HZ
    sx, sy = np.exp(rng.uniform(math.log(0.5), math.log(5.0), (2, n)))
    r = rng.uniform(-0.8, 0.8, n)
    w = rng.uniform(0.8, 0.95, n)
    dominant = np.stack([w, sx, sy, r], axis=1)
    wide = np.stack([1.0 - w, WIDE * sx, WIDE * sy, r], axis=1)
    params = np.stack([wide, dominant], axis=1)  # dominant second: it is found by weight
    eta = math.sqrt(1.0 - share) * rng.standard_normal((n, 2))
    if share > 0:
        eta += math.sqrt(share) * ou_unit(t, tau, rng)
    bad = rng.random(n) < outliers
    eta[bad] = WIDE * rng.standard_normal((int(bad.sum()), 2))
    e = np.stack([sx * eta[:, 0], r * sy * eta[:, 0] + sy * np.sqrt(1 - r * r) * eta[:, 1]], 1)
    e[rng.random(n) < missing] = np.nan
    return t, e, params


def traversals(seed: int, share: float, tau: float, **kw: Any) -> list[Segment]:
    rng = np.random.default_rng(seed)
    n = max(3000, int(2000 * tau * RATE_HZ)) if math.isfinite(tau) else 10_000
    return [segment(rng, n, share, tau, **kw) for _ in range(3)]


CASES = [(c, tau) for c in (0.3, 0.6, 0.8) for tau in (2.0, 10.0, 30.0)]


@pytest.mark.parametrize(("share", "tau"), CASES)
def test_recovers_share_and_tau(share: float, tau: float) -> None:
    seed = 100 + CASES.index((share, tau))
    est = estimate_error_correlation(traversals(seed, share, tau, missing=0.05))
    assert est.share == pytest.approx(share, rel=0.10)
    assert est.tau == pytest.approx(tau, rel=0.10)


def test_irregular_time_stamps_with_gaps() -> None:
    segs = traversals(7, 0.6, 5.0, irregular=True, missing=0.1)
    est, diag = estimate_error_correlation(segs, diagnostics=True)
    assert est.share == pytest.approx(0.6, rel=0.10)
    assert est.tau == pytest.approx(5.0, rel=0.10)
    # irregular stamps fill every bin from the shortest lag on
    assert diag.lag.size == diag.count.size and diag.lag.size >= 35


def test_white_noise_gives_no_correlated_share() -> None:
    est, diag = estimate_error_correlation(traversals(8, 0.0, 1.0), diagnostics=True)
    assert est.share < 0.01
    assert np.all(np.abs(diag.rho) < 0.03)


def test_constant_bias_is_infinite_tau() -> None:
    est = estimate_error_correlation(traversals(9, 0.5, math.inf), max_lag=60.0)
    assert est.tau > 1e4 and est.share > 0.1


def test_outliers_and_the_gate() -> None:
    """Without the gate the wide component's draws swamp the second moments; with it the share
    is only slightly low (the gated-in outliers, ~0.35 % of the fixes here, are uncorrelated)."""
    segs = traversals(10, 0.6, 2.0)
    gated = estimate_error_correlation(segs)
    ungated = estimate_error_correlation(segs, inlier_d2=math.inf)
    assert gated.share == pytest.approx(0.6, rel=0.05)
    assert ungated.share < 0.3
    # and with no outliers the gate's own truncation is modelled, not a bias
    clean = traversals(11, 0.6, 2.0, outliers=0.0)
    for d2 in (INLIER_D2_99, 4.0, math.inf):
        assert estimate_error_correlation(clean, inlier_d2=d2).share == pytest.approx(0.6, rel=0.03)


def test_gate_map_matches_monte_carlo() -> None:
    rng = np.random.default_rng(12)
    n = 1_000_000
    for r in (0.2, 0.6, 0.9):
        x = rng.standard_normal((n, 2))
        y = r * x + math.sqrt(1 - r * r) * rng.standard_normal((n, 2))
        ix, iy = (x * x).sum(1) < INLIER_D2_99, (y * y).sum(1) < INLIER_D2_99
        both = ix & iy
        want = np.mean((x[both] * y[both]).sum(1)) / np.mean((x[ix] ** 2).sum(1))
        assert gate_map(np.array([r]), INLIER_D2_99)[0] == pytest.approx(want, abs=0.003)
    assert gate_map(np.array([0.0, 1.0]), INLIER_D2_99) == pytest.approx([0.0, 1.0])
    np.testing.assert_array_equal(gate_map(np.array([0.3]), math.inf), [0.3])


def test_pair_subsampling_is_deterministic_and_close() -> None:
    segs = traversals(13, 0.6, 2.0)
    full, d_full = estimate_error_correlation(segs, diagnostics=True)
    sub1, d_sub = estimate_error_correlation(segs, max_pairs_per_bin=2000, diagnostics=True)
    sub2 = estimate_error_correlation(segs, max_pairs_per_bin=2000)
    assert sub1 == sub2
    assert d_full.stride == 1 and d_sub.stride > 1 and d_sub.count.max() <= 2000 + len(segs)
    assert sub1.share == pytest.approx(full.share, rel=0.1)
    assert sub1.tau == pytest.approx(full.tau, rel=0.2)


def test_diagnostics_report() -> None:
    segs = traversals(14, 0.6, 2.0, missing=0.1)
    est, d = estimate_error_correlation(segs, diagnostics=True, n_bins=20, max_lag=30.0)
    assert isinstance(d, CorrelationDiagnostics)
    assert np.all(np.diff(d.lag) > 0) and np.all((d.lag >= d.lag_lo) & (d.lag < d.lag_hi))
    assert d.lag[-1] < 30.0 and d.lag.size <= 20
    assert d.n_inliers < d.n_fixes < 3 * len(segs[0][0])
    np.testing.assert_allclose(d.fitted, gate_map(est.correlation(d.lag), INLIER_D2_99))
    text = d.format()
    assert "inliers" in text and len(text.splitlines()) == d.lag.size + 2


def test_normalised_errors_use_the_dominant_cholesky_factor() -> None:
    params = np.array([[[0.2, 9.0, 9.0, 0.0], [0.8, 2.0, 3.0, 0.5]]])
    cov = np.array([[4.0, 3.0], [3.0, 9.0]])
    e = np.array([[1.0, -2.0]])
    eta = normalised_errors(e, params)
    np.testing.assert_allclose(np.linalg.cholesky(cov) @ eta[0], e[0], rtol=1e-12)


def test_error_correlation_json_and_phi() -> None:
    ec = ErrorCorrelation(share=0.4, tau=8.0)
    assert ErrorCorrelation.from_json(ec.to_json()) == ec
    assert ec.phi(8.0) == pytest.approx(math.exp(-1.0))
    np.testing.assert_allclose(ec.phi(np.array([0.0, 16.0])), [1.0, math.exp(-2.0)])
    np.testing.assert_allclose(ec.correlation(np.array([0.0, 8.0])), [1.0, 0.4 * math.exp(-1)])
    bias = ErrorCorrelation(share=0.5, tau=math.inf)
    assert bias.to_json() == {"share": 0.5, "tau": None}
    assert ErrorCorrelation.from_json({"share": 0.5, "tau": None}) == bias
    assert bias.phi(1e6) == 1.0
    for kw, field in (
        ({"share": 1.0, "tau": 1.0}, "share"),
        ({"share": -0.1, "tau": 1.0}, "share"),
        ({"share": math.nan, "tau": 1.0}, "share"),
        ({"share": 0.5, "tau": 0.0}, "tau"),
        ({"share": 0.5, "tau": math.nan}, "tau"),
        ({"share": "0.5", "tau": 1.0}, "share"),
    ):
        with pytest.raises(ValueError, match=field):
            ErrorCorrelation(**kw)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tau is required"):
        ErrorCorrelation.from_json({"share": 0.5})
    with pytest.raises(ValueError, match="unknown"):
        ErrorCorrelation.from_json({"share": 0.5, "tau": 1.0, "c": 1})
    with pytest.raises(ValueError, match="dt"):
        ec.phi(-1.0)


def test_bad_input_names_the_argument() -> None:
    t, e, p = segment(np.random.default_rng(15), 500, 0.5, 2.0)
    good = (t, e, p)
    bad_t = t.copy()
    bad_t[10] = bad_t[9]
    bad_p = p.copy()
    bad_p[3, 1, 1] = -1.0
    cases = [
        ([], "segments"),
        ([(t, e)], r"segments\[0\]"),
        ([good, (t, e[:-1], p)], r"segments\[1\]: errors"),
        ([(t, e, p[:, :, :3])], "params"),
        ([(t[:, None], e, p)], "t must have shape"),
        ([(bad_t, e, p)], "strictly increasing"),
        ([(t, e, bad_p)], "sigma"),
        ([(t[:20], e[:20], p[:20])], "inlier"),
    ]
    for segs, msg in cases:
        with pytest.raises(ValueError, match=msg):
            estimate_error_correlation(segs)  # type: ignore[arg-type]
    for kw, msg in (
        ({"max_lag": 0.0}, "max_lag"),
        ({"max_lag": math.inf}, "max_lag"),
        ({"max_lag": 0.01}, "max_lag"),
        ({"inlier_d2": -1.0}, "inlier_d2"),
        ({"n_bins": 2}, "n_bins"),
        ({"max_pairs_per_bin": 1}, "max_pairs_per_bin"),
    ):
        with pytest.raises(ValueError, match=msg):
            estimate_error_correlation([good], **kw)  # type: ignore[arg-type]
    # NaN rows are no fix: skipped, also where their params are NaN
    e2, p2 = e.copy(), p.copy()
    e2[::7], p2[::7] = np.nan, np.nan
    assert estimate_error_correlation([(t, e2, p2)]).share > 0


def _regime_drive(rng: np.random.Generator, n: int, sizes: list[float], tau: float):
    """10 Hz; the regime cycles through `sizes` every 300 s (30 tau: its variance settles in the
    first few per cent of a block); error = Gauss-Markov part of the regime's size (the filters'
    model: innovation variance (1 - phi^2) size^2) + white 0.7 m."""
    t = np.arange(n) * 0.1
    reg = (t // 300).astype(int) % len(sizes)
    s = np.asarray(sizes)[reg]
    phi = np.exp(-0.1 / tau)
    b = np.zeros((n, 2))
    b[0] = rng.normal(0, s[0], 2)
    for i in range(1, n):
        b[i] = phi * b[i - 1] + rng.normal(0, s[i] * np.sqrt(1 - phi**2), 2)
    e = b + rng.normal(0, 0.7, (n, 2))
    tot = np.sqrt(s**2 + 0.49)
    params = np.stack([np.ones(n), tot, tot, np.zeros(n)], 1)[:, None, :]
    return t, e, params, reg


def test_regime_sigma_recovers_the_sizes_per_regime() -> None:
    from kse.track.error_correlation import estimate_regime_sigma

    rng = np.random.default_rng(11)
    sizes, tau = [0.8, 2.0, 3.5], 10.0
    segs = [_regime_drive(rng, 18000, sizes, tau) for _ in range(4)]
    got = estimate_regime_sigma(segs, tau, 3)
    np.testing.assert_allclose(got, sizes, rtol=0.1)
    # white errors only: no correlated part (floored at min_sigma's order)
    t, e, p, reg = segs[0]
    white = rng.normal(0, 1.0, e.shape)
    got_w = estimate_regime_sigma([(t, white, p, reg)], tau, 3)
    assert np.all(got_w < 0.2)


def test_regime_sigma_errors_name_the_argument() -> None:
    from kse.track.error_correlation import estimate_regime_sigma

    t, e, p, reg = _regime_drive(np.random.default_rng(0), 4000, [1.0, 2.0], 10.0)
    with pytest.raises(ValueError, match="n_regimes must be an integer >= 1"):
        estimate_regime_sigma([(t, e, p, reg)], 10.0, 0)
    with pytest.raises(ValueError, match=r"regime indices must lie in \[0, 1\)"):
        estimate_regime_sigma([(t, e, p, reg)], 10.0, 1)
    with pytest.raises(ValueError, match="tau must be > 0"):
        estimate_regime_sigma([(t, e, p, reg)], -1.0, 2)
    with pytest.raises(ValueError, match=r"regime must have shape \(4000,\)"):
        estimate_regime_sigma([(t, e, p, reg[:-1])], 10.0, 2)
    with pytest.raises(ValueError, match="lags must be positive"):
        estimate_regime_sigma([(t, e, p, reg)], 10.0, 2, lags=[0.0])
