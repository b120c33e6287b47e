# SPDX-License-Identifier: Apache-2.0
"""Evaluation metrics beyond the filters' (kse.metrics): how well a fix's confidence score
separates right fixes from wrong ones (``kse.eval.confidence``, docs/confidence.md)."""

from __future__ import annotations

from kse.eval.confidence import (
    ConfidenceInputs,
    ConfidenceResult,
    average_precision,
    evaluate_confidence,
    expected_calibration_error,
    format_confidence_table,
    mass_within,
    plot_pr_curves,
    recall_at_full_precision,
)

__all__ = [
    "ConfidenceInputs",
    "ConfidenceResult",
    "average_precision",
    "evaluate_confidence",
    "expected_calibration_error",
    "format_confidence_table",
    "mass_within",
    "plot_pr_curves",
    "recall_at_full_precision",
]
