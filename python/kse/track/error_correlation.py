# SPDX-License-Identifier: Apache-2.0
"""Time correlation of consecutive fix errors, and its estimation from traversals with truth.

Model (the filters' view, docs/filters.md "Estimating the correlation of fix errors"): a fix's
car-frame error is e_k = b_k + w_k with w_k white, covariance (1 - c) R_k, and b_k a first-order
Gauss-Markov (AR(1)) process with covariance c R_k at step k and correlation phi = exp(-dt / tau)
between steps dt apart. R_k is the covariance of the fix's dominant (heaviest-weight) mixture
component. The normalised error eta_k = L_k^-1 e_k (L_k the lower Cholesky factor of R_k) then
has unit variance per axis, independent axes, and lag correlation

    rho(dt) = c exp(-dt / tau)   for dt > 0   (1 at dt = 0).

``estimate_error_correlation`` fits (c, tau) to the empirical lag correlation of eta over the
inlier fixes of some traversals. Mixture arrays are (N, K, 4) rows (w, sigma_x, sigma_y, rho) in
the car frame, errors (N, 2) car-frame e = r_gt - r_hat, as in kse.eval.measurement.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, overload

import numpy as np

Segment = tuple[np.ndarray, np.ndarray, np.ndarray]  # t (N,), errors (N, 2), params (N, K, 4)

INLIER_D2_99 = -2.0 * math.log(0.01)  # chi2_2 0.99 quantile, 9.21
MIN_INLIERS = 50
_SHARE_MAX = 1.0 - 1e-6  # the fit's upper bound on c (c = 1 would leave no white part)


@dataclass(frozen=True)
class ErrorCorrelation:
    """Share c in [0, 1) of the fix-error covariance that is time-correlated, and its
    correlation time tau in seconds (> 0; inf = a constant bias per traversal)."""

    share: float
    tau: float

    def __post_init__(self) -> None:
        share, tau = self.share, self.tau
        if isinstance(share, bool) or not isinstance(share, numbers.Real):
            raise ValueError(f"share must be a number, got {share!r}")
        if isinstance(tau, bool) or not isinstance(tau, numbers.Real):
            raise ValueError(f"tau must be a number, got {tau!r}")
        if not 0.0 <= share < 1.0:
            raise ValueError(f"share must lie in [0, 1), got {share}")
        if math.isnan(tau) or not tau > 0.0:
            raise ValueError(f"tau must be > 0 seconds (inf allowed), got {tau}")
        object.__setattr__(self, "share", float(share))
        object.__setattr__(self, "tau", float(tau))

    @overload
    def phi(self, dt: float) -> float: ...
    @overload
    def phi(self, dt: np.ndarray) -> np.ndarray: ...
    def phi(self, dt: float | np.ndarray) -> float | np.ndarray:
        """AR(1) coefficient exp(-dt / tau) of the correlated part over dt >= 0 seconds."""
        d = np.asarray(dt, dtype=np.float64)
        if np.any(~(d >= 0.0)):
            raise ValueError("dt must be >= 0 seconds")
        out = np.ones_like(d) if math.isinf(self.tau) else np.exp(-d / self.tau)
        return float(out) if out.ndim == 0 else out

    @overload
    def correlation(self, dt: float) -> float: ...
    @overload
    def correlation(self, dt: np.ndarray) -> np.ndarray: ...
    def correlation(self, dt: float | np.ndarray) -> float | np.ndarray:
        """Lag correlation of the normalised errors: c phi(dt) for dt > 0, 1 at dt = 0."""
        d = np.asarray(dt, dtype=np.float64)
        out = np.where(d == 0.0, 1.0, self.share * np.asarray(self.phi(d)))
        return float(out) if out.ndim == 0 else out

    def to_json(self) -> dict[str, Any]:
        """{"share": c, "tau": seconds}; an infinite tau is written as null (strict JSON)."""
        return {"share": self.share, "tau": None if math.isinf(self.tau) else self.tau}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> ErrorCorrelation:
        """Inverse of to_json; tau null (or inf) = infinite. ValueError naming the field."""
        if not isinstance(obj, Mapping):
            raise ValueError(f"error correlation must be a JSON object, got {type(obj).__name__}")
        for key in ("share", "tau"):
            if key not in obj:
                raise ValueError(f"{key} is required")
        extra = sorted(set(obj) - {"share", "tau"})
        if extra:
            raise ValueError(f"unknown field(s) {extra}; expected share, tau")
        tau = obj["tau"]
        return cls(share=obj["share"], tau=math.inf if tau is None else tau)


@dataclass(frozen=True)
class CorrelationDiagnostics:
    """What the fit saw: the binned empirical lag correlation of the normalised inlier errors."""

    lag: np.ndarray  # (B,) mean dt of the pairs in each non-empty bin, seconds
    lag_lo: np.ndarray  # (B,) bin edges, seconds
    lag_hi: np.ndarray  # (B,)
    rho: np.ndarray  # (B,) empirical correlation (normalised by the empirical variance)
    count: np.ndarray  # (B,) pairs used (the fit's weights)
    fitted: np.ndarray  # (B,) the fitted model's expected empirical rho (gate included)
    n_fixes: int  # fixes with a finite error
    n_inliers: int  # of them, inside the gate
    variance: float  # mean |eta|^2 / 2 over the inliers (gate-truncated; ~0.95 at 0.99)
    inlier_d2: float
    stride: int  # pair origins: every stride-th inlier fix (1 = all)

    def format(self) -> str:
        """A small text table for reports."""
        lines = [
            f"inliers {self.n_inliers} / {self.n_fixes} fixes (d2 < {self.inlier_d2:.3g}), "
            f"var(eta) = {self.variance:.3f}, pair stride {self.stride}",
            f"{'lag [s]':>9} {'rho':>7} {'fit':>7} {'pairs':>8}",
        ]
        for dt, r, f, n in zip(self.lag, self.rho, self.fitted, self.count, strict=True):
            lines.append(f"{dt:9.3f} {r:7.3f} {f:7.3f} {int(n):8d}")
        return "\n".join(lines)


def normalised_errors(errors: np.ndarray, params: np.ndarray) -> np.ndarray:
    """eta = L^-1 e with L the lower Cholesky factor of each row's dominant component."""
    k = np.argmax(params[..., 0], axis=1)
    dom = np.take_along_axis(params, k[:, None, None], axis=1)[:, 0]
    sx, sy, r = dom[:, 1], dom[:, 2], dom[:, 3]
    eta0 = errors[:, 0] / sx
    eta1 = (errors[:, 1] - r * sy * eta0) / (sy * np.sqrt(1.0 - r * r))
    return np.stack([eta0, eta1], axis=1)


