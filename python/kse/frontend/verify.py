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
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np

__all__ = ["METHODS", "Verification", "VerifyConfig", "verify_matches"]

METHODS = ("magsac", "none")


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
