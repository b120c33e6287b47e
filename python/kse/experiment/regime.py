# SPDX-License-Identifier: Apache-2.0
"""The time-correlated fix-error part sized per recalibration regime (docs/filters.md, "The
correlated part per fix"; docs/experiment.md, "Regime rows"): its sizes on the held-out val
drives, their scale, and the per-fix sizes the filters of Table I's regime rows get."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from kse.experiment.config import ExperimentConfig
from kse.experiment.steps import KseNetModel, Query, log
from kse.experiment.table import track_config
from kse.io.atomic import write_json_atomic

__all__ = ["REGIME_SCALE_RATIO", "REGIME_SCALE_STEPS", "regime_sigmas"]


# the scales the per-regime correlated part is tried at (see _regime_error_sigma): RATIO**k for
# |k| <= STEPS, i.e. 0.33 to 2.99
REGIME_SCALE_RATIO = 1.2
REGIME_SCALE_STEPS = 6


def _walk(f: Any, start: int = 0) -> int:
    """Walk the exponent k of RATIO**k from ``start`` towards its lower neighbour (ties: the
    smaller scale) while the loss ``f(k)`` falls, inside [-STEPS, STEPS]; returns where it
    stops (a local minimum on the log grid; deterministic)."""
    moves = [d for d in (-1, 0, 1) if abs(start + d) <= REGIME_SCALE_STEPS]
    step = min(moves, key=lambda d: f(start + d))
    k = start + step
    while step and abs(k + step) <= REGIME_SCALE_STEPS and f(k + step) < f(k):
        k += step
    return k


def _walk_scale(loss: Any) -> tuple[int, list[dict[str, float]]]:
    """The k in [-STEPS, STEPS] of the lowest loss(RATIO**k) found by walking from k = 0 in the
    descending direction until the loss rises (_walk; typically 3-5 evaluations). Returns k and
    every evaluation, in scale order."""
    seen: dict[int, float] = {}

    def f(k: int) -> float:
        if k not in seen:
            seen[k] = float(loss(REGIME_SCALE_RATIO**k))
        return seen[k]

    _walk(f)
    fit = [{"scale": REGIME_SCALE_RATIO**j, "loss": seen[j]} for j in sorted(seen)]
    return min(seen, key=lambda j: (seen[j], j)), fit


def _filtered_loss(
    key: str, tc: Any, fit_q: list[Query], mixtures: Any, sigma: Any = None
) -> float:
    """Mean squared distance (points^2) of the filtered exact credibility of model ``key`` in
    filter tc on the drives fit_q from 68.3 / 95.4 / 99.7 %; ``sigma(q)``: run_track's per-fix
    error_sigma for drive q (None: the share model of tc, or white errors)."""
    import kse
    from kse.eval.metrics import CREDIBILITY_LEVELS, track_metrics

    cells = []
    for q in fit_q:
        assert q.tr.fix_xy is not None
        res = kse.run_track(
            q.tr.t, q.tr.fix_xy, mixtures(q, key), tc, ground_truth=q.tr.gt_xy,
            error_sigma=None if sigma is None else sigma(q),
        )  # fmt: skip
        cells.append(track_metrics(res)["credibility_exact"])
    return float(np.mean((np.array(cells) - 100 * np.array(CREDIBILITY_LEVELS)) ** 2))


def _regime_loss(
    scale: float,
    key: str,
    base: np.ndarray,
    regimes: dict[str, np.ndarray],
    tc: Any,
    fit_q: list[Query],
    mixtures: Any,
) -> float:
    """_filtered_loss of model ``key`` with the per-regime sizes scale * base."""
    return _filtered_loss(key, tc, fit_q, mixtures, lambda q: (scale * base)[regimes[q.tr.name]])


def _own_filter(net: KseNetModel, c: dict[str, Any], cfg: ExperimentConfig, model: str) -> Any:
    """The TrackConfig the per-regime scale is fitted and the error model chosen with: the
    model's own recommended filter (the GSF with the mixture chi2 gate at 1 % for a mixture, the
    SPF with chi2 at 1 % for K = 1) with fix-error model ``model`` ("regime" | "correlated")."""
    spec = {"filter": "gsf", "gating": "mixture_chi2", "level": 0.01}
    if net.k == 1:
        spec = {"filter": "spf", "gating": "chi2", "level": 0.01}
    return track_config({**spec, "mixture": net.key, "error_model": model}, cfg, {net.key: c})


def _vertex(lower: float, mid: float, upper: float) -> float:
    """The offset in (-1/2, 1/2) of the minimum of the parabola through (-1, lower), (0, mid),
    (1, upper) when mid is the lowest of the three (0 otherwise): successive parabolic
    interpolation's step (Brent, "Algorithms for Minimization without Derivatives", 1973,
    ch. 5)."""
    curv = lower - 2.0 * mid + upper
    if not (mid <= lower and mid <= upper and curv > 0):
        return 0.0
    return 0.5 * (lower - upper) / curv


def _refine_per_regime(
    loss: Any, k0: int, active: np.ndarray
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """From the one scale RATIO**k0 (_walk_scale), a scale per regime: two sweeps of a walk of
    each active regime's own k on the grid (the others held; _walk_scale's rule), then each
    regime's parabolic vertex between its grid neighbours (_vertex), kept when it does not
    raise the loss. ``loss(x)`` takes the exponents (n_regimes,) of RATIO; the regimes that no
    val fix falls in (not ``active``) keep k0. Returns the exponents and every evaluation
    ({"scales", "loss"}, in order), deterministic."""
    seen: dict[tuple[float, ...], float] = {}
    order: list[tuple[float, ...]] = []

    def f(x: np.ndarray) -> float:
        key = tuple(round(float(v), 9) for v in x)
        if key not in seen:
            seen[key] = float(loss(np.asarray(key)))
            order.append(key)
        return seen[key]

    def along(x: np.ndarray, r: int, k: int) -> np.ndarray:
        y = x.copy()
        y[r] = k
        return y

    x = np.full(len(active), float(k0))
    for _ in range(2):
        before = x.copy()
        for r in map(int, np.flatnonzero(active)):
            x = along(x, r, _walk(lambda k, x=x, r=r: f(along(x, r, k)), int(x[r])))
        if np.array_equal(x, before):
            break
    v = x.copy()
    for r in map(int, np.flatnonzero(active)):
        e = np.eye(len(x))[r]
        if abs(x[r]) < REGIME_SCALE_STEPS:  # both grid neighbours exist
            v[r] = x[r] + _vertex(f(x - e), f(x), f(x + e))
    if f(v) <= f(x):
        x = v
    x = np.array([round(float(k), 9) for k in x])  # the exponents the loss was evaluated at
    fit = [{"scales": [REGIME_SCALE_RATIO**k for k in key], "loss": seen[key]} for key in order]
    return x, fit


def _fit_regime(
    net: KseNetModel,
    c: dict[str, Any],
    fit_q: list[Query],
    mixtures: Any,
    cfg: ExperimentConfig,
) -> None:
    """The per-regime sizes of model net (see _regime_error_sigma) into c."""
    from kse.track.error_correlation import estimate_regime_sigma

    rc = net.recalibration()  # None: one regime
    tau = float("inf") if c.get("tau") is None else float(c["tau"])
    regimes = {q.tr.name: net.regimes(q) for q in fit_q}
    segs = [(q.tr.t, q.err, mixtures(q, net.key), regimes[q.tr.name]) for q in fit_q]
    base = estimate_regime_sigma(segs, tau, 1 if rc is None else rc.n_regimes)
    tc = _own_filter(net, c, cfg, "regime")
    loss = functools.partial(_regime_loss, key=net.key, base=base, regimes=regimes, tc=tc,
                             fit_q=fit_q, mixtures=mixtures)  # fmt: skip
    k_best, fit = _walk_scale(loss)
    best = REGIME_SCALE_RATIO**k_best
    counts = np.bincount(np.concatenate(list(regimes.values())), minlength=len(base))
    x, refine = _refine_per_regime(
        lambda xs: loss(REGIME_SCALE_RATIO ** np.asarray(xs)), k_best, counts > 0
    )
    scales = REGIME_SCALE_RATIO**x
    c.update(
        regime_sigma=[float(v) for v in scales * base],
        regime_scale=best,
        regime_fit=fit,
        regime_base=[float(v) for v in base],
        regime_scales=[float(v) for v in scales],
        regime_refine=refine,
    )
    log(
        f"fix-error correlation per regime ({net.key}): sigma "
        f"{', '.join(f'{v:.2f}' for v in scales * base)} m (scales "
        f"{', '.join(f'{v:.3g}' for v in scales)} of the autocovariance's, fitted on "
        f"{len(fit_q)} held-out drives)"
    )


def _choose_error_model(
    net: KseNetModel,
    c: dict[str, Any],
    fit_q: list[Query],
    mixtures: Any,
    cfg: ExperimentConfig,
) -> None:
    """Which fix-error model the recommended configuration uses with model net, chosen on the
    same held-out drives as the sizes: the share model (``"correlated"``) or the per-regime one
    (``"regime"``), whichever puts the filtered exact credibility of the model's own filter
    (_own_filter) nearer 68.3 / 95.4 / 99.7 % (_filtered_loss; a tie keeps the share model, the
    simpler one). Adds share_loss, regime_loss and error_model to c."""
    share_loss = _filtered_loss(net.key, _own_filter(net, c, cfg, "correlated"), fit_q, mixtures)
    regime_loss = min(f["loss"] for f in c["regime_fit"] + c.get("regime_refine", []))
    choice = "regime" if regime_loss < share_loss else "correlated"
    c.update(share_loss=share_loss, regime_loss=regime_loss, error_model=choice)
    log(
        f"fix-error model ({net.key}): {choice} (filtered-credibility loss on {len(fit_q)} "
        f"held-out drives: share {share_loss:.1f}, per regime {regime_loss:.1f} points^2)"
    )


def _regime_error_sigma(
    nets: list[KseNetModel],
    fit_q: list[Query],
    mixtures: Any,
    corr: dict[str, dict[str, Any]],
    cfg: ExperimentConfig,
    out: Path,
) -> None:
    """The time-correlated fix-error part per recalibration regime (docs/filters.md, "The
    correlated part per fix"), for every KSE-Net model with a recalibration, on the held-out
    val drives (never the evaluation drives): sigma_r from the errors' autocovariance
    (kse.track.error_correlation.estimate_regime_sigma, with the model's tau), times one scale
    RATIO**k (_walk_scale), the one whose filtered exact credibility on the same drives (the
    model's own filter, _own_filter) is nearest 68.3 / 95.4 / 99.7 % in the least-squares sense
    (a local minimum on the grid, walking from 1); then the error model of the recommended row
    (_choose_error_model). Adds regime_sigma (the scaled sizes), regime_scale, regime_fit,
    share_loss, regime_loss and error_model to corr[key]; written with it to
    error_correlation.json (and beside each model). Resumed when the file has them."""
    changed = False
    for net in nets:
        c = corr.get(net.key)
        if c is None:
            continue
        if "regime_sigma" not in c:
            _fit_regime(net, c, fit_q, mixtures, cfg)
            changed = True
        if "error_model" not in c:
            _choose_error_model(net, c, fit_q, mixtures, cfg)
            changed = True
    if changed:
        write_json_atomic(out / "error_correlation.json", corr)
        for net in nets:
            write_json_atomic(net.dir / "error_correlation.json", corr[net.key])


def regime_sigmas(
    nets: list[KseNetModel],
    fit_q: list[Query],
    mixtures: Any,
    corr: dict[str, dict[str, Any]],
    cfg: ExperimentConfig,
    out: Path,
) -> Any:
    """_regime_error_sigma on fit_q, then ``sigmas(q, key)``: model key's per-fix sizes for
    query q (its regimes computed once per query and model)."""
    _regime_error_sigma(nets, fit_q, mixtures, corr, cfg, out)
    by_key = {n.key: n for n in nets}
    cache: dict[tuple[str, str], np.ndarray] = {}

    def sigmas(q: Query, key: str) -> np.ndarray:
        if (q.tr.name, key) not in cache:
            cache[(q.tr.name, key)] = by_key[key].regimes(q)
        return np.asarray(corr[key]["regime_sigma"])[cache[(q.tr.name, key)]]

    return sigmas
