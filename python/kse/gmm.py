# SPDX-License-Identifier: Apache-2.0
"""Gaussian mixtures and gating (eqs. 4, 8-9, 12-15), implemented in C++ (kse._core).

``Gmm2`` is the 2-D error mixture KSE-Net predicts (car frame: x lateral right, y forward),
``Gmm1`` its 1-D marginal along a direction (eq. 13), ``tail_threshold`` the beta of eq. (14),
``hpd_level`` the exact highest-density-region level of a point (not in the paper).
The ``*_batch`` functions take N mixtures as KSE-Net rows ``params`` (N, K, 4) =
(w, sigma_x, sigma_y, rho) and release the GIL. Bad input raises ``ValueError``.
"""

from kse._core import (
    Chi2GateResult,
    Gaussian2,
    GmGateResult,
    Gmm1,
    Gmm2,
    car_to_inertial_batch,
    chi2_cdf,
    chi2_gate,
    chi2_quantile,
    condense_batch,
    covs_from_params_batch,
    gm_gate,
    hpd_level,
    hpd_level_batch,
    inertial_from_car,
    log_pdf_batch,
    mahalanobis2_batch,
    mixture_chi2_gate,
    normal_quantile,
    probability_level,
    probability_level_batch,
    tail_threshold,
    tail_threshold_batch,
)

__all__ = [
    "Chi2GateResult",
    "Gaussian2",
    "GmGateResult",
    "Gmm1",
    "Gmm2",
    "car_to_inertial_batch",
    "chi2_cdf",
    "chi2_gate",
    "chi2_quantile",
    "condense_batch",
    "covs_from_params_batch",
    "gm_gate",
    "hpd_level",
    "hpd_level_batch",
    "inertial_from_car",
    "log_pdf_batch",
    "mahalanobis2_batch",
    "mixture_chi2_gate",
    "normal_quantile",
    "probability_level",
    "probability_level_batch",
    "tail_threshold",
    "tail_threshold_batch",
]
