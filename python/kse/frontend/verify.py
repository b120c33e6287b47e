# SPDX-License-Identifier: Apache-2.0
"""Geometric verification of a query-reference pair's keypoint matches (docs/frontend.md §3).

Raw descriptor matches cannot tell the right place from a wrong one: unrelated images share
15-30 ratio-test matches. A match that belongs to the same scene must also agree with one
two-view geometry, so each candidate pair is verified with OpenCV's USAC (MAGSAC++ scoring,
sigma-consensus local optimisation and polishing, a fixed random seed: deterministic):

- a **fundamental matrix** F (the general two-view model: points at any depth, any motion);
- a **homography** H (a plane, or a rotation / very short baseline, where F is ill-determined
  and absorbs wrong matches along its many degenerate solutions).

Model choice: H when its inliers are at least ``h_share`` (default 0.8) of F's -- the scene is
near-planar or the baseline short, and H is the stricter test there (a point-to-point residual
instead of F's point-to-line) -- else F. A pair with fewer than ``min_matches`` raw matches is
not attempted (no inliers). The verified matches are the chosen model's inliers.

Note on the floor: F fits any 7 matches exactly and H any 4, so even random matches give a few
"inliers"; the front end's ``min_inliers`` (the fewest verified inliers for a fix) sits above
that floor (docs/frontend.md, measured on rendered drives).

**The fix decision** (``FixRule``, ``decide_fix``): the best candidate gets the fix when it has
at least ``min_inliers`` verified inliers (the old, fixed rule: ``FixRule(kind="count")``) or,
with the default ``kind="distinct"``, when it has at least ``floor_share * min_inliers`` AND at
least ``ratio`` times the verified inliers of the best candidate of a *different place* (one
whose reference lies more than ``separation_m`` metres from the best's). That is the
distinctiveness (ratio) test of place recognition -- Lowe's ratio of the best to the
second-best match (IJCV 2004) taken between places, as in Knopp et al. ("Avoiding confusing
features in place recognition", ECCV 2010) and Arandjelovic & Zisserman ("DisLocation",
ACCV 2014) -- applied to the verified inlier counts: a weak match that nothing else at another
place rivals is a place, one that a far-away place matches nearly as well is not. Measured on
160x120 routes (scripts/lowres_route.py, docs/frontend.md "The fix decision").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np

__all__ = [
    "FIX_RULES", "METHODS", "FixDecision", "FixRule", "Verification", "VerifyConfig",
    "decide_fix", "other_place_inliers",
]  # fmt: skip

METHODS = ("magsac", "none")
FIX_RULES = ("distinct", "count")


@dataclass(frozen=True)
class VerifyConfig:
    """``method``: ``magsac`` (USAC with MAGSAC++) or ``none`` (no verification: every match
    counts). ``threshold``: the inlier threshold in pixels (distance to the epipolar line for F,
    reprojection distance for H). ``confidence`` and ``max_iterations``: USAC's stopping rule.
    ``min_matches``: fewest raw matches to attempt a pair (>= 8). ``h_share``: H is chosen
    when its inliers reach this share of F's. ``seed``: USAC's random generator state."""

    method: str = "magsac"
    threshold: float = 2.0
    confidence: float = 0.999
    max_iterations: int = 1000
    min_matches: int = 12
    h_share: float = 0.8
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"threshold must be > 0 pixels, got {self.threshold}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must lie in (0, 1), got {self.confidence}")
        if int(self.max_iterations) < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if int(self.min_matches) < 8:
            raise ValueError(
                f"min_matches must be >= 8 (a fundamental matrix needs them), got "
                f"{self.min_matches}"
            )
        if not 0.0 <= self.h_share <= 1.0:
            raise ValueError(f"h_share must lie in [0, 1], got {self.h_share}")
        if int(self.seed) < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")

    @property
    def enabled(self) -> bool:
        return self.method != "none"

    def config(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class Verification:
    """The inlier mask over the pair's matches and the model that gave it: ``F``, ``H``, or
    ``""`` (not attempted: verification off, or too few matches; or no model found)."""

    inliers: np.ndarray  # (M,) bool
    model: str

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _usac(cfg: VerifyConfig) -> Any:
    p = cv2.UsacParams()
    p.score = cv2.SCORE_METHOD_MAGSAC
    p.loMethod = cv2.LOCAL_OPTIM_SIGMA
    p.final_polisher = cv2.MAGSAC
    p.sampler = cv2.SAMPLING_UNIFORM
    p.threshold = float(cfg.threshold)
    p.confidence = float(cfg.confidence)
    p.maxIterations = int(cfg.max_iterations)
    p.randomGeneratorState = int(cfg.seed)
    p.isParallel = False  # one thread per pair: the front end parallelises over frames
    return p


def _mask(found: Any, mask: np.ndarray | None, n: int) -> np.ndarray:
    if found is None or mask is None or np.size(found) == 0:
        return np.zeros(n, bool)
    return np.asarray(mask).reshape(-1).astype(bool)


def _fit(fn: Any, a: np.ndarray, b: np.ndarray, params: Any) -> np.ndarray:
    """The inlier mask of one USAC model; none where USAC finds no model (OpenCV 5 raises an
    assertion instead of returning an empty model on some degenerate samples)."""
    try:
        found, mask = fn(a, b, params)
    except cv2.error:
        return np.zeros(len(a), bool)
    return _mask(found, mask, len(a))


def verify_matches(kp_q: np.ndarray, kp_r: np.ndarray, cfg: VerifyConfig) -> Verification:
    """Verify matched keypoints (M, 2) of the query and the reference (pixels): see the module
    doc. Without verification every match is an inlier."""
    a = np.ascontiguousarray(kp_q, np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(kp_r, np.float64).reshape(-1, 2)
    if a.shape != b.shape:
        raise ValueError(f"kp_q and kp_r must have one shape, got {a.shape} and {b.shape}")
    n = len(a)
    if not cfg.enabled:
        return Verification(np.ones(n, bool), "")
    if n < cfg.min_matches:
        return Verification(np.zeros(n, bool), "")
    params = _usac(cfg)
    in_f = _fit(cv2.findFundamentalMat, a, b, params)
    in_h = _fit(cv2.findHomography, a, b, params)
    if not in_f.any() and not in_h.any():
        return Verification(in_f, "")
    if in_h.sum() >= cfg.h_share * in_f.sum():
        return Verification(in_h, "H")
    return Verification(in_f, "F")


@dataclass(frozen=True)
class FixRule:
    """When the best candidate gets the fix (module doc, "The fix decision"). ``kind``:
    ``distinct`` (default) or ``count`` (only ``min_inliers``: the rule before issue 27).
    ``floor_share``: the fewest inliers of a distinct fix as a share of ``min_inliers``
    (rounded up: 15 of 25). ``ratio``: how many times the best other place's inliers the best
    must have. ``separation_m``: a candidate farther than this from the best is another place
    (the 10 m within which a fix counts as right). Defaults chosen on 160x120 routes of world
    seeds 0, 7 and 3 and checked on seed 11 and the 480x300 drives (docs/frontend.md)."""

    kind: str = "distinct"
    floor_share: float = 0.6
    ratio: float = 3.0
    separation_m: float = 10.0

    def __post_init__(self) -> None:
        if self.kind not in FIX_RULES:
            raise ValueError(f"kind must be one of {FIX_RULES}, got {self.kind!r}")
        if not 0.0 <= self.floor_share <= 1.0:
            raise ValueError(f"floor_share must lie in [0, 1], got {self.floor_share}")
        if not (math.isfinite(self.ratio) and self.ratio >= 1.0):
            raise ValueError(f"ratio must be >= 1, got {self.ratio}")
        if not (math.isfinite(self.separation_m) and self.separation_m >= 0.0):
            raise ValueError(f"separation_m must be >= 0 metres, got {self.separation_m}")

    def floor(self, min_inliers: int) -> int:
        """The fewest inliers of a distinct fix."""
        return int(math.ceil(self.floor_share * int(min_inliers) - 1e-9))

    def config(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class FixDecision:
    """One query's decision: ``ok`` (a fix), the best candidate's position ``k`` among the
    candidates, its inliers ``best``, the best other place's ``other`` and ``why`` (``count``:
    at least min_inliers; ``distinct``: passed the distinctiveness test; ``few``: below the
    floor; ``ambiguous``: another place within ``ratio``)."""

    ok: bool
    k: int
    best: int
    other: int
    why: str


def other_place_inliers(counts: np.ndarray, xy: np.ndarray, k: int, separation_m: float) -> int:
    """The most verified inliers among the candidates (counts (n,), reference positions xy
    (n, 2), NaN = none) farther than separation_m from candidate k; 0 where there is none."""
    c = np.asarray(counts, np.int64).reshape(-1)
    p = np.asarray(xy, np.float64).reshape(-1, 2)
    far = np.hypot(*(p - p[k]).T) > separation_m  # NaN compares False: not a place
    return int(c[far].max()) if far.any() else 0


def decide_fix(counts: np.ndarray, xy: np.ndarray, min_inliers: int, rule: FixRule) -> FixDecision:
    """The fix decision over one query's candidates (verified inliers ``counts`` (n,) in
    retrieval order, reference positions ``xy`` (n, 2)): the best is the first of the most."""
    c = np.asarray(counts, np.int64).reshape(-1)
    k = int(np.argmax(c))
    best = int(c[k])
    other = other_place_inliers(c, xy, k, rule.separation_m)
    if best >= min_inliers:
        return FixDecision(True, k, best, other, "count")
    if rule.kind == "count" or best < rule.floor(min_inliers):
        return FixDecision(False, k, best, other, "few")
    if best < rule.ratio * other:
        return FixDecision(False, k, best, other, "ambiguous")
    return FixDecision(True, k, best, other, "distinct")
