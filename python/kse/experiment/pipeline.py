# SPDX-License-Identifier: Apache-2.0
"""The experiment as named steps with typed artifacts (docs/experiment.md, "Steps").

A ``Step`` is a function ``fn(run, *artifacts)``: ``run`` (a ``Run``) holds what every step
reads (the config, the folder, the training seeds and their states, the engine), the artifacts
are the outputs of the steps it ``needs``, in that order; it returns its own artifact, an
instance of ``output`` (the small dataclasses below). kse.experiment.run.STEPS lists the
experiment's steps in order and ``run_steps`` runs them.

A step resumes from what it keeps in the run folder: its done-markers in state.json
(``markers``, fnmatch patterns, in every seed's state) and its files (``files``, globs in every
seed's folder); a step without either (the figures, the report) runs every time.
``forget_from(run, steps, name)`` drops the markers and files of step ``name`` and of every step
after it, so that the next run_steps runs those again and resumes the ones before
(``kse experiment --from STEP``).
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kse.experiment.config import ExperimentConfig
from kse.experiment.steps import (
    ConstantCovariance,
    FitData,
    KseNetModel,
    NkpmBaseline,
    Query,
    State,
    log,
)
from kse.experiment.tasks import seed_dir
from kse.experiment.vapor import VaporModel
from kse.io.dataset import Dataset, Traversal

__all__ = [
    "Confidence",
    "Fig3",
    "Lookups",
    "Models",
    "Nets",
    "Plots",
    "Report",
    "Run",
    "SeedLookups",
    "Step",
    "Table",
    "Vapor",
    "World",
    "forget_from",
    "run_steps",
    "step_index",
]

# one seed's (mixtures(q, method), error correlations, sigmas(q, method))
SeedLookups = tuple[Callable[[Query, str], np.ndarray], dict[str, Any], Any]


@dataclass
class Run:
    """What every step reads: the config, the run folder, the training seeds (the first is the
    run's own, kse experiment --seeds) with their states, progress bars, the engine of the tasks
    (kse.experiment.engine) and the start time (summary.json's wall time)."""

    cfg: ExperimentConfig
    out: Path
    seeds: list[int]
    states: dict[int, State]
    progress: bool
    engine: Any
    t_start: float

    @property
    def state(self) -> State:
        """The run's own state (the first seed's)."""
        return self.states[self.seeds[0]]

    def seed_dir(self, seed: int) -> Path:
        """The folder of one training seed (kse.experiment.tasks.seed_dir)."""
        return seed_dir(self.out, seed, self.seeds[0])


@dataclass
class World:
    """simulate: the dataset (simulated unless given) and its queries: training, evaluation and
    held-out ("val") drives, with the training queries' train / validation split."""

    ds_dir: Path
    ds: Dataset
    refs: list[Traversal]
    train_q: list[Query]
    eval_q: list[Query]
    val_q: list[Query]
    data: FitData

    @property
    def conditions(self) -> list[str]:
        return [q.tr.condition for q in self.eval_q]

    @property
    def fit_q(self) -> list[Query]:
        """The drives the fix-error models are fitted on: the held-out ones, else the training
        drives."""
        return self.val_q or self.train_q


@dataclass
class Nets:
    """train: KSE-Net per K of every seed, trained, recalibrated and exported."""

    by_seed: dict[int, list[KseNetModel]]


@dataclass
class Models:
    """predict: the uncertainty models with their mixtures: KSE-Net's predictions of every
    query loaded into the nets, the constant covariance and the n_kpm baseline."""

    nets: dict[int, list[KseNetModel]]
    const: ConstantCovariance
    nkpm: NkpmBaseline


@dataclass
class Vapor:
    """vapor: Table I's row 1, or None (vapor off, or a dataset kse.sim did not write)."""

    model: VaporModel | None


@dataclass
class Lookups:
    """correlation: per seed, a query's mixtures by method, the fix-error correlations and the
    per-regime sizes."""

    by_seed: dict[int, SeedLookups]
    first: int

    @property
    def mixtures(self) -> Callable[[Query, str], np.ndarray]:
        return self.by_seed[self.first][0]

    @property
    def corr(self) -> dict[str, Any]:
        return self.by_seed[self.first][1]

    @property
    def sigmas(self) -> Any:
        return self.by_seed[self.first][2]


@dataclass
class Fig3:
    """fig3: the coverage rows of Fig. 3 (fig3_calibration.png, fig3_coverage.csv)."""

    rows: list[dict[str, Any]]


@dataclass
class Table:
    """table: Table I per seed, the run's (several seeds: the means), their statistics
    (aggregate_seeds' info, or None), VAPOR's summary and table1.md's text."""

    tables: dict[int, list[dict[str, Any]]]
    table: list[dict[str, Any]]
    seeds: dict[str, Any] | None
    vapor: dict[str, Any] | None
    markdown: str


@dataclass
class Confidence:
    """confidence: the confidence scores of the fixes (confidence.json / .md)."""

    result: dict[str, Any]


@dataclass
class Plots:
    """plots: the trajectory and filter-consistency figures (file names)."""

    trajectories: list[str]
    consistency: list[str]


@dataclass
class Report:
    """report: summary.json's contents (report.md written beside it)."""

    summary: dict[str, Any]


@dataclass(frozen=True)
class Step:
    """One named step: ``fn(run, *[the artifacts of needs])`` returns an ``output``; what it
    keeps in the run folder: ``markers`` (state.json done-markers, fnmatch patterns) and
    ``files`` (globs in every seed's folder)."""

    name: str
    fn: Callable[..., Any]
    needs: tuple[str, ...]
    output: type
    doc: str
    markers: tuple[str, ...] = ()
    files: tuple[str, ...] = field(default=())


def run_steps(run: Run, steps: Sequence[Step]) -> dict[str, Any]:
    """Every step in order, each on the artifacts of the steps it needs; returns the artifacts
    by step name."""
    artifacts: dict[str, Any] = {}
    for step in steps:
        missing = [n for n in step.needs if n not in artifacts]
        if missing:
            raise ValueError(f"step {step.name!r}: needs {missing}, which run after it or not")
        got = step.fn(run, *(artifacts[n] for n in step.needs))
        if not isinstance(got, step.output):
            raise TypeError(f"step {step.name!r}: returned {type(got).__name__}, "
                            f"not {step.output.__name__}")  # fmt: skip
        artifacts[step.name] = got
    return artifacts


def step_index(steps: Sequence[Step], name: str) -> int:
    """The position of step ``name``; a ValueError listing the steps for another name."""
    names = [s.name for s in steps]
    if name not in names:
        raise ValueError(f"no step {name!r}: the steps are {', '.join(names)}")
    return names.index(name)


def forget_from(run: Run, steps: Sequence[Step], name: str) -> list[str]:
    """Drop the done-markers and files of step ``name`` and of every step after it, in every
    seed's state and folder, so that they run again; returns what was dropped (logged)."""
    gone: list[str] = []
    for step in steps[step_index(steps, name) :]:
        for s in run.seeds:
            state, sdir = run.states[s], run.seed_dir(s)
            where = "" if s == run.seeds[0] else f" (seed {s})"
            marks = [m for m in state.d["done"] if any(fnmatch.fnmatch(m, p) for p in step.markers)]
            gone += [f"{step.name}: {m}{where}" for m in state.forget(marks)]
            for pattern in step.files:
                for path in sorted(sdir.glob(pattern)):
                    if path.is_file():
                        path.unlink()
                        gone.append(f"{step.name}: {path.relative_to(run.out).as_posix()}")
    log(f"--from {name}: runs again {', '.join(s.name for s in steps[step_index(steps, name):])}"
        + (f" (dropped {'; '.join(gone)})" if gone else ""))  # fmt: skip
    return gone
