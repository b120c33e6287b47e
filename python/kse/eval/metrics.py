# SPDX-License-Identifier: Apache-2.0
"""The evaluation metrics, one home each (docs/experiment.md, docs/consistency.md).

* ``CREDIBILITY_LEVELS``: the 68.3 / 95.4 / 99.7 % levels of Table I and Fig. 3;
* ``coverage``: the fraction of d^2 values inside each level's chi2_2 region (Fig. 3, the
  measurement-level credibility), with ``chi2_2_ppf``;
* ``nees`` (full state) and ``nees_position`` (position block, singular P handled; the C++
  kse::position_nees of kse.evaluate_track),
  ``windowed_mean_nees`` and ``nees_band`` (filter consistency over a drive);
* ``coverage_standard_error``: how precise one drive's coverage is, given that neighbouring
  fixes share their errors (effective sample size and a moving-block bootstrap);
* ``track_metrics``: Table I's cells of one filter run (kse.run_track with ground truth):
  d_err (mean position error, m), Cov-credibility and exact credibility (% of steps inside each
  level's region), ANEES and n_r (% of fixes rejected by the gate), as the C++ runner measures
  them (kse/filter_runner.h).

kse.eval.measurement, kse.track.consistency and kse.track.filters re-export the names they have
always offered.
This module imports numpy only (scipy on first use of nees_band, kse._core on first use of
nees_position).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "CREDIBILITY_LEVELS",
    "chi2_2_ppf",
    "coverage",
    "coverage_standard_error",
    "nees",
    "nees_band",
    "nees_position",
    "track_metrics",
    "windowed_mean_nees",
]

_F64 = npt.NDArray[np.float64]

#: The credibility levels of Table I (columns of ``TrackResult.inside``) and Fig. 3.
CREDIBILITY_LEVELS: tuple[float, float, float] = (0.683, 0.954, 0.997)


def chi2_2_ppf(p: np.ndarray | float) -> np.ndarray:
    """chi2 quantile with 2 degrees of freedom, -2 ln(1 - p) (closed form)."""
    return -2.0 * np.log1p(-np.asarray(p, dtype=np.float64))


def coverage(d2: np.ndarray, levels: Sequence[float] = CREDIBILITY_LEVELS) -> np.ndarray:
    """Fraction of d^2 values inside the chi2_2 region of each level."""
    d2 = np.asarray(d2)
    return np.array([np.mean(d2 <= chi2_2_ppf(p)) for p in levels])


def coverage_standard_error(
    inside: npt.ArrayLike, block: int = 150, resamples: int = 2000, seed: int = 0
) -> dict[str, float]:
    """The coverage of a drive's inside/outside indicator (N,) in time order, and how precise
    it is when neighbouring fixes are correlated: ``n_eff = N / (1 + 2 sum_k rho_k)`` with the
    indicator's autocorrelation summed up to its first lag below 0.05 [bartlett1946], the
    standard error ``sqrt(c (1 - c) / n_eff)`` from it, and the standard error of a moving-block
    bootstrap with ``block``-long blocks [kunsch1989] (seeded). Returns ``coverage``, ``n_eff``,
    ``se_acf``, ``se_block`` (fractions, not %)."""
    x = np.asarray(inside, np.float64).ravel()
    if x.size < 2 or not np.all((x == 0) | (x == 1)):
        raise ValueError("inside must hold at least 2 values, each 0 or 1 (or booleans)")
    if block < 1 or resamples < 10:
        raise ValueError(f"block must be >= 1 and resamples >= 10, got {block}, {resamples}")
    n, c = x.size, float(x.mean())
    d = x - c
    denom = float(np.dot(d, d))
    total = 0.0
    for k in range(1, n - 1) if denom > 0 else ():
        rho = float(np.dot(d[:-k], d[k:])) / denom
        if rho < 0.05:
            break
        total += rho
    n_eff = n / (1.0 + 2.0 * total)
    b = min(block, n)
    rng = np.random.default_rng(seed)
    starts = rng.integers(0, n - b + 1, (resamples, max(1, n // b)))
    boot = x[(starts[..., None] + np.arange(b)).reshape(resamples, -1)].mean(axis=1)
    return {
        "coverage": c,
        "n_eff": n_eff,
        "se_acf": float(np.sqrt(c * (1 - c) / n_eff)),
        "se_block": float(boot.std()),
    }


def nees(
    states: npt.ArrayLike, covs: npt.ArrayLike, truth: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """Normalised estimation error squared per step, e^T P^-1 e with e = truth - state (theta
    wrapped), for states (N, 5), covs (N, 5, 5) and full truth states (N, 5)."""
    s = np.asarray(states, dtype=np.float64)
    p = np.asarray(covs, dtype=np.float64)
    x = np.asarray(truth, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 5:
        raise ValueError(f"states: must have shape (N, 5), got {s.shape}")
    if p.shape != (s.shape[0], 5, 5):
        raise ValueError(f"covs: must have shape ({s.shape[0]}, 5, 5), got {p.shape}")
    if x.shape != s.shape:
        raise ValueError(f"truth: must have shape {s.shape}, got {x.shape}")
    e = x - s
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.einsum("ni,ni->n", e, np.linalg.solve(p, e[..., None])[..., 0])


def as_covs2(covs: npt.ArrayLike, name: str, n: int | None = None) -> _F64:
    """The (N, 2, 2) position block of covs (N, d, d), d >= 2, as float64."""
    p = np.asarray(covs, dtype=np.float64)
    if p.ndim != 3 or p.shape[1] < 2 or p.shape[1] != p.shape[2] or (n is not None and len(p) != n):
        want = "(N, 2, 2)" if n is None else f"({n}, 2, 2)"
        raise ValueError(f"{name}: must have shape {want} (or (N, d, d), d >= 2), got {p.shape}")
    return p[:, :2, :2]


def eig2(p: _F64) -> tuple[_F64, _F64, _F64]:
    """Eigenvalues l1 >= l2 of the symmetrised 2x2 matrices p (N, 2, 2) in closed form, and the
    unit eigenvector angle of l1. l2 = det / l1 keeps its relative accuracy when l2 << l1."""
    a, c = p[:, 0, 0], p[:, 1, 1]
    b = 0.5 * (p[:, 0, 1] + p[:, 1, 0])
    m = 0.5 * (a + c)
    d = np.hypot(0.5 * (a - c), b)
    l1 = m + d
    with np.errstate(divide="ignore", invalid="ignore"):
        l2 = np.where(l1 > 0, (a * c - b * b) / np.where(l1 > 0, l1, 1.0), m - d)
    ang = 0.5 * np.arctan2(2.0 * b, a - c)
    return l1, l2, ang


def nees_position(errors: npt.ArrayLike, covs: npt.ArrayLike) -> _F64:
    """Position NEES e^T P^-1 e per step: errors (N, 2), covs (N, 2, 2) (or (N, d, d): the
    leading 2x2 block). A consistent filter gives chi2_2 values (mean 2).

    Rows with a non-finite error or covariance entry (no estimate) give NaN. Singular P never
    raises: an eigen-direction with eigenvalue <= 1e-12 * the largest (negative ones, i.e. P not
    positive semi-definite, included) counts as zero variance; the error component along it
    contributes 0 when below 1e-9 * the largest standard deviation (the error lies in the range
    of P: the pseudo-inverse NEES) and +inf otherwise (the filter claims zero variance where
    there is an error).

    One implementation: kse._core.position_nees_batch, the C++ kse::position_nees that
    kse.evaluate_track and the Tracker's rows use (for a positive-definite P it solves with an
    LDLT factorisation, so it may differ from an explicit inverse in the last bit)."""
    from kse import _core

    return np.asarray(_core.position_nees_batch(errors, covs), dtype=np.float64)


def windowed_mean_nees(nees: npt.ArrayLike, window: int) -> _F64:
    """Centred moving average of nees (N,) over ``window`` valid (non-NaN) steps.

    Invalid steps (NaN: no estimate) are skipped, so a window may span a gap; the value at valid
    step i is the mean of the W valid values centred on it (W // 2 before it, W - 1 - W // 2
    after). NaN at invalid steps and where a full window of W valid values does not fit (the
    first W // 2 and last W - 1 - W // 2 valid steps): the band of ``nees_band`` holds for means
    of exactly W values. A window containing +inf (see ``nees_position``) gives +inf."""
    x = np.asarray(nees, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"nees: must have shape (N,), got {x.shape}")
    w = check_window(window)
    out = np.full(x.shape, np.nan)
    idx = np.flatnonzero(~np.isnan(x))
    v = x[idx]
    if np.any(v < 0):
        raise ValueError("nees: must be >= 0 (or NaN for no estimate)")
    if v.size < w:
        return out
    inf = np.isinf(v)
    cs = np.concatenate([[0.0], np.cumsum(np.where(inf, 0.0, v))])
    ci = np.concatenate([[0], np.cumsum(inf)])
    before = w // 2
    j = np.arange(before, v.size - (w - 1 - before))  # centres with a full window
    lo, hi = j - before, j - before + w
    mean = (cs[hi] - cs[lo]) / w
    out[idx[j]] = np.where(ci[hi] - ci[lo] > 0, np.inf, mean)
    return out


def check_window(window: int) -> int:
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
        raise ValueError(f"window: must be a positive integer, got {window!r}")
    return int(window)


def nees_band(window: int, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` band (lo, hi) of the mean of ``window`` independent chi2_2 values:
    chi2_{2W} quantiles at (1 -+ prob) / 2, divided by W. Mean 2.

    Meaning: if the W steps' NEES values were independent chi2_2 draws (a consistent filter with
    independent errors), their mean would fall inside [lo, hi] with probability ``prob``.
    Consecutive steps of a filter are correlated (the estimate carries its errors from step to
    step), so the windowed NEES of a consistent filter wanders outside the band more often than
    1 - prob; the band is a yardstick for how far from 2 a mean of W values may fall by chance,
    not an exact test. A windowed NEES persistently above hi: the covariance is too small
    (overconfident); persistently below lo: too large (conservative)."""
    w = check_window(window)
    if not 0.0 < prob < 1.0:
        raise ValueError(f"prob: must lie in (0, 1), got {prob}")
    from scipy import stats

    lo, hi = stats.chi2.ppf([(1.0 - prob) / 2.0, (1.0 + prob) / 2.0], 2 * w) / w
    return float(lo), float(hi)


def track_metrics(res: Any) -> dict[str, Any]:
    """Table I's cells of one kse.run_track result computed with ground truth: d_err (m),
    credibility and exact credibility (% per CREDIBILITY_LEVELS, 0.1 % steps), ANEES, n_r (%)
    and the number of lost-track restarts."""
    assert res.d_err is not None and res.credibility is not None
    assert res.credibility_exact is not None and res.anees is not None
    return {
        "d_err": float(res.d_err),
        "credibility": [round(float(c) * 100, 1) for c in res.credibility],
        "credibility_exact": [round(float(c) * 100, 1) for c in res.credibility_exact],
        "anees": round(float(res.anees), 2),
        "n_r": round(float(res.n_r) * 100, 1),
        "n_restarts": int(res.n_restarts),
    }
