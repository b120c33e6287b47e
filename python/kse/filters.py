# SPDX-License-Identifier: Apache-2.0
"""Python face of the C++ filters API (kse/filter.h, kse/ctrv.h): the square-root UKF (SPF), the
Gaussian-sum filter (GSF) with chi2 / GM gating, and the whole-traversal runner ``run_track``.

Example::

    import numpy as np, kse
    res = kse.run_track(t, fixes, mixtures, kse.TrackConfig(filter="gsf", gating="gm",
                        reject_level=0.01), ground_truth=gt)
    res.states, res.covs, res.rejected, res.d_err, res.credibility, res.n_r
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kse._core import (
    CtrvNoise,
    FilterCounters,
    FilterKind,
    GatingMode,
    GaussianSumFilter,
    GsfComponent,
    GsfOptions,
    MeasurementPrediction,
    MergeCriterion,
    SigmaPointParams,
    SquareRootUkf,
    TrackConfig,
    TrackResult,
    UpdateInfo,
    ctrv_process_noise,
    ctrv_transition,
    run_track,
    wrap_angle,
)

__all__ = [
    "CREDIBILITY_LEVELS",
    "CtrvNoise",
    "FilterCounters",
    "FilterKind",
    "GatingMode",
    "GaussianSumFilter",
    "GsfComponent",
    "GsfOptions",
    "MeasurementPrediction",
    "MergeCriterion",
    "SigmaPointParams",
    "SquareRootUkf",
    "TrackConfig",
    "TrackResult",
    "UpdateInfo",
    "ctrv_process_noise",
    "ctrv_transition",
    "nees",
    "run_track",
    "wrap_angle",
]

#: The credibility levels of Table I (columns of ``TrackResult.inside``).
CREDIBILITY_LEVELS: tuple[float, float, float] = (0.683, 0.954, 0.997)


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
