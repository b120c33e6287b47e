# SPDX-License-Identifier: Apache-2.0
"""The location prior of ``kse localize --prior`` (docs/frontend.md §5): while the filter has a
prediction, a retrieval candidate whose position lies outside the prediction's 99.7 % region is
skipped, and the frame's fix is the best remaining candidate (most verified inliers, ties: the
better retrieval rank) -- or no fix when none remains.

The front end runs first (in parallel); the prior then walks the frames in time order against
the track that kse.run_track computes from the choices so far. At frame i the prediction is the
track's state at i-1 carried over dt by the CTRV model (the bound square-root UKF's predict,
from the track's moments at i-1); the region is the chi-square 99.7 % ellipse of the position
under P_pred + R, R the fix noise of frame i (the dominant component of its mixture, rotated to
the inertial frame with the predicted heading). Where the choice changes, the track is rerun
from the new fixes (run_track is deterministic, so the track up to i never changes again). No
prior before the filter starts, and none while it coasts towards a restart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PRIOR_LEVEL", "PriorChoice", "choose_with_prior"]

PRIOR_LEVEL = 0.997


@dataclass
class PriorChoice:
    """The choices after the prior: index row per frame (-1 = no fix), the fixes, mixtures,
    the final track, and which frames the prior changed."""

    ref: np.ndarray  # (N,) int64
    fix_xy: np.ndarray  # (N, 2)
    mixtures: np.ndarray  # (N, K, 4)
    track: Any
    changed: np.ndarray  # (N,) bool


def _prediction(track: Any, i: int, dt: float, cfg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean state (5,) and covariance (5, 5) predicted from the track's moments at i over dt."""
    from kse import _core

    s = np.asarray(track.states[i], np.float64)
    p = np.asarray(track.covs[i], np.float64)
    p = 0.5 * (p + p.T) + 1e-9 * np.eye(5)
    f = _core.SquareRootUkf(s, p, cfg.sigma_points)
    steps = max(1, int(np.ceil(dt / cfg.max_predict_dt * (1 - 1e-9))))
    for _ in range(steps):
        f.predict(dt / steps, cfg.process_noise)
    return np.asarray(f.state), np.asarray(f.cov)


def _fix_noise(mix: np.ndarray, heading: float) -> np.ndarray:
    """The dominant component of a (K, 4) car-frame mixture, as an inertial covariance."""
    from kse import _core

    w, sx, sy, rho = mix[int(np.argmax(mix[:, 0]))]
    rc = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    m = np.asarray(_core.inertial_from_car(heading))
    return m @ rc @ m.T


def _inside(
    z: np.ndarray, mean: np.ndarray, cov: np.ndarray, r: np.ndarray, quantile: float
) -> np.ndarray:
    s = cov[:2, :2] + r
    d = z - mean[:2]
    return np.einsum("ni,ij,nj->n", d, np.linalg.inv(s), d) <= quantile


def choose_with_prior(
    t: np.ndarray,
    ref_xy: np.ndarray,
    cand_ref: np.ndarray,
    cand_inliers: np.ndarray,
    ref: np.ndarray,
    mixtures: np.ndarray,
    mixture_for: Callable[[int, int], np.ndarray],
    config: Any,
    min_inliers: int,
    level: float = PRIOR_LEVEL,
) -> PriorChoice:
    """Re-choose each frame's candidate under the location prior (module doc). ``ref_xy``:
    the GPS position of every index row; ``cand_ref`` / ``cand_inliers`` (N, n): the candidates
    and their verified inliers (QueryResults); ``ref`` (N,) and ``mixtures`` (N, K, 4): the
    choices and mixtures without the prior; ``mixture_for(i, j)``: the (K, 4) mixture of frame i
    matched with index row j; ``config``: the kse.TrackConfig."""
    import kse

    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    n = len(t)
    ref = np.asarray(ref, np.int64).copy()
    mix = np.array(mixtures, float)
    fixes = np.where((ref >= 0)[:, None], ref_xy[np.clip(ref, 0, None)], np.nan)
    changed = np.zeros(n, bool)
    quantile = kse.chi2_quantile(level, 2)
    track = kse.run_track(t, fixes, mix, config) if np.any(ref >= 0) else None
    for i in range(1, n):
        if track is None or not track.initialized[i - 1] or track.coasted[i]:
            continue
        mean, cov = _prediction(track, i - 1, float(t[i] - t[i - 1]), config)
        ok = (cand_ref[i] >= 0) & (cand_inliers[i] >= min_inliers)
        rows = cand_ref[i][ok]
        if len(rows):
            r = _fix_noise(mix[i], float(mean[2]))
            ok[ok] = _inside(ref_xy[rows], mean, cov, r, quantile)
        k = int(np.argmax(np.where(ok, cand_inliers[i], -1))) if ok.any() else -1
        new = int(cand_ref[i][k]) if k >= 0 else -1
        if new == ref[i]:
            continue
        ref[i], changed[i] = new, True
        fixes[i] = ref_xy[new] if new >= 0 else np.nan
        if new >= 0:
            mix[i] = mixture_for(i, new)
        track = kse.run_track(t, fixes, mix, config) if np.any(ref >= 0) else None
    return PriorChoice(ref, fixes, mix, track, changed)
