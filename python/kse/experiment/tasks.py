# SPDX-License-Identifier: Apache-2.0
"""The experiment's tasks: plain functions ``fn(job, shared)`` that kse.experiment.engine runs
in this process (``--engine serial``) or as Ray tasks (``--engine ray``), the same functions
with the same inputs either way.

- ``train_task``: KSE-Net with one K and one training seed (kse experiment --seeds): trained,
  recalibrated and exported into that seed's folder (``seed_dir``); the state is the driver's
  to mark (it returns what to mark);
- ``row_task``: one Table I row of one seed, its filter runs on every evaluation drive.

Inside a task the CPU kernels and torch's thread count are the driver's (``task_numerics``):
KSE-Net's training pins its own thread count (kse.net.repro.TRAIN_THREADS unless ``threads``
names one), and what runs around it (the recalibration, the export) runs on the driver's.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from kse.experiment.steps import FitData, KseNetModel, Query
from kse.net.repro import PINNED_ENV

__all__ = ["Drive", "driver_numerics", "light_query", "row_task", "seed_dir", "train_task"]


def seed_dir(out: Path, seed: int, first: int) -> Path:
    """The folder of one training seed's models, predictions and Table I rows: the run's own
    folder for the first seed (the layout of a run without --seeds), ``seeds/seed<S>`` in it for
    the others."""
    return out if seed == first else out / "seeds" / f"seed{seed}"


def driver_numerics() -> dict[str, Any]:
    """What a task reproduces of this process: the CPU-kernel variables of kse.net.repro, the
    ATen CPU level in use and torch's intra-op thread count."""
    import torch

    return {
        "env": {k: os.environ.get(k) for k in PINNED_ENV},
        "aten": str(torch.backends.cpu.get_cpu_capability()),
        "threads": int(torch.get_num_threads()),
    }


@contextmanager
def task_numerics(numerics: dict[str, Any]) -> Iterator[None]:
    """Inside the block: the driver's CPU-kernel variables (set before this process's torch runs
    its first kernel, so that a fresh worker picks the driver's kernels) and its torch thread
    count; a worker whose ATen level still differs is an error, not a silent other result."""
    for k, v in numerics["env"].items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    import torch

    aten = str(torch.backends.cpu.get_cpu_capability())
    if aten != numerics["aten"]:
        raise RuntimeError(
            f"pid {os.getpid()}: torch runs the {aten} CPU kernels, the driver {numerics['aten']}:"
            " the results would differ (start the workers with the driver's environment, see "
            "kse.net.repro)"
        )
    was = torch.get_num_threads()
    torch.set_num_threads(int(numerics["threads"]))
    try:
        yield
    finally:
        torch.set_num_threads(was)


class TaskState:
    """What KseNetModel.fit needs of the experiment's State inside a task: nothing is done yet
    (the driver submits only what is not), and the marks are kept for the driver to write."""

    def __init__(self) -> None:
        self.marks: list[tuple[str, float, Any]] = []

    def done(self, step: str) -> bool:
        return False

    def mark(self, step: str, seconds: float, info: Any = None) -> None:
        self.marks.append((step, seconds, info))


@dataclass
class Drive:
    """What the tasks read of a Traversal (its keypoint matches stay with the driver)."""

    name: str
    condition: str
    t: np.ndarray
    fix_xy: np.ndarray | None
    gt_xy: np.ndarray | None

    def __len__(self) -> int:
        return int(self.t.shape[0])


def light_query(q: Query, rows: bool) -> Query:
    """q with a Drive for its traversal; its D_kpm rows and mask only with ``rows`` (the
    recalibration reads them, the filters do not)."""
    tr = Drive(q.tr.name, q.tr.condition, q.tr.t, q.tr.fix_xy, q.tr.gt_xy)
    none = np.empty(0, np.float32)
    return Query(cast(Any, tr), q.dkpm if rows else none, q.mask if rows else none, q.err,
                 q.n_kpm, q.refs)  # fmt: skip


def train_task(job: dict[str, Any], shared: dict[str, Any]) -> dict[str, Any]:
    """KSE-Net K = job["k"] with training seed job["seed"] into job["dir"] (resumed from its
    checkpoint there); shared: cfg, data (FitData: data_tr, data_va), calib (the held-out
    drives, light_query with rows), progress, numerics. Returns the state's mark."""
    with task_numerics(shared["numerics"]):
        st = TaskState()
        net = KseNetModel(job["k"], shared["cfg"], Path(job["dir"]), st, shared["progress"],
                          seed=job["seed"])  # fmt: skip
        data: FitData = shared["data"]
        net.fit(data, shared["calib"])
    step, seconds, info = st.marks[-1]
    return {"seed": job["seed"], "k": job["k"], "step": step, "seconds": seconds, "info": info}


def row_task(job: dict[str, Any], shared: dict[str, Any]) -> dict[str, Any]:
    """Table I row job["spec"] of seed job["seed"] on every evaluation drive; shared: cfg,
    eval_q (light_query), inputs[seed] (params and sigmas by (drive, mixture), corr), fixes
    (the models with fixes of their own, by (drive, mixture)), numerics. Returns the row's
    results by condition."""
    from kse.experiment.table import run_table

    inp = shared["inputs"][job["seed"]]
    params, sig, own = inp["params"], inp["sigmas"], shared["fixes"]

    def mixtures(q: Query, key: str) -> np.ndarray:
        return np.asarray(params[(q.tr.name, key)])

    def fixes(q: Query, key: str) -> np.ndarray:
        fix = own.get((q.tr.name, key), q.tr.fix_xy)
        assert fix is not None
        return np.asarray(fix)

    def sigmas(q: Query, key: str) -> np.ndarray:
        return np.asarray(sig[(q.tr.name, key)])

    with task_numerics(shared["numerics"]):
        table = run_table([job["spec"]], shared["eval_q"], mixtures, inp["corr"], shared["cfg"],
                          False, fixes, sigmas)  # fmt: skip
    return dict(table[0]["results"])
