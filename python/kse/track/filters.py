# SPDX-License-Identifier: Apache-2.0
"""Python face of the C++ filters API (kse/filter.h, kse/ctrv.h): the square-root UKF (SPF), the
Gaussian-sum filter (GSF) with chi2 / GM gating, and the whole-traversal runner ``run_track``.

Example::

    import numpy as np, kse
    res = kse.run_track(t, fixes, mixtures, kse.TrackConfig(filter="gsf", gating="gm",
                        reject_level=0.01), ground_truth=gt)
    res.states, res.covs, res.rejected, res.d_err, res.credibility, res.n_r
    ev = kse.evaluate_track(kse.run_track(t, fixes, mixtures, cfg), gt)  # the same statistics

Online, one step at a time (the same rows as run_track, docs/filters.md "Online")::

    tr = kse.Tracker(kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01))
    row = tr.step(t, fix, mixture)   # final, or provisional while a start is pending
    for final_row in tr.pop_final(): ...
"""

from __future__ import annotations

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
    Tracker,
    TrackerCounters,
    TrackerRow,
    TrackEvaluation,
    TrackResult,
    UpdateInfo,
    ctrv_process_noise,
    ctrv_transition,
    evaluate_track,
    noise_scale_estimate,
    run_track,
    wrap_angle,
)
from kse.eval.metrics import CREDIBILITY_LEVELS, nees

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
    "TrackEvaluation",
    "TrackResult",
    "Tracker",
    "TrackerCounters",
    "TrackerRow",
    "UpdateInfo",
    "ctrv_process_noise",
    "ctrv_transition",
    "evaluate_track",
    "nees",
    "noise_scale_estimate",
    "run_track",
    "wrap_angle",
]
