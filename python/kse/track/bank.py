# SPDX-License-Identifier: Apache-2.0
"""A bank of filters over the fixes' noise scale (multiple-model adaptive estimation, MMAE;
Magill, IEEE TAC 1965): M Trackers run side by side on the same fixes, member m with every fix's
noise mixture scaled by s_m (covariances by s_m^2), and their weights follow each member's
predictive likelihood of the fixes. The output at a step is the weighted mixture of the members'
estimates. Unlike the online scale of ``TrackConfig.noise_scale_window``, no member's scale ever
changes, so a member's prediction stays consistent with its own scale: the feedback loop of one
filter whose scale grows in a turn, lags the turn and reads its own lag as fix noise cannot
form (docs/filters.md, "Scale bank").

    res = kse.track.bank.run_track_bank(t, fixes, mixtures, kse.TrackConfig(), ground_truth=gt)
    res.states, res.covs, res.weights, res.noise_scale, res.d_err, res.credibility_exact

The members are kse.Tracker objects (the C++ runner, with its gate, start and restarts each);
this module only weighs and mixes them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import logsumexp

from kse._core import (
    FilterKind,
    Gaussian2,
    Gmm2,
    TrackConfig,
    Tracker,
    TrackerRow,
    car_to_inertial_batch,
    covs_from_params_batch,
    hpd_level,
    position_nees_batch,
    probability_level,
    wrap_angle,
)
from kse.eval.metrics import CREDIBILITY_LEVELS
from kse.track.configure import RECOMMENDED

#: Members of the default bank: 9 scales, a factor sqrt(2) apart, from the config's
#: noise_scale_min to its noise_scale_max (0.25 ... 4 by default; 1 is one of them).
DEFAULT_MEMBERS = 9
#: Per fix, the probability that the scale moves to another member (a uniform jump; the weights
#: are mixed towards uniform by it, so a member can regain weight after a long run of fixes).
DEFAULT_SWITCH = 0.02
#: Share of fixes taken as outliers spread uniformly over a disc of 1 km radius (as the online
#: scale's likelihood, docs/filters.md "Noise scale"): a wrong fix hundreds of metres off then
#: weighs no member down.
DEFAULT_OUTLIER = 0.01
OUTLIER_RADIUS = 1000.0
#: The evaluation's position mixture (the exact HPD level, whose cost grows with the number of
#: components) leaves out components lighter than this times the heaviest: the level moves by
#: at most about the mass left out (< 54 x 1e-6 for 9 members of 6 components).
EVAL_PRUNE = 1e-6
#: Prior on the scale: log-normal about 1 with this sigma of ln s (as the online scale's).
DEFAULT_PRIOR_TAU = math.log(2.0)


@dataclass
class BankResult:
    """run_track_bank's output: N steps, M members.

    states (N, 5), covs (N, 5, 5): the members' mixture moment-matched where a member is
    initialised, elsewhere the heaviest member's row (run_track's: before the start, its
    state); initialized, has_fix, rejected (N,) bool: rejected = the fix was rejected by the
    members that hold more than half of the weight; rejected_weight (N,) that weight;
    weights (N, M): the members' weights after the step; scales (M,); noise_scale (N,): exp of
    the weights' mean of ln s (the scale in force); restarts, restarts_consistent, offered (N,)
    bool: the heaviest member restarted there (after a lost track; from consistent rejected
    fixes), or was offered the fix (not one its start took: run_track's n_fixes);
    member_states (M, N, 5) the members' own estimates. With ground truth:
    error, level, level_exact (N,; NaN where not initialised), d_err, credibility,
    credibility_exact (3,) and anees over the steps from the first initialised one on, and
    fix_error (as run_track's).
    """

    t: np.ndarray
    fixes: np.ndarray
    states: np.ndarray
    covs: np.ndarray
    initialized: np.ndarray
    has_fix: np.ndarray
    rejected: np.ndarray
    rejected_weight: np.ndarray
    weights: np.ndarray
    scales: np.ndarray
    noise_scale: np.ndarray
    restarts: np.ndarray
    restarts_consistent: np.ndarray
    offered: np.ndarray
    member_states: np.ndarray
    error: np.ndarray | None = None
    level: np.ndarray | None = None
    level_exact: np.ndarray | None = None
    d_err: float | None = None
    credibility: np.ndarray | None = None
    credibility_exact: np.ndarray | None = None
    anees: float | None = None
    fix_error: float | None = None

    @property
    def n_fixes(self) -> int:
        """Fixes offered to the filter (the heaviest member's; those its start took are not)."""
        return int(self.offered.sum())

    @property
    def n_rejected(self) -> int:
        return int(self.rejected.sum())

    @property
    def n_r(self) -> float:
        """Share of the offered fixes that were rejected (Table I's n_r)."""
        return self.n_rejected / self.n_fixes if self.n_fixes else 0.0

    @property
    def n_restarts(self) -> int:
        return int(self.restarts.sum())

    @property
    def n_consistent_restarts(self) -> int:
        return int(self.restarts_consistent.sum())

    @property
    def longest_rejected_run(self) -> int:
        """The longest run of consecutive rejected fixes (steps without a fix skipped)."""
        best = run = 0
        for r in self.rejected[self.has_fix]:
            run = run + 1 if r else 0
            best = max(best, run)
        return best

    @property
    def track_to_fixes(self) -> float:
        """Median distance of the estimate from the fix, over the initialised steps with one
        (as TrackResult.track_to_fixes; the guard, kse.track.guard)."""
        ok = self.initialized & self.has_fix
        d = np.linalg.norm(self.states[ok, :2] - self.fixes[ok], axis=1)
        return float(np.median(d)) if len(d) else math.nan

    @property
    def fix_to_fix(self) -> float:
        """Median distance of a fix from the time interpolation of its neighbouring fixes."""
        t, z = self.t[self.has_fix], self.fixes[self.has_fix]
        if len(t) < 3:
            return math.nan
        w = (t[1:-1] - t[:-2]) / (t[2:] - t[:-2])
        return float(np.median(np.linalg.norm(z[1:-1] - z[:-2] - w[:, None] * (z[2:] - z[:-2]),
                                              axis=1)))  # fmt: skip


def bank_scales(config: TrackConfig, members: int = DEFAULT_MEMBERS) -> np.ndarray:
    """The default bank: `members` scales spaced evenly in ln s from config.noise_scale_min to
    config.noise_scale_max."""
    if members < 1:
        raise ValueError(f"members: must be >= 1, got {members}")
    if members == 1:
        return np.array([1.0])
    lo, hi = math.log(config.noise_scale_min), math.log(config.noise_scale_max)
    return np.exp(np.linspace(lo, hi, members))


def _check(
    t: np.ndarray, fixes: np.ndarray, mixtures: np.ndarray, config: TrackConfig,
    scales: np.ndarray, switch: float, outlier: float, prior_tau: float,
) -> None:  # fmt: skip
    n = len(t)
    if t.ndim != 1 or n == 0:
        raise ValueError(f"t: must be a non-empty 1-D array, got shape {t.shape}")
    if fixes.shape != (n, 2):
        raise ValueError(f"fixes: must have shape (N, 2) with N = {n}, got {fixes.shape}")
    if mixtures.ndim != 3 or mixtures.shape[0] != n or mixtures.shape[2] != 4:
        raise ValueError(f"mixtures: must have shape (N, K, 4) with N = {n}, got {mixtures.shape}")
    if scales.ndim != 1 or len(scales) == 0 or not np.all(np.isfinite(scales) & (scales > 0)):
        raise ValueError("scales: must be a non-empty 1-D array of finite values > 0")
    if np.any(np.diff(scales) <= 0):
        raise ValueError("scales: must be strictly increasing")
    if not 0.0 <= switch < 1.0:
        raise ValueError(f"switch: must be in [0, 1), got {switch}")
    if not 0.0 <= outlier < 1.0:
        raise ValueError(f"outlier: must be in [0, 1), got {outlier}")
    if not (prior_tau > 0 and math.isfinite(prior_tau)):
        raise ValueError(f"prior_tau: must be finite and > 0, got {prior_tau}")
    if config.noise_scale_window != 0:
        raise ValueError("config.noise_scale_window: must be 0 in a scale bank (the bank is the "
                         "scale's estimate; the members' scales are fixed)")  # fmt: skip
    if config.error_share != 0.0:
        raise ValueError("config.error_share: must be 0 in a scale bank (a member's predicted "
                         "fix would need its correlated error state)")  # fmt: skip


def fix_log_likelihood(
    row: TrackerRow, fix: np.ndarray, weights: np.ndarray, car_covs: np.ndarray, scale: float,
    outlier: float,
) -> float:  # fmt: skip
    """log p(fix | a member's prediction) for the member's predicted row (Tracker.predict, with
    position_mixture): sum_j sum_k a_j w_k N(fix; mu_j, P_j + scale^2 R_k), w_k the fix's
    component weights (K,) and R_k its component covariances car_covs (K, 2, 2, car frame)
    turned into the inertial frame by the predicted heading, mixed with the uniform outlier
    density; NaN where the member has no prediction yet."""
    if not np.all(np.isfinite(row.state)):
        return math.nan
    a = np.asarray(row.mixture_weights)
    mu = np.asarray(row.mixture_means).reshape(-1, 2)
    p = np.asarray(row.mixture_covs).reshape(-1, 2, 2)
    r = car_to_inertial_batch(car_covs, np.full(len(car_covs), row.state[2])) * scale**2
    s = p[:, None] + r[None]  # (J, K, 2, 2)
    d = fix[None, None] - mu[:, None]
    q = np.einsum("jki,jkil,jkl->jk", d, np.linalg.inv(s), d)
    lp = -0.5 * q - 0.5 * np.log(np.linalg.det(s)) - math.log(2 * math.pi)
    lp += np.log(a)[:, None] + np.log(weights)[None]
    inlier = float(logsumexp(lp))
    if outlier == 0.0:
        return inlier
    u = -math.log(math.pi * OUTLIER_RADIUS**2)
    return float(np.logaddexp(math.log1p(-outlier) + inlier, math.log(outlier) + u))


def _run_members(
    t: np.ndarray, fixes: np.ndarray, mixtures: np.ndarray, config: TrackConfig,
    scales: np.ndarray, switch: float, outlier: float, prior_tau: float,
) -> tuple[list[dict[int, TrackerRow]], np.ndarray]:  # fmt: skip
    """Every member's final rows by step index, and the weights (N, M) after each step."""
    trackers = [Tracker(config, position_mixture=True) for _ in scales]
    m = len(scales)
    logw = -(np.log(scales) ** 2) / (2 * prior_tau**2)
    logw -= logsumexp(logw)
    weights = np.empty((len(t), m))
    rows: list[dict[int, TrackerRow]] = [{} for _ in scales]
    for i, ti in enumerate(t):
        has = bool(np.all(np.isfinite(fixes[i])))
        if has and m > 1:
            car = covs_from_params_batch(mixtures[i][None])[0]  # (K, 2, 2), once for all members
            pred = [tr.predict(float(ti)) for tr in trackers]
            ll = np.array([fix_log_likelihood(p, fixes[i], mixtures[i, :, 0], car, s, outlier)
                           for p, s in zip(pred, scales, strict=True)])  # fmt: skip
            if np.all(np.isfinite(ll)):  # every member predicts (not while a start is pending)
                logw = logw + ll
                logw -= logsumexp(logw)
                logw = np.log((1.0 - switch) * np.exp(logw) + switch / m)
        for tr, s, out in zip(trackers, scales, rows, strict=True):
            mix = mixtures[i].copy()
            mix[:, 1:3] *= s
            tr.step(float(ti), fixes[i] if has else None, mix if has else None)
            out.update((r.index, r) for r in tr.pop_final())
        weights[i] = np.exp(logw)
    for tr, out in zip(trackers, rows, strict=True):
        tr.finish()
        out.update((r.index, r) for r in tr.pop_final())
    return rows, weights


def _mix_step(members: list[TrackerRow], w: np.ndarray) -> tuple[np.ndarray, np.ndarray, Gmm2]:
    """The members' rows (all initialised) with weights w (sum 1) as one estimate: mean and
    covariance of the mixture (the heading averaged as offsets from the heaviest member's,
    wrapped), and the position mixture of every member's components (those below EVAL_PRUNE
    times the heaviest left out)."""
    ref = members[int(np.argmax(w))].state
    d = np.array([r.state - ref for r in members])
    d[:, 2] = [wrap_angle(a) for a in d[:, 2]]
    mean_d = w @ d
    c = d - mean_d
    cov = np.einsum("m,mij->ij", w, np.array([r.cov for r in members])) + (w[:, None] * c).T @ c
    state = ref + mean_d
    state[2] = wrap_angle(state[2])
    a = np.concatenate(
        [wm * np.asarray(r.mixture_weights) for wm, r in zip(w, members, strict=True)]
    )
    keep = a >= EVAL_PRUNE * a.max()
    gmm = Gmm2(
        weights=a[keep] / a[keep].sum(),
        means=np.concatenate([np.asarray(r.mixture_means).reshape(-1, 2) for r in members])[keep],
        covs=np.concatenate([np.asarray(r.mixture_covs).reshape(-1, 2, 2) for r in members])[keep],
    )
    return state, 0.5 * (cov + cov.T), gmm


def run_track_bank(
    t: Any,
    fixes: Any,
    mixtures: Any,
    config: TrackConfig | None = None,
    *,
    scales: Sequence[float] | np.ndarray | None = None,
    ground_truth: Any = None,
    switch: float = DEFAULT_SWITCH,
    outlier: float = DEFAULT_OUTLIER,
    prior_tau: float = DEFAULT_PRIOR_TAU,
    levels: bool = True,
) -> BankResult:
    """Filter a traversal with a bank of Trackers over the fixes' noise scale (module doc):
    t (N,), fixes (N, 2) (NaN: no fix), mixtures (N, K, 4) in the car frame as run_track's;
    config: the members' TrackConfig (noise_scale_window and error_share 0; default the
    recommended GSF with the mixture chi2 gate at 1 %, without the correlated state); scales (M,)
    increasing (default bank_scales(config)); ground_truth (N, 2) for the evaluation (levels:
    also the paper's and the exact HPD level of every step, the slow part; without, d_err and
    ANEES only). The
    weights start from the log-normal prior (prior_tau) and after each fix are
    w_m <- (1 - switch) w_m p_m(fix) / sum_n w_n p_n(fix) + switch / M, p_m from
    fix_log_likelihood. Raises ValueError naming the argument."""
    if config is None:  # the recommended filter and gate (kse.track.configure.RECOMMENDED)
        config = TrackConfig(filter=RECOMMENDED["filter"], gating=RECOMMENDED["gating"],
                             reject_level=RECOMMENDED["level"])  # fmt: skip
    t = np.asarray(t, np.float64)
    fixes = np.asarray(fixes, np.float64)
    mixtures = np.asarray(mixtures, np.float64)
    if mixtures.ndim == 2:
        mixtures = mixtures[:, None, :]
    sc = bank_scales(config) if scales is None else np.asarray(scales, np.float64)
    _check(t, fixes, mixtures, config, sc, switch, outlier, prior_tau)
    gt = None if ground_truth is None else np.asarray(ground_truth, np.float64)
    if gt is not None and (gt.shape != fixes.shape or not np.all(np.isfinite(gt))):
        raise ValueError(f"ground_truth: must be finite with shape {fixes.shape}")
    rows, weights = _run_members(t, fixes, mixtures, config, sc, switch, outlier, prior_tau)
    return _assemble(t, fixes, sc, rows, weights, gt, config.filter == FilterKind.spf, levels)


def _levels(
    gmm: Gmm2, state: np.ndarray, cov: np.ndarray, truth: np.ndarray, spf: bool
) -> tuple[float, float]:
    """(paper's level, exact HPD level) of the truth, as kse::evaluate_step takes them: under
    the position mixture, or under the one Gaussian of a lone SPF member (a GSF's row bridged
    back over the steps before its start is scored as a mixture here, as one Gaussian there: the
    paper's level of such a row may differ, the exact level does not)."""
    if spf and gmm.size == 1:
        g = Gaussian2(mean=state[:2], cov=cov[:2, :2])
        lv = float(probability_level(g, truth))
        return lv, lv
    return float(probability_level(gmm, truth)), float(hpd_level(gmm, truth))


def _assemble(
    t: np.ndarray, fixes: np.ndarray, sc: np.ndarray, rows: list[dict[int, TrackerRow]],
    weights: np.ndarray, gt: np.ndarray | None, spf: bool, levels: bool,
) -> BankResult:  # fmt: skip
    """The members' rows step by step as one BankResult (the estimate: _mix_step over the
    members initialised at the step, their weights renormalised)."""
    n = len(t)
    states = np.full((n, 5), np.nan)
    covs = np.full((n, 5, 5), np.nan)
    init = np.zeros(n, bool)
    rej_w = np.zeros(n)
    restarts, consistent, offered = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    err, lev, lev_x = (np.full(n, np.nan) for _ in range(3))
    for i in range(n):
        step = [r[i] for r in rows]
        ok = np.array([r.initialized and bool(np.all(np.isfinite(r.state))) for r in step])
        rej_w[i] = float(weights[i] @ np.array([r.rejected for r in step], float))
        k = int(np.argmax(weights[i]))
        top = step[k]
        restarts[i], consistent[i] = top.restarted, top.restarted_consistent
        before = rows[k][i - 1].counters.n_fixes if i > 0 else 0
        offered[i] = top.counters.n_fixes > before
        w = weights[i] * ok
        if not ok.any() or w.sum() <= 0:  # as run_track: the heaviest member's row (its start)
            states[i], covs[i] = top.state, top.cov
            continue
        init[i] = True
        states[i], covs[i], gmm = _mix_step(
            [r for r, o in zip(step, ok, strict=True) if o], w[ok] / w.sum()
        )
        if gt is not None:
            err[i] = float(np.linalg.norm(gt[i] - states[i, :2]))
            if levels:
                lev[i], lev_x[i] = _levels(gmm, states[i], covs[i], gt[i], spf)
    has = np.all(np.isfinite(fixes), axis=1)
    res = BankResult(
        t=t, fixes=fixes, states=states, covs=covs, initialized=init, has_fix=has,
        rejected=rej_w > 0.5, rejected_weight=rej_w, weights=weights, scales=sc,
        noise_scale=np.exp(weights @ np.log(sc)), restarts=restarts,
        restarts_consistent=consistent, offered=offered,
        member_states=np.array([[r[i].state for i in range(n)] for r in rows]),
    )  # fmt: skip
    if gt is not None:
        res.fix_error = (
            float(np.linalg.norm(gt[has] - fixes[has], axis=1).mean()) if has.any() else None
        )
        if init.any():
            _summarise(res, gt, err, lev, lev_x, levels)
    return res


def _summarise(
    res: BankResult, gt: np.ndarray, err: np.ndarray, lev: np.ndarray, lev_x: np.ndarray,
    levels: bool,
) -> None:  # fmt: skip
    """d_err, ANEES and (with levels) credibility and credibility_exact over the steps from the
    first initialised one on, with run_track's convention (kse::evaluate_track): a step after
    the start without an estimate counts with error, level and NEES 0."""
    start = int(np.argmax(res.initialized))
    ok = res.initialized
    nees = np.zeros(len(err))
    nees[ok] = position_nees_batch(gt[ok] - res.states[ok, :2], res.covs[ok, :2, :2])
    res.error = err
    res.d_err = float(np.nan_to_num(err[start:], nan=0.0).mean())
    res.anees = float(nees[start:].mean())
    if not levels:
        return
    res.level, res.level_exact = lev, lev_x
    lp, lx = (np.nan_to_num(a[start:], nan=0.0) for a in (lev, lev_x))
    lv = np.asarray(CREDIBILITY_LEVELS)
    res.credibility = (lp[:, None] <= lv[None]).mean(axis=0)
    res.credibility_exact = (lx[:, None] <= lv[None]).mean(axis=0)
