# SPDX-License-Identifier: Apache-2.0
"""kse.sim: the simulated driving world (docs/simulator.md).

``SimConfig.load(path, profile)`` -> ``build_world(cfg)`` -> ``simulate(cfg, out_dir)``
writes a kse dataset (kse.io.dataset) with reference and query traversals whose fixes come out of
a simulated retrieval pipeline (global top-n, most keypoint matches wins).
"""

from __future__ import annotations

from kse.sim.camera import Camera
from kse.sim.config import (
    CLASS_ID,
    CLASS_NAMES,
    CONDITIONS,
    DEFAULT_CONFIG,
    STRETCH_TYPES,
    SimConfig,
)
from kse.sim.generate import error_summary, format_summary, plot_error_histograms, simulate
from kse.sim.world import TraversalPlan, World, build_world

__all__ = [
    "CLASS_ID",
    "CLASS_NAMES",
    "CONDITIONS",
    "DEFAULT_CONFIG",
    "STRETCH_TYPES",
    "Camera",
    "SimConfig",
    "TraversalPlan",
    "World",
    "build_world",
    "error_summary",
    "format_summary",
    "plot_error_histograms",
    "simulate",
]