def _check_segment(i: int, seg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated (t, eta) of one segment's fixes with a finite error."""
    name = f"segments[{i}]"
    if not isinstance(seg, Sequence) or len(seg) != 3:
        raise ValueError(f"{name} must be a (t, errors, params) triple")
    t, e, p = (np.asarray(a, dtype=np.float64) for a in seg)
    n = t.shape[0] if t.ndim == 1 else -1
    if n < 0:
        raise ValueError(f"{name}: t must have shape (N,), got {t.shape}")
    if e.shape != (n, 2):
        raise ValueError(f"{name}: errors must have shape ({n}, 2), got {e.shape}")
    if p.ndim != 3 or p.shape[0] != n or p.shape[2] != 4 or p.shape[1] < 1:
        raise ValueError(f"{name}: params must have shape ({n}, K, 4), got {p.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: t must be finite")
    if n > 1 and not np.all(np.diff(t) > 0):
        raise ValueError(f"{name}: t must be strictly increasing")
    ok = np.all(np.isfinite(e), axis=1)
    t, e, p = t[ok], e[ok], p[ok]
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: params must be finite where there is a fix")
    if np.any(p[..., 0] < 0) or np.any(p[..., 0].sum(axis=1) <= 0):
        raise ValueError(f"{name}: params weights must be >= 0 with a positive sum")
    if np.any(p[..., 1:3] <= 0) or np.any(np.abs(p[..., 3]) >= 1):
        raise ValueError(f"{name}: params need sigma_x, sigma_y > 0 and |rho| < 1")
    return t, normalised_errors(e, p)


@functools.lru_cache(maxsize=8)
def _gate_table(q: float, nodes: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """g(r) on a grid of r in [0, 1]: the expected empirical correlation of unit 2-D Gaussian
    pairs with per-axis correlation r when both ends must satisfy |eta|^2 < q and the variance
    is the (truncated) one of all inliers. Gauss-Legendre quadrature in polar coordinates:

        g(r) = E[x.y 1(|x|^2<q) 1(|y|^2<q)] / P(both in)  /  (E[|x|^2 1(|x|^2<q)] / P(in)).

    g(r) ~ r E[x_1^2 | in] for small r (0.953 r at the 0.99 gate) and g(1) = 1."""
    from scipy.special import ive

    qq = math.sqrt(q)
    z, wz = np.polynomial.legendre.leggauss(nodes)
    s = 0.5 * qq * (z + 1.0)  # radii of x and of y share the nodes
    ws = 0.5 * qq * wz
    dens_s = s * np.exp(-0.5 * s * s) * ws  # radial density of x times the weight
    p_in = -math.expm1(-0.5 * q)
    var = float(np.sum(dens_s * s * s)) / 2.0 / p_in  # E[x_1^2 | in]
    r_grid = np.concatenate([np.linspace(0.0, 0.99, 100), [1.0]])
    g = np.empty_like(r_grid)
    u = s[None, :]
    for i, r in enumerate(r_grid[:-1]):
        sig2 = 1.0 - r * r
        mu = r * s[:, None]  # (S, 1): |E[y | x]|
        kap = u * mu / sig2
        base = np.exp(-((u - mu) ** 2) / (2.0 * sig2)) / sig2 * ws[None, :]
        h = np.sum(base * u * u * ive(1, kap), axis=1)  # E[y.x_hat 1(|y|<Q) | |x| = s]
        p = np.sum(base * u * ive(0, kap), axis=1)  # P(|y| < Q | |x| = s)
        num = np.sum(dens_s * s * h) / np.sum(dens_s * p)  # E[x.y | both in]
        g[i] = num / 2.0 / var
    g[-1] = 1.0
    return r_grid, g


def gate_map(r: np.ndarray, inlier_d2: float) -> np.ndarray:
    """The expected empirical lag correlation of gated inliers whose true correlation is r."""
    r = np.asarray(r, dtype=np.float64)
    if math.isinf(inlier_d2):
        return r
    grid, g = _gate_table(float(inlier_d2))
    return np.sign(r) * np.interp(np.abs(r), grid, g)


def _check_options(
    segments: Sequence[Segment],
    max_lag: float,
    inlier_d2: float,
    n_bins: int,
    max_pairs_per_bin: int,
) -> None:
    if isinstance(segments, np.ndarray) or not isinstance(segments, Sequence) or not segments:
        raise ValueError("segments must be a non-empty list of (t, errors, params) triples")
    if not (math.isfinite(max_lag) and max_lag > 0):
        raise ValueError(f"max_lag must be a finite number of seconds > 0, got {max_lag}")
    if math.isnan(inlier_d2) or not inlier_d2 > 0:
        raise ValueError(f"inlier_d2 must be > 0 (inf = no gate), got {inlier_d2}")
    if isinstance(n_bins, bool) or not isinstance(n_bins, int) or n_bins < 3:
        raise ValueError(f"n_bins must be an integer >= 3, got {n_bins!r}")
    if not isinstance(max_pairs_per_bin, int) or max_pairs_per_bin < 10:
        raise ValueError(f"max_pairs_per_bin must be an integer >= 10, got {max_pairs_per_bin!r}")


def _lag_sums(
    checked: list[tuple[np.ndarray, np.ndarray]],
    inlier: list[np.ndarray],
    edges: np.ndarray,
    stride: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per lag bin: the sum of eta_i.eta_j / 2, the sum of dt and the number of inlier pairs
    (step 3 of estimate_error_correlation)."""
    n_bins = edges.shape[0] - 1
    sum_p = np.zeros(n_bins)
    sum_dt = np.zeros(n_bins)
    count = np.zeros(n_bins, dtype=np.int64)
    for (t, eta), m in zip(checked, inlier, strict=True):
        # Partners are looked up among all fixes and the pair is kept only if both are inliers:
        # substituting the next inlier for a gated-out partner would select on its error.
        origin = np.flatnonzero(m)[::stride]
        t0 = t[origin]
        for b in range(n_bins):
            j = np.searchsorted(t, t0 + edges[b], side="left")
            inside = j < t.shape[0]
            i_ok, j_ok = origin[inside], j[inside]
            dt = t[j_ok] - t[i_ok]
            sel = (dt < edges[b + 1]) & m[j_ok]
            i_ok, j_ok, dt = i_ok[sel], j_ok[sel], dt[sel]
            sum_p[b] += np.einsum("ni,ni->", eta[i_ok], eta[j_ok]) / 2.0
            sum_dt[b] += dt.sum()
            count[b] += dt.size
    return sum_p, sum_dt, count


def _fit_share_rate(
    lag: np.ndarray, rho: np.ndarray, w: np.ndarray, inlier_d2: float, max_lag: float
) -> tuple[Any, Callable[[np.ndarray], np.ndarray]]:
    """Step 4 of estimate_error_correlation: the least-squares fit of x = (c, 1 / tau) and the
    model rho(lag) = g(c exp(-lag / tau)) it fitted."""
    from scipy.optimize import least_squares

    def model(x: np.ndarray) -> np.ndarray:
        return gate_map(x[0] * np.exp(-lag * x[1]), inlier_d2)

    # x = (c, 1 / tau); rate 0 is tau = inf. Start from the shortest lag and the 1/e point.
    c0 = float(np.clip(rho[0], 0.05, 0.95))
    below = np.nonzero(rho < rho[0] / math.e)[0]
    a0 = 1.0 / float(lag[below[0]]) if below.size else 1.0 / float(lag[-1])
    # tau >= the shortest lag: a correlation that dies out between consecutive fixes is white
    # noise at the fix times (and c exp(-dt / tau) with tau -> 0 would fit white data with any c)
    a_max = 1.0 / float(lag[0])
    fit = least_squares(
        lambda x: w * (model(x) - rho),
        x0=[c0, min(a0, a_max)],
        bounds=([0.0, 0.0], [_SHARE_MAX, a_max]),
        x_scale=[0.1, max(a0, 1.0 / max_lag)],
    )
    return fit, model


def _gate(
    checked: list[tuple[np.ndarray, np.ndarray]], inlier_d2: float, n_fixes: int
) -> tuple[list[np.ndarray], int]:
    """Per traversal the inlier mask (|eta|^2 < inlier_d2) and the number of inliers in all;
    raises ValueError with fewer than MIN_INLIERS."""
    inlier = [np.einsum("ni,ni->n", eta, eta) < inlier_d2 for _, eta in checked]
    n_in = int(sum(np.count_nonzero(m) for m in inlier))
    if n_in < MIN_INLIERS:
        raise ValueError(
            f"segments: only {n_in} inlier fixes (d2 < {inlier_d2:.3g}) of {n_fixes}; "
            f"need at least {MIN_INLIERS}"
        )
    return inlier, n_in


def _lag_edges(
    checked: list[tuple[np.ndarray, np.ndarray]], max_lag: float, n_bins: int
) -> np.ndarray:
    """The n_bins + 1 log-spaced lag bin edges, from half the median fix spacing to max_lag."""
    steps = np.concatenate([np.diff(t) for t, _ in checked])
    if steps.size == 0:
        raise ValueError("segments: need at least two fixes in one traversal")
    lo = 0.5 * float(np.median(steps))
    if not lo < max_lag:
        raise ValueError(f"max_lag ({max_lag} s) must exceed half the median fix spacing ({lo} s)")
    return np.geomspace(lo, max_lag, n_bins + 1)


def _binned_rho(
    checked: list[tuple[np.ndarray, np.ndarray]],
    inlier: list[np.ndarray],
    edges: np.ndarray,
    stride: int,
    variance: float,
    max_lag: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The empirical lag correlation: (filled, lag, rho, count), filled the mask of the bins
    with pairs (at least 3 needed), lag and rho the mean dt and correlation in each filled bin,
    count the pairs of every bin."""
    sum_p, sum_dt, count = _lag_sums(checked, inlier, edges, stride)
    filled = count > 0
    if np.count_nonzero(filled) < 3:
        raise ValueError(
            f"segments: pairs of inlier fixes within {max_lag} s fill only "
            f"{np.count_nonzero(filled)} lag bins; need at least 3"
        )
    lag = sum_dt[filled] / count[filled]
    rho = sum_p[filled] / count[filled] / variance
    return filled, lag, rho, count


@overload
def estimate_error_correlation(
    segments: Sequence[Segment],
    *,
    max_lag: float = ...,
    inlier_d2: float = ...,
    n_bins: int = ...,
    max_pairs_per_bin: int = ...,
    diagnostics: Literal[False] = ...,
) -> ErrorCorrelation: ...
@overload
def estimate_error_correlation(
    segments: Sequence[Segment],
    *,
    max_lag: float = ...,
    inlier_d2: float = ...,
    n_bins: int = ...,
    max_pairs_per_bin: int = ...,
    diagnostics: Literal[True],
) -> tuple[ErrorCorrelation, CorrelationDiagnostics]: ...
def estimate_error_correlation(
    segments: Sequence[Segment],
    *,
    max_lag: float = 120.0,
    inlier_d2: float = INLIER_D2_99,
    n_bins: int = 40,
    max_pairs_per_bin: int = 200_000,
    diagnostics: bool = False,
) -> ErrorCorrelation | tuple[ErrorCorrelation, CorrelationDiagnostics]:
    """Fit (share c, tau) of rho(dt) = c exp(-dt / tau) to traversals with ground truth.

    segments: one (t (N,), errors (N, 2), params (N, K, 4)) per traversal; errors car-frame
    e = r_gt - r_hat, NaN rows = no fix (skipped). Pairs are only formed within a traversal.

    1. Inliers: fixes with d2 = e^T R^-1 e < inlier_d2 under their dominant component (default
       the chi2_2 0.99 quantile). Gross outliers (a wide component's draws, wrong places) would
       otherwise dominate the second moments: being uncorrelated they inflate the variance and
       pull c down (far below the truth, tests); seen for many frames they pull it up. Those
       that fall inside the gate still pull c down a little (5 % outliers at 8 sigma: 0.35 % of
       the fixes get in, c comes out ~1.5 % low). The gate also drops the largest 1 % of the
       genuine inliers, which alone would lower the empirical correlation by ~5 % (0.953 r for
       small r); that is modelled exactly for Gaussian inliers (``gate_map``) and fitted
       through, so it does not bias (c, tau). inlier_d2=inf disables the gate.
    2. eta = L^-1 e per fix; moments about zero (the model is zero-mean: a constant bias is
       correlated error with tau = inf).
    3. Lags: n_bins log-spaced dt bins from half the median fix spacing to max_lag seconds.
       For every bin each inlier fix is paired with the first fix of its traversal at least the
       bin's lower edge later, and the pair is kept if that dt is inside the bin and the partner
       is an inlier too; irregular stamps and gaps are so binned on their actual dt. (Taking the
       next inlier instead of a gated-out partner would select on the errors: tau came out 2 %
       long.) With more than max_pairs_per_bin inliers only every stride-th inlier is a pair
       origin (deterministic sub-sampling; neighbouring pairs carry little extra information).
       rho_b = mean over pairs of eta_i.eta_j / 2, divided by the pooled variance
       mean |eta|^2 / 2 over all inliers (both axes pooled).
    4. (c, tau) by weighted least squares (weights = pair counts, scipy least_squares) on
       rho_b = g(c exp(-lag_b / tau)), g the gate's map; c in [0, 1), tau in [shortest lag,
       inf] (faster correlation is white noise at the fix times). When c ~ 0, tau means nothing.

    Returns the ErrorCorrelation, or (it, CorrelationDiagnostics) with diagnostics=True.
    """
    _check_options(segments, max_lag, inlier_d2, n_bins, max_pairs_per_bin)
    checked = [_check_segment(i, seg) for i, seg in enumerate(segments)]
    n_fixes = sum(t.shape[0] for t, _ in checked)
    inlier, n_in = _gate(checked, inlier_d2, n_fixes)
    edges = _lag_edges(checked, max_lag, n_bins)
    variance = float(sum(np.sum(eta[m] ** 2) for (_, eta), m in zip(checked, inlier, strict=True)))
    variance /= 2.0 * n_in
    stride = max(1, -(-n_in // max_pairs_per_bin))

    filled, lag, rho, count = _binned_rho(checked, inlier, edges, stride, variance, max_lag)
    w = np.sqrt(count[filled].astype(np.float64))

    fit, model = _fit_share_rate(lag, rho, w, inlier_d2, max_lag)
    share, rate = float(fit.x[0]), float(fit.x[1])
    result = ErrorCorrelation(share=min(share, _SHARE_MAX), tau=math.inf if rate <= 0 else 1 / rate)
    if not diagnostics:
        return result
    diag = CorrelationDiagnostics(
        lag=lag,
        lag_lo=edges[:-1][filled],
        lag_hi=edges[1:][filled],
        rho=rho,
        count=count[filled],
        fitted=model(fit.x),
        n_fixes=n_fixes,
        n_inliers=n_in,
        variance=variance,
        inlier_d2=float(inlier_d2),
        stride=stride,
    )
    return result, diag


RegimeSegment = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # t, errors, params, regime


def estimate_regime_sigma(
    segments: Sequence[RegimeSegment],
    tau: float,
    n_regimes: int,
    *,
    lags: Sequence[float] = (1.0, 2.0),
    inlier_d2: float = INLIER_D2_99,
    min_sigma: float = 0.05,
) -> np.ndarray:
    """Per regime r, the size sigma_r (m, per axis) of the fix error's time-correlated part,
    from the autocovariance of the car-frame errors in metres (no normalisation: the part that
    persists need not scale with the predicted covariance):

        sigma_r^2 = sum over pairs of (e_i . e_j / 2) / exp(-dt_ij / tau)  /  number of pairs,

    over inlier fixes i of regime r (d2 < inlier_d2 under their dominant component, as in
    estimate_error_correlation) and, for each lag L in ``lags`` (s), j the first fix of the
    same traversal at least L later, kept when it is an inlier and dt_ij < 2 L. Under the
    filters' model e = b + w (b Gauss-Markov with covariance sigma_r^2 I and correlation
    exp(-dt / tau), w white) each pair's term has mean sigma_r^2 when the regime holds over the
    lag. A regime with fewer than MIN_INLIERS pairs gets the pooled estimate; estimates are
    floored at min_sigma. segments: one (t (N,), errors (N, 2), params (N, K, 4), regime (N,)
    int) per traversal, NaN error rows = no fix. Returns (n_regimes,) float64."""
    if isinstance(n_regimes, bool) or not isinstance(n_regimes, numbers.Integral) or n_regimes < 1:
        raise ValueError(f"n_regimes must be an integer >= 1, got {n_regimes!r}")
    if not (isinstance(tau, numbers.Real) and tau > 0):
        raise ValueError(f"tau must be > 0 seconds (inf allowed), got {tau!r}")
    lag_arr = np.asarray(lags, np.float64)
    if lag_arr.ndim != 1 or lag_arr.size < 1 or not np.all(np.isfinite(lag_arr) & (lag_arr > 0)):
        raise ValueError(f"lags must be positive seconds, got {list(lags)}")
    if not min_sigma > 0:
        raise ValueError(f"min_sigma must be > 0, got {min_sigma}")
    sums = np.zeros(n_regimes)
    counts = np.zeros(n_regimes, dtype=np.int64)
    for i, seg in enumerate(segments):
        if not isinstance(seg, Sequence) or len(seg) != 4:
            raise ValueError(f"segments[{i}] must be a (t, errors, params, regime) tuple")
        t, eta = _check_segment(i, seg[:3])
        e_all = np.asarray(seg[1], np.float64)
        reg_all = np.asarray(seg[3])
        if reg_all.shape != (e_all.shape[0],):
            raise ValueError(f"segments[{i}]: regime must have shape ({e_all.shape[0]},)")
        ok = np.all(np.isfinite(e_all), axis=1)
        e, reg = e_all[ok], reg_all[ok].astype(np.int64)
        if reg.size and (reg.min() < 0 or reg.max() >= n_regimes):
            raise ValueError(f"segments[{i}]: regime indices must lie in [0, {n_regimes})")
        inl = np.einsum("ni,ni->n", eta, eta) < inlier_d2
        origin = np.flatnonzero(inl)
        for lag in lag_arr:
            j = np.searchsorted(t, t[origin] + lag, side="left")
            inside = j < t.shape[0]
            o, jj = origin[inside], j[inside]
            dt = t[jj] - t[o]
            keep = (dt < 2 * lag) & inl[jj]
            o, jj, dt = o[keep], jj[keep], dt[keep]
            term = 0.5 * np.einsum("ni,ni->n", e[o], e[jj]) * np.exp(dt / tau)
            np.add.at(sums, reg[o], term)
            np.add.at(counts, reg[o], 1)
    total = int(counts.sum())
    if total < MIN_INLIERS:
        raise ValueError(
            f"segments: only {total} pairs of inlier fixes at lags {list(lags)} s; "
            f"need at least {MIN_INLIERS}"
        )
    pooled = float(sums.sum()) / total
    var = np.where(counts >= MIN_INLIERS, sums / np.maximum(counts, 1), pooled)
    return np.sqrt(np.maximum(var, min_sigma**2))
