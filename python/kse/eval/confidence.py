# SPDX-License-Identifier: Apache-2.0
"""Is this fix right? Confidence scores of a fix against "the fix lies within tau metres".

The place-recognition literature scores its trust in a fix as one number and measures how well
that number separates right fixes from wrong ones: the area under the precision-recall curve
(AUC-PR, as average precision) of "fix within tau" and the recall at 100 % precision (R@100P)
[Zaffar, Nan & Kooij, "On the Estimation of Image-matching Uncertainty in Visual Place
Recognition", CVPR 2024]. KSE-Net predicts a whole 2-D error distribution, so its score for
"within tau" is the probability the predicted mixture puts there (``mass_within``). The
baselines (each function's docstring cites its formula): the mixture's -trace, n_kpm, the
verified inlier count and ratio, L2 (-d1), PA (-d1/d2), SUE and random. docs/confidence.md
describes the protocol; ``evaluate_confidence`` runs it, ``kse evaluate`` and the experiment's
confidence section call it.

A score is "higher = more confident the fix is right"; NaN scores rank last. Frames without a
fix (NaN ``fix_xy``) are left out: there is nothing to trust.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "DEFAULT_TAUS",
    "ECE_BINS",
    "SUE_K",
    "ConfidenceInputs",
    "ConfidenceResult",
    "average_precision",
    "choose_primary",
    "evaluate_confidence",
    "expected_calibration_error",
    "fit_sue_slope",
    "format_confidence_table",
    "inlier_ratio_score",
    "inlier_score",
    "l2_score",
    "mass_log_odds",
    "mass_within",
    "min_max_confidence",
    "mixture_trace",
    "nkpm_score",
    "pa_score",
    "plot_pr_curves",
    "precision_recall_curve",
    "recall_at_full_precision",
    "sue_variance",
]

DEFAULT_TAUS = (25.0, 5.0)  # metres: the field's 25 m, and 5 m for the simulated world
SUE_K = 10  # Zaffar et al.'s K
ECE_BINS = 10  # equal-width confidence bins on [0, 1]
RANDOM_SEED = 0  # not used for a score: random's AUC-PR and R@100P are their expectations

_F64 = npt.NDArray[np.float64]


# ----------------------------------------------------------------------------------------------
# precision-recall


def _scores_labels(scores: npt.ArrayLike, labels: npt.ArrayLike) -> tuple[_F64, np.ndarray]:
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels)
    if s.ndim != 1:
        raise ValueError(f"scores: must be 1-D, got shape {s.shape}")
    if y.shape != s.shape:
        raise ValueError(f"labels: must have the shape of scores {s.shape}, got {y.shape}")
    if y.dtype != bool:
        if not np.all(np.isin(y, (0, 1))):
            raise ValueError("labels: must be boolean (or 0 / 1)")
        y = y.astype(bool)
    if np.any(s == np.inf):
        raise ValueError("scores: must not be +inf (NaN or -inf: ranked last)")
    return np.where(np.isnan(s), -np.inf, s), y


def precision_recall_curve(scores: npt.ArrayLike, labels: npt.ArrayLike) -> tuple[_F64, _F64, _F64]:
    """(precision, recall, threshold) at every distinct score, highest threshold first: "fix
    right" predicted for score >= threshold. Tied scores are one threshold. ValueError for
    labels without a positive (recall is undefined)."""
    s, y = _scores_labels(scores, labels)
    if not y.any():
        raise ValueError("labels: must hold at least one positive (recall is undefined)")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]  # the end of each tie group
    tp = np.cumsum(y)[last].astype(np.float64)
    n = (last + 1).astype(np.float64)
    return tp / n, tp / tp[-1], s[last]


def average_precision(scores: npt.ArrayLike, labels: npt.ArrayLike) -> float:
    """AUC-PR as step-wise average precision, sum_n (R_n - R_{n-1}) P_n over the distinct
    thresholds (R_0 = 0), the definition of scikit-learn's ``average_precision_score`` and of
    Zaffar et al.'s AUC-PR; NaN when no label is positive."""
    s, y = _scores_labels(scores, labels)
    if not y.any():
        return math.nan
    p, r, _ = precision_recall_curve(s, y)
    return float(np.sum(np.diff(np.r_[0.0, r]) * p))


def recall_at_full_precision(scores: npt.ArrayLike, labels: npt.ArrayLike) -> float:
    """R@100P: the largest recall at a threshold whose precision is 1 (0 when the top-scored
    group holds a wrong fix) [Zaffar et al., CVPR 2024]; NaN when no label is positive."""
    s, y = _scores_labels(scores, labels)
    if not y.any():
        return math.nan
    p, r, _ = precision_recall_curve(s, y)
    full = p >= 1.0
    return float(r[full].max()) if full.any() else 0.0


# ----------------------------------------------------------------------------------------------
# KSE-Net: the predicted mixture


