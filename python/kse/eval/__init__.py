# SPDX-License-Identifier: Apache-2.0
"""Evaluation: the metrics of tracks and fixes (``kse.eval.metrics``), the measurement-level
evaluation of the paper (``kse.eval.measurement``) and how well a fix's confidence score separates
right fixes from wrong ones (``kse.eval.confidence``, docs/confidence.md). Layer 2: imports the core
and kse.io only.

The confidence names below are loaded on first use, so that ``import kse`` (which needs
kse.eval.metrics) does not load them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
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


def __getattr__(name: str) -> Any:
    if name in __all__:
        value = getattr(importlib.import_module("kse.eval.confidence"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
