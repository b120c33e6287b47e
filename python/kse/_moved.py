# SPDX-License-Identifier: Apache-2.0
"""Old module paths of kse 0.2, kept importable for one minor version.

kse 0.3 grouped the flat modules into packages by layer (docs/design.md, "Layers"). ``import
kse.metrics`` and ``from kse.dataset import Dataset`` still work: a meta-path finder hands out the
module at its new home (the same module object, so ``isinstance`` checks and monkeypatches agree)
and warns once with a DeprecationWarning naming the new path. The old paths go in 0.4.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

MOVED: dict[str, str] = {
    "kse._io": "kse.io.atomic",
    "kse._resume": "kse.io.resume",
    "kse.dataset": "kse.io.dataset",
    "kse.outputs": "kse.io.outputs",
    "kse.rosbag": "kse.io.rosbag",
    "kse.plotting": "kse.io.plotting",
    "kse.metrics": "kse.eval.metrics",
    "kse.evaluation": "kse.eval.measurement",
    "kse.model": "kse.net.model",
    "kse.train": "kse.net.train",
    "kse.checkpoint": "kse.net.checkpoint",
    "kse.predictor": "kse.net.predictor",
    "kse.calibration": "kse.net.recalibration",
    "kse.onnx_export": "kse.net.onnx",
    "kse.device": "kse.net.device",
    "kse.vapor": "kse.net.vapor",
    "kse.mixture_fit": "kse.net.mixture_fit",
    "kse.filters": "kse.track.filters",
    "kse.error_correlation": "kse.track.error_correlation",
    "kse.consistency": "kse.track.consistency",
    "kse.frontend.localize": "kse.app.localize",
    "kse.eval.run": "kse.app.evaluate",
    "kse.commands": "kse.cli",
}


def new_name(old: str) -> str | None:
    """The 0.3 home of a 0.2 module path (``kse.commands.track`` -> ``kse.cli.track``), or None."""
    if old in MOVED:
        return MOVED[old]
    if old.startswith("kse.commands."):
        leaf = old.removeprefix("kse.commands.")
        return "kse.app.nofix" if leaf == "_nofix" else f"kse.cli.{leaf}"
    return None


class _Alias(importlib.abc.Loader):
    def __init__(self, target: str) -> None:
        self.target = target

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        warnings.warn(
            f"{spec.name} moved to {self.target} in kse 0.3; the old path goes in 0.4",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(self.target)

    def exec_module(self, module: ModuleType) -> None:
        """The module ran at its new home already."""


class _MovedFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path: object = None, target: object = None):  # noqa: ANN201
        new = new_name(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _Alias(new))


def install() -> None:
    """Put the finder first on sys.meta_path (once)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _MovedFinder())
