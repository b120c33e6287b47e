# SPDX-License-Identifier: Apache-2.0
"""The paper's experiment end to end (§IV, Table I, Fig. 3) on a kse dataset.

Named steps (``STEPS``, kse.experiment.pipeline), each a function of the artifacts of the steps
before it, each resumable from what it keeps in ``<out>``: its done-markers in
``<out>/state.json`` and its files, so that an interrupted run resumes where it stopped
(``kse experiment CONFIG --out DIR`` again, or ``kse demo`` again) and ``--from STEP`` runs one
step and those after it again on a finished run:

1. ``simulate``    simulate the world (kse.sim; marker ``dataset``) unless a dataset folder is
                   given; the queries with their D_kpm, the training queries' validation split;
2. ``train``       KSE-Net with each K on the training queries (a validation split of them picks
                   the best epoch), its post-hoc recalibration fitted on the held-out drives,
                   exported to TorchScript (``train_k<K>``);
3. ``predict``     the error mixtures of every query (``predict``), the constant covariance
                   (tuned on the validation split) and the per-condition n_kpm model of
                   [chen2023] (fitted on the training traversal of that condition);
4. ``vapor``       Table I's row 1, the VAPOR-style pose regressor (kse.net.vapor): render the
                   references and evaluation queries at low resolution, train on the references'
                   images only, predict each evaluation image's fix and K = 3 mixture
                   (``vapor_render``, ``vapor_train``, ``vapor_predict``);
5. ``correlation`` the fix errors' time correlation per uncertainty model and the correlated
                   part per recalibration regime, on the held-out drives
                   (error_correlation.json);
6. ``fig3``        measurement-level calibration histograms, one row per uncertainty model;
7. ``table``       every row of Table I (``table1``): VAPOR with the GSF (no gating), the n_kpm
                   baseline with SPF at gating 0 / 1 % / 2.5 %, and for each K: SPF, GSF at 0;
                   SPF, SPF with GM gating, GSF at 1 % and 2.5 %; then the correlated-error rows;
8. ``confidence``  the confidence scores of the fixes (kse.eval.confidence);
9. ``plots``       trajectory plots with uncertainty ellipses, the filter-consistency panels;
10. ``report``     summary.json and report.md linking it all.

Evaluation reports numbers as measured: nothing is tuned on the evaluation traversals.

Modules: ``config`` (ExperimentConfig with its sections, train: kse.net.train.TrainConfig and
vapor_config: kse.net.vapor.VaporConfig, and the profiles), ``pipeline`` (Step, the artifacts,
run_steps, forget_from), ``steps`` (state, data, the uncertainty models that follow
``UncertaintyModel``, the fix-error correlation), ``vapor`` (VaporModel: row 1, the one model
with fixes of its own), ``table`` (Table I's layout as data, its filter runs and renderings),
``report`` (figures, report.md), ``seeds`` (Table I over several KSE-Net training seeds: mean ±
sd), ``tasks`` (the trainings and Table I's rows as plain task functions), ``engine`` (where
they run: serial or Ray) and ``run`` (the step functions, STEPS, run_experiment); the metrics
themselves live in kse.eval.metrics.

``run_experiment(cfg, out, seeds=N, engine="ray")`` (``kse experiment --seeds N --engine ray``):
KSE-Net trained with N training seeds, each in its own folder (the first in ``out``, the others
in ``out/seeds/seed<S>``), the trainings and rows as Ray tasks (docs/experiment.md, "Several
training seeds").
"""

from kse.experiment.config import CONFIG_DIR, PROFILES, ExperimentConfig
from kse.experiment.pipeline import Step
from kse.experiment.run import STEP_NAMES, STEPS, run_experiment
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
    "STEPS",
    "STEP_NAMES",
    "TABLE_SECTIONS",
    "ConstantCovariance",
    "ExperimentConfig",
    "FitData",
    "KseNetModel",
    "NkpmBaseline",
    "RowTemplate",
    "Section",
    "Step",
    "UncertaintyModel",
    "VaporModel",
    "table_rows",
    "track_config",
    "format_table",
    "recommended_spec",
    "run_experiment",
]