def _mixture(params: npt.ArrayLike) -> _F64:
    p = np.asarray(params, np.float64)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[2] != 4 or p.shape[1] < 1:
        raise ValueError(f"params: must have shape (N, K, 4) rows (w, sx, sy, rho), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("params: must be finite")
    if np.any(p[..., 0] < 0) or np.any(np.abs(p[..., 0].sum(axis=1) - 1.0) > 1e-6):
        raise ValueError("params: weights must be >= 0 and sum to 1 per mixture")
    if np.any(p[..., 1:3] <= 0):
        raise ValueError("params: sigma_x and sigma_y must be > 0")
    if np.any(np.abs(p[..., 3]) >= 1):
        raise ValueError("params: rho must lie in (-1, 1)")
    return p


def _graded_nodes(panels: int = 48, order: int = 16) -> tuple[_F64, _F64]:
    """Gauss-Legendre nodes and weights on [0, pi/2], ``order`` per panel, on panels graded
    geometrically towards 0: [0, pi/2^(panels+1)], ..., [pi/8, pi/4], [pi/4, pi/2]."""
    g, w = np.polynomial.legendre.leggauss(order)
    edges = np.r_[0.0, (np.pi / 2) * 2.0 ** -np.arange(panels, -1, -1, dtype=np.float64)]
    a, b = edges[:-1, None], edges[1:, None]
    return ((b - a) * (g + 1) / 2 + a).ravel(), ((b - a) * w / 2).ravel()


_NODES = _graded_nodes()


def _logsumexp_rows(a: _F64) -> _F64:
    """log(sum(exp(a), axis=1)) of a 2-D array, shifted by each row's maximum."""
    top = a.max(axis=1, keepdims=True)
    return top[:, 0] + np.log(np.sum(np.exp(a - top), axis=1))


def _component_mass(l1: _F64, l2: _F64, tau: float) -> tuple[_F64, _F64]:
    """(P, log(1 - P)) per component: P by the rule itself (accurate relative to P when P is
    small), log(1 - P) by log-sum-exp of the complement's integrand (accurate when it is)."""
    x, w = _NODES
    r2 = l1[:, None] * np.sin(x) ** 2 + l2[:, None] * np.cos(x) ** 2
    e = -(tau * tau) / (2 * r2)
    p = (2 / np.pi) * np.sum(w * -np.expm1(e), axis=1)
    return p, _logsumexp_rows(np.log((2 / np.pi) * w) + e)


def _masses(params: npt.ArrayLike, tau: float, chunk: int) -> tuple[_F64, _F64]:
    """(mass within tau (N,), log of the mass outside (N,)) of each mixture."""
    if not (isinstance(tau, int | float) and math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau: must be a finite number > 0 metres, got {tau!r}")
    p = _mixture(params)
    a, c = p[..., 1] ** 2, p[..., 2] ** 2
    b = p[..., 3] * p[..., 1] * p[..., 2]
    m, d = (a + c) / 2, np.hypot((a - c) / 2, b)
    l1 = (m + d).ravel()
    l2 = np.maximum(a * c - b * b, 0.0).ravel() / np.maximum(l1, 1e-300)  # det / l1: exact
    inside, log_out = np.empty(l1.shape), np.empty(l1.shape)
    for i in range(0, len(l1), chunk):
        sl = slice(i, i + chunk)
        inside[sl], log_out[sl] = _component_mass(l1[sl], l2[sl], float(tau))
    w = p[..., 0]
    with np.errstate(divide="ignore"):
        lw = np.log(w) + log_out.reshape(w.shape)
    log_tail = _logsumexp_rows(lw)
    return np.clip(np.sum(w * inside.reshape(w.shape), axis=1), 0.0, 1.0), log_tail


def mass_within(params: npt.ArrayLike, tau: float, chunk: int = 4096) -> _F64:
    """P(|e| <= tau) under each mixture (N, K, 4) of zero-mean components (docs/design.md): the
    predicted probability that the fix lies within ``tau`` metres of the true position.

    A component with covariance eigenvalues l1 >= l2 gives |e|^2 = l1 z1^2 + l2 z2^2 (z ~ N(0,
    1)), a generalised chi-square with no elementary CDF. In polar coordinates of the whitened
    error the radial integral is closed, leaving

        P = (2 / pi) * integral_0^{pi/2} [1 - exp(-tau^2 / (2 (l1 sin^2 x + l2 cos^2 x)))] dx,

    a smooth integrand whose features sit at x ~ sqrt(l2 / l1) and x ~ tau / sqrt(l1). It is
    integrated with 16-point Gauss-Legendre on 49 panels graded geometrically towards x = 0
    (784 fixed nodes, deterministic): against adaptive quadrature the error is below 1e-15
    absolute and 1e-11 relative for sigma ratios up to 1e8 and tau / sigma from 1e-5 to 1e5
    (tests/python/test_confidence.py also checks it against Monte Carlo). Isotropic components
    reduce to 1 - exp(-tau^2 / (2 sigma^2)), which the rule reproduces."""
    return _masses(params, tau, chunk)[0]


def mass_log_odds(params: npt.ArrayLike, tau: float, chunk: int = 4096) -> _F64:
    """log P - log(1 - P) of ``mass_within``: the same order as the mass, but without its
    saturation at 1.0 in float64 (a 0.5 m component's mass within 5 m is 1 - e^-50), which
    would tie the most confident fixes; 1 - P is integrated in the log domain (the same rule,
    on exp(-tau^2 / (2 rho^2)), by log-sum-exp). KSE-Net's AUC-PR ranks by it."""
    p, log_tail = _masses(params, tau, chunk)
    with np.errstate(divide="ignore"):
        return np.log(p) - log_tail


def mixture_trace(params: npt.ArrayLike) -> _F64:
    """The trace of each mixture's covariance, sum_k w_k (sigma_xk^2 + sigma_yk^2) (zero-mean
    components: the moment-matched covariance is sum_k w_k Sigma_k, eq. 9 of [wu2024]). Its
    negative is the "-trace" score, the usual scalar reading of a predicted covariance."""
    p = _mixture(params)
    return np.sum(p[..., 0] * (p[..., 1] ** 2 + p[..., 2] ** 2), axis=1)


# ----------------------------------------------------------------------------------------------
# retrieval baselines


def nkpm_score(n_kpm: npt.ArrayLike) -> _F64:
    """n_kpm: the number of keypoint matches of the fix's pair, the quantity [chen2023] maps to
    the fix's sigma (Table I's n_kpm baseline); more matches, more confidence."""
    return np.asarray(n_kpm, np.float64).reshape(-1)


def inlier_score(n_inliers: npt.ArrayLike) -> _F64:
    """The geometric-verification inlier count of the fix's pair, "SIFT-RANSAC inliers" of
    [Zaffar et al., CVPR 2024, Sec. 5] (kse match's USAC inliers); -1 (nothing verified) and
    NaN rank last."""
    a = np.asarray(n_inliers, np.float64).reshape(-1)
    return np.where(a >= 0, a, np.nan)


def inlier_ratio_score(ratio: npt.ArrayLike) -> _F64:
    """The inliers' share of the pair's raw matches (the inlier count normalised by the matches
    it was drawn from, so that it does not grow with the image's texture alone; the RANSAC
    inlier ratio of Fischler & Bolles, CACM 1981); NaN (no raw matches) ranks last."""
    return np.asarray(ratio, np.float64).reshape(-1)


def _distances(dist: npt.ArrayLike, need: int) -> _F64:
    d = np.asarray(dist, np.float64)
    if d.ndim != 2 or d.shape[1] < need:
        raise ValueError(f"dist: must have shape (N, n >= {need}), got {d.shape}")
    if np.any(d[np.isfinite(d)] < 0) or np.any(np.isinf(d)):
        raise ValueError("dist: descriptor distances must be >= 0 (NaN: no candidate)")
    return d


def l2_score(dist: npt.ArrayLike) -> _F64:
    """L2 score -d1: minus the descriptor distance of the top-1 retrieved reference [Zaffar et
    al., CVPR 2024, Sec. 3, "L2"]. ``dist`` (N, n): ascending distances of the top-n."""
    return -_distances(dist, 1)[:, 0]


def pa_score(dist: npt.ArrayLike) -> _F64:
    """PA score -d1/d2: minus the ratio of the two best descriptor distances, Lowe's ratio
    test at the image level [Zaffar et al., CVPR 2024, Sec. 3, "PA-score"]; d2 = 0 (two equal
    best) gives -1, the least distinctive."""
    d = _distances(dist, 2)
    d1, d2 = d[:, 0], d[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(d2 > 0, d1 / np.where(d2 > 0, d2, 1.0), 1.0)
    return -np.where(np.isnan(d1) | np.isnan(d2), np.nan, ratio)


def sue_variance(dist: npt.ArrayLike, cand_xy: npt.ArrayLike, slope: float, k: int = SUE_K) -> _F64:
    """SUE, the Spatial Uncertainty Estimate [Zaffar, Nan & Kooij, CVPR 2024, Sec. 4]: the
    positional spread of the top-k retrieved references, each weighted by exp(-slope d_i) and
    the weights normalised to sum to 1; the spread is the weighted variance summed over x and
    y, sum_i w_i |x_i - mu|^2 with mu = sum_i w_i x_i (metres^2). The score is its negative.
    Candidates with NaN distance or position are left out (fewer than k retrieved); none: NaN.
    ``slope`` >= 0 is fitted on held-out drives (``fit_sue_slope``)."""
    if not (math.isfinite(slope) and slope >= 0):
        raise ValueError(f"slope: must be a finite number >= 0, got {slope!r}")
    if k < 1:
        raise ValueError(f"k: must be >= 1, got {k}")
    d = _distances(dist, 1)[:, :k]
    xy = np.asarray(cand_xy, np.float64)
    if xy.ndim != 3 or xy.shape[0] != d.shape[0] or xy.shape[2] != 2 or xy.shape[1] < d.shape[1]:
        raise ValueError(f"cand_xy: must have shape ({d.shape[0]}, n >= {d.shape[1]}, 2), got "
                         f"{xy.shape}")  # fmt: skip
    xy = xy[:, : d.shape[1]]
    ok = np.isfinite(d) & np.all(np.isfinite(xy), axis=2)
    d0 = np.min(np.where(ok, d, np.inf), axis=1, keepdims=True)  # shift: exp cannot underflow
    with np.errstate(invalid="ignore"):
        w = np.where(ok, np.exp(-slope * (d - np.where(np.isfinite(d0), d0, 0.0))), 0.0)
    tot = w.sum(axis=1, keepdims=True)
    w = np.divide(w, tot, out=np.zeros_like(w), where=tot > 0)
    xy0 = np.where(ok[..., None], xy, 0.0)
    mu = np.einsum("nk,nkc->nc", w, xy0)
    var = np.einsum("nk,nk->n", w, np.sum((xy0 - mu[:, None]) ** 2, axis=2))
    return np.where(ok.any(axis=1), var, np.nan)


def fit_sue_slope(
    parts: Sequence[tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike]], k: int = SUE_K
) -> float:
    """SUE's slope for held-out drives ``parts`` [(dist (N, n), cand_xy (N, n, 2), labels
    (N,))]: the one of highest pooled average precision on a grid relative to the descriptors'
    scale, 0 and s0 * 10^(-2 .. 3 in steps of 0.2) with s0 = 1 / median(d_k - d_1) (the slope
    depends on the descriptor's scale, Zaffar et al. fit it on held-out data too); ties keep
    the smaller slope. ValueError when no part has a positive label."""
    if not parts:
        raise ValueError("parts: at least one held-out drive is needed to fit SUE's slope")
    d = np.concatenate([_distances(p[0], 1)[:, :k] for p in parts])
    xy = np.concatenate([np.asarray(p[1], np.float64)[:, :k] for p in parts])
    y = np.concatenate([np.asarray(p[2], bool) for p in parts])
    if not y.any():
        raise ValueError("parts: labels hold no positive; SUE's slope cannot be fitted")
    spread = d[:, -1] - d[:, 0]
    spread = spread[np.isfinite(spread) & (spread > 0)]
    s0 = 1.0 / float(np.median(spread)) if len(spread) else 1.0
    grid = np.r_[0.0, s0 * 10.0 ** np.linspace(-2.0, 3.0, 26)]
    aps = [average_precision(-sue_variance(d, xy, float(s), k), y) for s in grid]
    return float(grid[int(np.argmax(aps))])


# ----------------------------------------------------------------------------------------------
# calibration


def min_max_confidence(score: npt.ArrayLike) -> _F64:
    """A score mapped to [0, 1] by its range over the traversal, (s - min) / (max - min), as
    STUN normalises its uncertainty before binning it [Cai et al., IROS 2022, Sec. IV-C]; a
    constant score gives 0.5, NaN gives 0."""
    s = np.asarray(score, np.float64)
    ok = np.isfinite(s)
    if not ok.any():
        return np.zeros(s.shape)
    lo, hi = float(s[ok].min()), float(s[ok].max())
    c = (s - lo) / (hi - lo) if hi > lo else np.full(s.shape, 0.5)
    return np.where(ok, np.clip(c, 0.0, 1.0), 0.0)


def expected_calibration_error(
    confidence: npt.ArrayLike, labels: npt.ArrayLike, bins: int = ECE_BINS
) -> float:
    """STUN-style ECE [Cai et al., IROS 2022, Sec. IV-C, after Guo et al., ICML 2017]: the
    confidences in [0, 1] cut into ``bins`` equal-width bins [0, 0.1), ..., [0.9, 1.0], and
    ECE = sum_b (n_b / N) |acc_b - conf_b|, acc_b the share of right fixes ("within tau") in
    bin b and conf_b its mean confidence. NaN for no frames."""
    c = np.asarray(confidence, np.float64)
    _, y = _scores_labels(c, labels)
    if bins < 1:
        raise ValueError(f"bins: must be >= 1, got {bins}")
    if not np.all(np.isfinite(c)) or np.any(c < 0) or np.any(c > 1):
        raise ValueError("confidence: must lie in [0, 1]")
    if len(c) == 0:
        return math.nan
    b = np.minimum((c * bins).astype(np.int64), bins - 1)
    acc = np.bincount(b, weights=y.astype(np.float64), minlength=bins)
    conf = np.bincount(b, weights=c, minlength=bins)
    return float(np.sum(np.abs(acc - conf)) / len(c))


# ----------------------------------------------------------------------------------------------
# one traversal's inputs, and the evaluation


@dataclass
class ConfidenceInputs:
    """What the scores of one query traversal read. ``error_m`` (N,): |r_gt - r_hat| in metres,
    NaN where there is no fix; ``mixtures``: label -> (N, K, 4) predicted mixtures (the
    primary KSE-Net score is chosen among them on the held-out drives, choose_primary; the
    first label's mass where it cannot be); the optional fields are None where the dataset
    lacks them (docs/dataset-format.md), and the scores that need them are skipped."""

    name: str
    condition: str
    error_m: np.ndarray
    n_kpm: np.ndarray
    mixtures: dict[str, np.ndarray] = field(default_factory=dict)
    n_inliers: np.ndarray | None = None
    inlier_ratio: np.ndarray | None = None
    retrieval_dist: np.ndarray | None = None  # (N, n) ascending descriptor distances
    cand_xy: np.ndarray | None = None  # (N, n, 2) their positions
    tolerance_m: float | None = None  # the dataset's own "right fix" radius, where it has one

    @classmethod
    def from_traversal(
        cls,
        tr: Any,
        mixtures: Mapping[str, np.ndarray] | None = None,
        tolerance_m: float | None = None,
    ) -> ConfidenceInputs:
        """From a query ``kse.io.dataset.Traversal``; its ``attrs["tolerance_m"]``, where set,
        overrides ``tolerance_m`` (the dataset's, e.g. its manifest meta)."""
        if tr.fix_xy is None:
            raise ValueError(f"traversal {tr.name!r}: not a query traversal (no fixes)")
        err = np.hypot(*(np.asarray(tr.gt_xy) - np.asarray(tr.fix_xy)).T)
        inl = None
        if tr.n_inliers is not None:  # -1: nothing was verified
            inl = np.where(np.asarray(tr.n_inliers) >= 0, tr.n_inliers, np.nan).astype(float)
        tol = tr.attrs.get("tolerance_m", tolerance_m)
        return cls(
            name=tr.name,
            condition=tr.condition,
            error_m=err,
            n_kpm=np.asarray(tr.n_kpm, np.float64),
            mixtures=dict(mixtures or {}),
            n_inliers=inl,
            inlier_ratio=None if tr.inlier_ratio is None else np.asarray(tr.inlier_ratio, float),
            retrieval_dist=tr.retrieval_dist,
            cand_xy=tr.cand_xy if tr.retrieval_dist is not None else None,
            tolerance_m=None if tol is None else float(tol),
        )

    @property
    def has_fix(self) -> np.ndarray:
        return np.isfinite(self.error_m)

    def has_retrieval(self, need: int = 1) -> bool:
        d, xy = self.retrieval_dist, self.cand_xy
        return d is not None and xy is not None and np.asarray(d).shape[1] >= need


@dataclass
class ConfidenceResult:
    """``rows``: one per traversal, tau and score (``auc_pr``, ``r100p``, ``ece``, ``n``,
    ``positive_rate``, ``kind`` kse / baseline / random); ``goal``: per traversal and tau the
    primary KSE-Net score against the best baseline; ``slopes``: SUE's slope per tau (fitted on
    the held-out drives); ``notes``: what was skipped and why. ``curves`` (not in JSON):
    (traversal, tau, score) -> (precision, recall)."""

    rows: list[dict[str, Any]]
    goal: list[dict[str, Any]]
    slopes: dict[str, float | None]
    notes: list[str]
    curves: dict[tuple[str, float, str], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    # per tau ("25", "5", ...): the primary KSE-Net score (chosen on the held-out drives where
    # they carry KSE-Net's mixtures, choose_primary) and the mean held-out AUC-PR of every
    # KSE-Net score it was chosen from (empty where it was not chosen)
    primary: dict[str, str | None] = field(default_factory=dict)
    primary_fit: dict[str, dict[str, float]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The result as strict JSON (NaN -> null), without the curves."""
        return {
            "rows": [{k: _finite_or_none(v) for k, v in r.items()} for r in self.rows],
            "goal": self.goal,
            "primary": self.primary,
            "primary_fit_auc_pr": self.primary_fit,
            "sue_slope": self.slopes,
            "notes": self.notes,
            "ece_bins": ECE_BINS,
            "sue_k": SUE_K,
        }


def _finite_or_none(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _neg_trace(params: np.ndarray) -> np.ndarray:
    return -mixture_trace(params)


def _bind(fn: Callable[..., np.ndarray], *args: Any) -> Callable[[], np.ndarray]:
    return lambda: fn(*args)


def _score_fns(
    inp: ConfidenceInputs, tau: float, slope: float | None
) -> dict[str, tuple[str, Callable[[], np.ndarray], bool]]:
    """name -> (kind, the score over all frames, whether the score is itself a probability)."""
    fns: dict[str, tuple[str, Callable[[], np.ndarray], bool]] = {}
    for label, par in inp.mixtures.items():
        fns[f"{label} mass"] = ("kse", _bind(mass_log_odds, par, tau), True)
        fns[f"{label} -trace"] = ("kse", _bind(_neg_trace, par), False)
    fns["n_kpm"] = ("baseline", _bind(nkpm_score, inp.n_kpm), False)
    if inp.n_inliers is not None:
        fns["inliers"] = ("baseline", _bind(inlier_score, inp.n_inliers), False)
    if inp.inlier_ratio is not None:
        fns["inlier ratio"] = ("baseline", _bind(inlier_ratio_score, inp.inlier_ratio), False)
    if inp.has_retrieval(1):
        fns["L2 (-d1)"] = ("baseline", lambda: l2_score(inp.retrieval_dist), False)  # type: ignore[arg-type]
    if inp.has_retrieval(2):
        fns["PA (-d1/d2)"] = ("baseline", lambda: pa_score(inp.retrieval_dist), False)  # type: ignore[arg-type]
    if inp.has_retrieval(1) and slope is not None:
        fns[f"SUE (K={SUE_K})"] = (
            "baseline",
            lambda: -sue_variance(inp.retrieval_dist, inp.cand_xy, slope),  # type: ignore[arg-type]
            False,
        )
    return fns


def _notes(inputs: Sequence[ConfidenceInputs], slopes: dict[str, float | None]) -> list[str]:
    notes = []
    for inp in inputs:
        miss = int((~inp.has_fix).sum())
        if miss:
            notes.append(f"{inp.name}: {miss} frames without a fix left out")
        if inp.n_inliers is None:
            notes.append(f"{inp.name}: inliers, inlier ratio skipped (no n_inliers in the file)")
        if not inp.has_retrieval(1):
            notes.append(
                f"{inp.name}: L2, PA, SUE skipped (no retrieval_dist / cand_xy: a file written "
                "before retrieval version 1)"
            )
        if not inp.mixtures:
            notes.append(f"{inp.name}: no KSE-Net mixtures given")
    for tau, s in slopes.items():
        if s is None:
            notes.append(f"tau {tau} m: SUE skipped (no held-out drive with retrieval fields "
                         "and a right fix to fit its slope on)")  # fmt: skip
    return notes


def _taus(inp: ConfidenceInputs, taus: Sequence[float]) -> list[float]:
    out = [float(t) for t in taus]
    if inp.tolerance_m is not None and float(inp.tolerance_m) not in out:
        out.append(float(inp.tolerance_m))
    return out


def _fit_slopes(fit: Sequence[ConfidenceInputs], taus: Sequence[float]) -> dict[str, float | None]:
    slopes: dict[str, float | None] = {}
    parts = [f for f in fit if f.has_retrieval(1)]
    for tau in taus:
        use = [
            (f.retrieval_dist[f.has_fix], f.cand_xy[f.has_fix], f.error_m[f.has_fix] <= tau)  # type: ignore[index]
            for f in parts
        ]
        ok = any(u[2].any() for u in use)
        slopes[f"{tau:g}"] = fit_sue_slope(use) if ok else None
    return slopes


def _sigmoid(log_odds: np.ndarray) -> np.ndarray:
    """The probability of a log-odds (mass_log_odds -> mass_within), overflow-free."""
    z = np.exp(-np.abs(log_odds))
    return np.where(log_odds >= 0, 1 / (1 + z), z / (1 + z))


def _row(
    inp: ConfidenceInputs, tau: float, name: str, kind: str, s: np.ndarray, y: np.ndarray,
    prob: bool,
) -> dict[str, Any]:  # fmt: skip
    conf = _sigmoid(s) if prob else min_max_confidence(s)
    ece = expected_calibration_error(conf, y) if len(y) else math.nan
    return {
        "traversal": inp.name, "condition": inp.condition, "tau_m": tau, "score": name,
        "kind": kind, "auc_pr": average_precision(s, y), "r100p": recall_at_full_precision(s, y),
        "ece": ece, "ece_confidence": "probability" if prob else "min-max",
        "n": int(len(y)), "positive_rate": float(y.mean()) if len(y) else math.nan,
    }  # fmt: skip


def _random_row(inp: ConfidenceInputs, tau: float, y: np.ndarray) -> dict[str, Any]:
    """Random's expectations: AUC-PR = the positive rate P/N (the expected precision at every
    threshold), R@100P = 1 / (N - P + 1) (P/(N-P+1) positives are expected before the first
    wrong fix in a random order)."""
    n, p = len(y), int(y.sum())
    return {
        "traversal": inp.name, "condition": inp.condition, "tau_m": tau, "score": "random",
        "kind": "random", "auc_pr": p / n if n and p else math.nan,
        "r100p": 1.0 / (n - p + 1) if n and p else math.nan, "ece": math.nan,
        "ece_confidence": None, "n": n, "positive_rate": p / n if n else math.nan,
    }  # fmt: skip


def _kse_score_names(labels: Sequence[str]) -> list[str]:
    """KSE-Net's scores in their order of preference on ties: per mixture label (the first,
    the largest K, first) its mass, then its -trace."""
    return [f"{label} {kind}" for label in labels for kind in ("mass", "-trace")]


def choose_primary(
    fit_inputs: Sequence[ConfidenceInputs], labels: Sequence[str], tau: float
) -> tuple[str | None, dict[str, float]]:
    """The primary KSE-Net score for "fix within tau", chosen on held-out drives: of every
    label's mass and -trace, the one with the highest mean AUC-PR over the ``fit_inputs`` that
    carry every label's mixtures and hold a right and a wrong fix (each drive weighs the same;
    ties keep the earlier name of ``_kse_score_names``). Returns (name, the mean AUC-PR of each
    candidate); (None, {}) where no held-out drive can choose (the caller keeps the first
    label's mass). The choice never sees the evaluated drives."""
    names = _kse_score_names(labels)
    use = [f for f in fit_inputs if labels and all(lab in f.mixtures for lab in labels)]
    aps: dict[str, list[float]] = {n: [] for n in names}
    for f in use:
        ok = f.has_fix
        y = f.error_m[ok] <= tau
        if y.all() or not y.any():
            continue
        for label in labels:
            par = np.asarray(f.mixtures[label])[ok]
            aps[f"{label} mass"].append(average_precision(mass_log_odds(par, tau), y))
            aps[f"{label} -trace"].append(average_precision(_neg_trace(par), y))
    if not aps or not aps[names[0]]:
        return None, {}
    mean = {n: float(np.mean(v)) for n, v in aps.items()}
    return max(names, key=lambda n: (mean[n], -names.index(n))), mean


def _goal(rows: list[dict[str, Any]], primary: Mapping[str, str | None]) -> list[dict[str, Any]]:
    """Per traversal and tau: the primary KSE-Net score (``primary[f"{tau:g}"]``) against the
    best baseline."""
    out = []
    keys = sorted({(r["traversal"], r["tau_m"]) for r in rows}, key=lambda k: (k[0], -k[1]))
    for trav, tau in keys:
        sel = [r for r in rows if (r["traversal"], r["tau_m"]) == (trav, tau)]
        name = primary.get(f"{tau:g}")
        kse = next((r for r in sel if r["score"] == name), None)
        base = [r for r in sel if r["kind"] == "baseline" and np.isfinite(r["auc_pr"])]
        if kse is None or not base or not np.isfinite(kse["auc_pr"]):
            continue
        best = max(base, key=lambda r: r["auc_pr"])
        out.append({
            "traversal": trav, "condition": sel[0]["condition"], "tau_m": tau, "kse": name,
            "kse_auc_pr": kse["auc_pr"], "best_baseline": best["score"],
            "best_baseline_auc_pr": best["auc_pr"], "met": kse["auc_pr"] >= best["auc_pr"],
        })  # fmt: skip
    return out


def evaluate_confidence(
    eval_inputs: Sequence[ConfidenceInputs],
    fit_inputs: Sequence[ConfidenceInputs],
    taus: Sequence[float] = DEFAULT_TAUS,
) -> ConfidenceResult:
    """AUC-PR, R@100P and ECE of every score for "fix within tau" per evaluation traversal and
    tau (``taus`` plus the traversal's own tolerance where it has one). SUE's slope is fitted
    per tau on ``fit_inputs`` only (the held-out val drives), never on the evaluated ones, and
    so is the primary KSE-Net score of the goal (choose_primary: ``fit_inputs`` then need the
    same mixture labels as ``eval_inputs``; without them it is the first label's mass)."""
    if not eval_inputs:
        raise ValueError("eval_inputs: no traversal to evaluate")
    for t in taus:
        if not (math.isfinite(t) and t > 0):
            raise ValueError(f"taus: must be finite numbers > 0 metres, got {t!r}")
    all_taus = sorted({t for inp in eval_inputs for t in _taus(inp, taus)}, reverse=True)
    slopes = _fit_slopes(fit_inputs, all_taus)
    rows: list[dict[str, Any]] = []
    curves: dict[tuple[str, float, str], tuple[np.ndarray, np.ndarray]] = {}
    for inp in eval_inputs:
        ok = inp.has_fix
        for tau in _taus(inp, taus):
            y = inp.error_m[ok] <= tau
            for name, (kind, fn, prob) in _score_fns(inp, tau, slopes[f"{tau:g}"]).items():
                s = np.asarray(fn(), np.float64)[ok]
                rows.append(_row(inp, tau, name, kind, s, y, prob))
                if y.any():
                    p, r, _ = precision_recall_curve(s, y)
                    curves[(inp.name, tau, name)] = (p, r)
            rows.append(_random_row(inp, tau, y))
    primary, fitted, chosen = _primaries(eval_inputs, fit_inputs, all_taus)
    notes = _notes(eval_inputs, slopes) + chosen
    return ConfidenceResult(rows, _goal(rows, primary), slopes, notes, curves, primary, fitted)


def _primaries(
    eval_inputs: Sequence[ConfidenceInputs], fit_inputs: Sequence[ConfidenceInputs],
    taus: Sequence[float],
) -> tuple[dict[str, str | None], dict[str, dict[str, float]], list[str]]:  # fmt: skip
    """Per tau the primary KSE-Net score (choose_primary on the held-out drives; the first
    label's mass where they cannot choose), the held-out AUC-PRs, and a note per tau."""
    labels = list(eval_inputs[0].mixtures)
    primary: dict[str, str | None] = {}
    fitted: dict[str, dict[str, float]] = {}
    notes: list[str] = []
    for tau in taus:
        key = f"{tau:g}"
        name, mean = choose_primary(fit_inputs, labels, tau)
        if name is None:
            primary[key] = f"{labels[0]} mass" if labels else None
            if labels:
                notes.append(f"tau {key} m: the primary score is {primary[key]} (no held-out "
                             "drive with KSE-Net's mixtures, a right and a wrong fix)")  # fmt: skip
            continue
        primary[key], fitted[key] = name, mean
        notes.append(f"tau {key} m: the primary score, chosen on the held-out drives, is {name} "
                     f"(their mean AUC-PR {mean[name]:.4f})")  # fmt: skip
    return primary, fitted, notes


# ----------------------------------------------------------------------------------------------
# the table and the figures


def _fmt(v: float, digits: int = 3) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def format_confidence_table(result: ConfidenceResult) -> str:
    """Markdown: per tau one table, a row per score and per traversal (condition) its AUC-PR,
    R@100P and ECE; the best non-random AUC-PR of a column in bold; then the goal and notes."""
    lines: list[str] = []
    travs = list(dict.fromkeys((r["traversal"], r["condition"]) for r in result.rows))
    for tau in sorted({r["tau_m"] for r in result.rows}, reverse=True):
        sel = [r for r in result.rows if r["tau_m"] == tau]
        cols = [t for t in travs if any(r["traversal"] == t[0] for r in sel)]
        head = " | ".join(f"{c} AUC-PR | R@100P | ECE" for _, c in cols)
        lines += [f"**Fix within {tau:g} m**", "", f"| score | {head} |",
                  "|---|" + "---:|---:|---:|" * len(cols)]  # fmt: skip
        best = {
            t: max((r["auc_pr"] for r in sel if r["traversal"] == t and r["kind"] != "random"
                    and np.isfinite(r["auc_pr"])), default=math.nan)
            for t, _ in cols
        }  # fmt: skip
        for score in dict.fromkeys(r["score"] for r in sel):
            cells = []
            for t, _ in cols:
                r = next((x for x in sel if x["traversal"] == t and x["score"] == score), None)
                if r is None:
                    cells.append("– | – | –")
                    continue
                ap = _fmt(r["auc_pr"])
                ap = f"**{ap}**" if r["kind"] != "random" and r["auc_pr"] == best[t] else ap
                cells.append(f"{ap} | {_fmt(r['r100p'])} | {_fmt(r['ece'])}")
            lines.append(f"| {score} | {' | '.join(cells)} |")
        rate = [_fmt(next(r["positive_rate"] for r in sel if r["traversal"] == t)) for t, _ in cols]
        n = [str(next(r["n"] for r in sel if r["traversal"] == t)) for t, _ in cols]
        tail = " | ".join(f"{a} | {b} | " for a, b in zip(rate, n, strict=True))
        lines += [f"| (positive rate, fixes) | {tail}|", ""]
    lines.append(_goal_lines(result))
    if result.notes:
        lines += ["", "Notes: " + "; ".join(result.notes) + "."]
    return "\n".join(lines) + "\n"


def _goal_lines(result: ConfidenceResult) -> str:
    if not result.goal:
        return "Goal (KSE-Net's AUC-PR >= the best baseline's): not evaluated (no KSE-Net score)."
    met = sum(g["met"] for g in result.goal)
    names = list(dict.fromkeys(g["kse"] for g in result.goal))
    one = len(names) == 1
    parts = [
        f"{g['condition']} {g['tau_m']:g} m: {'' if one else g['kse'] + ' '}"
        f"{_fmt(g['kse_auc_pr'])} vs {g['best_baseline']} {_fmt(g['best_baseline_auc_pr'])} "
        f"{'met' if g['met'] else 'NOT met'}"
        for g in result.goal
    ]
    which = names[0] if one else "the primary KSE-Net score of each tau"
    return (
        f"Goal ({which} AUC-PR >= the best baseline's): met in {met} of "
        f"{len(result.goal)} (condition, tau): " + "; ".join(parts) + "."
    )


def plot_pr_curves(
    result: ConfidenceResult, out_dir: str | os.PathLike[str], prefix: str = "pr_"
) -> list[str]:
    """One PNG per evaluation traversal, ``<prefix><condition>.png`` (the traversal's name
    where conditions repeat): a panel per tau with every score's precision-recall curve and
    random's (the positive rate). Returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kse.io.atomic import atomic_write

    travs = list(dict.fromkeys((r["traversal"], r["condition"]) for r in result.rows))
    conds = [c for _, c in travs]
    files = []
    for trav, cond in travs:
        sel = [r for r in result.rows if r["traversal"] == trav]
        taus = sorted({r["tau_m"] for r in sel}, reverse=True)
        fig, axes = plt.subplots(1, len(taus), figsize=(4.6 * len(taus), 4.2), squeeze=False)
        for ax, tau in zip(axes[0], taus, strict=True):
            for j, r in enumerate(x for x in sel if x["tau_m"] == tau):
                if r["kind"] == "random":
                    ax.axhline(r["auc_pr"], color="0.5", ls=":", lw=1,
                               label=f"random ({_fmt(r['auc_pr'], 2)})")  # fmt: skip
                    continue
                c = result.curves.get((trav, tau, r["score"]))
                if c is None:
                    continue
                ls = "-" if r["kind"] == "kse" else "--"
                label = f"{r['score']} ({_fmt(r['auc_pr'], 2)})"
                ax.step(np.r_[0.0, c[1]], np.r_[c[0][0], c[0]], where="post", ls=ls, lw=1.2,
                        color=f"C{j % 10}", label=label)  # fmt: skip
            ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="recall", ylabel="precision",
                   title=f"{cond}: fix within {tau:g} m")  # fmt: skip
            ax.legend(fontsize=6, loc="lower left")
        fig.tight_layout()
        name = f"{prefix}{cond if conds.count(cond) == 1 else trav}.png"
        with atomic_write(Path(out_dir) / name, "path") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
            os.chmod(tmp, 0o644)
        plt.close(fig)
        files.append(name)
    return files
