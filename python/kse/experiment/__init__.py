# SPDX-License-Identifier: Apache-2.0
"""The paper's experiment end to end (§IV, Table I, Fig. 3) on a kse dataset.

Steps, each checkpointed in ``<out>/state.json`` so that an interrupted run resumes where it
stopped (``kse experiment CONFIG --out DIR`` again, or ``kse demo`` again):

1. ``dataset``   simulate the world (kse.sim) unless a dataset folder is given;
2. ``train_k*``  train KSE-Net with each K on the training queries (a validation split of them
                 picks the best epoch) and export it to TorchScript;
3. ``predict``   predict the error mixtures of every evaluation query;
4. ``baselines`` constant covariance (tuned on the validation split) and the per-condition
                 n_kpm model of [chen2023] (fitted on the training traversal of that condition);
   ``vapor_*``   Table I's row 1, the VAPOR-style pose regressor (kse.net.vapor): render the
                 references and evaluation queries at low resolution, train on the references'
                 images only, predict each evaluation image's fix and K = 3 mixture;
5. ``fig3``      measurement-level calibration histograms, one row per uncertainty model;
6. ``table1``    every row of Table I: VAPOR with the GSF (no gating), the n_kpm baseline with
                 SPF at gating 0 / 1 % / 2.5 %, and
                 for each K: SPF, GSF at 0; SPF, SPF with GM gating, GSF at 1 % and 2.5 %;
7. ``report``    trajectory plots with uncertainty ellipses and report.md linking it all.

Evaluation reports numbers as measured: nothing is tuned on the evaluation traversals.

Modules: ``config`` (ExperimentConfig and the profiles), ``steps`` (state, data, the
uncertainty models that follow ``UncertaintyModel``, the fix-error correlation), ``vapor``
(VaporModel: row 1, the one model with fixes of its own), ``table``
(Table I's layout as data, its filter runs and renderings), ``report`` (figures, report.md),
``seeds`` (Table I over several KSE-Net training seeds: mean ± sd), ``tasks`` (the trainings and
Table I's rows as plain task functions), ``engine`` (where they run: serial or Ray) and ``run``
(run_experiment); the metrics themselves live in kse.eval.metrics.

``run_experiment(cfg, out, seeds=N, engine="ray")`` (``kse experiment --seeds N --engine ray``):
KSE-Net trained with N training seeds, each in its own folder (the first in ``out``, the others
in ``out/seeds/seed<S>``), the trainings and rows as Ray tasks (docs/experiment.md, "Several
training seeds").
"""

from kse.experiment.config import CONFIG_DIR, PROFILES, ExperimentConfig
from kse.experiment.run import run_experiment
from kse.experiment.steps import (
    ConstantCovariance,
    FitData,
    KseNetModel,
    NkpmBaseline,
    UncertaintyModel,
)
from kse.experiment.table import (
    RECOMMENDED,
    TABLE_SECTIONS,
    RowTemplate,
    Section,
    format_table,
    recommended_spec,
    table_rows,
    track_config,
)
from kse.experiment.vapor import VaporModel

__all__ = [
    "CONFIG_DIR",
    "PROFILES",
    "RECOMMENDED",
    "TABLE_SECTIONS",
    "ConstantCovariance",
    "ExperimentConfig",
    "FitData",
    "KseNetModel",
    "NkpmBaseline",
    "RowTemplate",
    "Section",
    "UncertaintyModel",
    "VaporModel",
    "table_rows",
    "track_config",
    "format_table",
    "recommended_spec",
    "run_experiment",
]
