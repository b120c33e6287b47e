# SPDX-License-Identifier: Apache-2.0
"""run_experiment: the steps of kse.experiment in order (see the package doc)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from kse.experiment.config import ExperimentConfig
from kse.experiment.regime import regime_sigmas
from kse.experiment.report import (
    confidence_section,
    plot_consistency_panels,
    plot_fig3,
    plot_trajectories,
    write_report,
)
from kse.experiment.steps import (
    ConstantCovariance,
    KseNetModel,
    NkpmBaseline,
    Query,
    State,
    UncertaintyModel,
    error_correlations,
    fit_data,
    log,
    predict_all,
    prepare,
    simulate_world,
)
from kse.experiment.table import (
    format_table,
    recommended_row,
    row_key,
    run_table,
    table_csv,
    table_rows,
)
from kse.experiment.vapor import VaporModel
from kse.io.atomic import write_json_atomic, write_text_atomic
from kse.io.dataset import Dataset, Traversal
from kse.net.repro import pin_cpu_kernels, record

__all__ = ["run_experiment"]


def _table1(
    eval_q: list[Query],
    mixtures: Any,
    corr: dict[str, Any],
    cfg: ExperimentConfig,
    state: State,
    out: Path,
    progress: bool,
    fixes: Any = None,
    vapor: bool = False,
    sigmas: Any = None,
) -> list[dict[str, Any]]:
    """Step 6: every row of Table I (table1.json; resumed when done)."""
    table_path = out / "table1.json"
    if state.done("table1") and table_path.is_file():
        return list(json.loads(table_path.read_text()))
    t0 = time.time()
    rows = table_rows(cfg, vapor=vapor)
    # rows of an interrupted table (written after every row) are not run again
    partial = out / "table1.partial.json"
    done = {}
    if partial.is_file():
        done = {row_key(r): r["results"] for r in json.loads(partial.read_text())}
        log(f"Table I: {len(done)} rows from {partial.name}")
    table = run_table(
        rows, eval_q, mixtures, corr, cfg, progress, fixes, sigmas, done,
        on_row=lambda t: write_json_atomic(partial, t),
    )  # fmt: skip
    write_json_atomic(table_path, table)
    partial.unlink(missing_ok=True)
    state.mark("table1", time.time() - t0)
    return table


def _recall(refs: list[Traversal], eval_q: list[Query]) -> dict[str, Any]:
    """Recall@N of the global retrieval at 25 / 10 m per evaluation drive (kse.frontend.recall),
    against every reference's label; {} when the dataset keeps no candidates."""
    from kse.frontend.recall import recall_at_n_xy

    if not refs or any(r.gps_xy is None for r in refs):
        return {}
    ref_xy = np.concatenate([r.gps_xy for r in refs if r.gps_xy is not None])
    return {
        q.tr.condition: recall_at_n_xy(q.tr.cand_xy, ref_xy, q.tr.gt_xy)
        for q in eval_q
        if q.tr.cand_xy is not None
    }


def _vapor(
    cfg: ExperimentConfig,
    ds: Dataset,
    refs: list[Traversal],
    eval_q: list[Query],
    out: Path,
    state: State,
    progress: bool,
) -> VaporModel | None:
    """Table I's row 1: the VAPOR-style pose regressor, trained on the reference drives'
    low-resolution renders (so only on a dataset kse.sim wrote) with generators of its own
    (kse.experiment.vapor); None when ``vapor`` is off or the dataset is not simulated."""
    if not cfg.vapor:
        return None
    if ds.manifest.get("meta", {}).get("generator") != "kse.sim":
        log("VAPOR (row 1) skipped: it renders the simulated world, and this dataset is not one")
        return None
    vapor = VaporModel(cfg, out, state, progress)
    vapor.run(ds, refs, eval_q)
    return vapor


def _vapor_summary(
    vapor: VaporModel | None, table: list[dict[str, Any]], eval_q: list[Query]
) -> dict[str, Any] | None:
    """summary.json's "vapor": its fixes' error per condition, its rows, its config."""
    if vapor is None:
        return None
    return {
        "fix_error": vapor.fix_error_summary(eval_q),
        "rows": [r["row"] for r in table if r["mixture"] == "vapor"],
        "config": vapor.vcfg.to_dict(),
    }


def _uncertainty_models(
    cfg: ExperimentConfig,
    data: Any,
    val_q: list[Query],
    queries: list[Query],
    out: Path,
    state: State,
    progress: bool,
) -> tuple[list[KseNetModel], ConstantCovariance, dict[str, UncertaintyModel]]:
    """Steps 2.-4.: KSE-Net per K (trained, recalibrated on the held-out drives val_q, then
    predicted on all queries in one step), the constant covariance and the n_kpm baseline.
    Returns the nets, the constant covariance and every model by its key."""
    nets = [KseNetModel(k, cfg, out, state, progress) for k in cfg.components]
    for net in nets:
        net.fit(data, val_q)
    predict_all(nets, queries, state, out)
    const, nkpm = ConstantCovariance(), NkpmBaseline(cfg.nkpm_bins)
    every: list[UncertaintyModel] = [*nets, const, nkpm]
    models = {m.key: m for m in every}
    const.fit(data)
    nkpm.fit(data)
    return nets, const, models


def _lookups(
    models: dict[str, UncertaintyModel], vapor: VaporModel | None
) -> tuple[Callable[[Query, str], np.ndarray], Callable[[Query, str], np.ndarray]]:
    """(mixtures, fixes): a query's mixtures and its fixes by method; method "vapor" gives
    VAPOR's own when it ran, the others the dataset's fixes."""

    def mixtures(q: Query, method: str) -> np.ndarray:
        if method == "vapor" and vapor is not None:
            return vapor.params(q)
        return models[method].params(q)

    def fixes(q: Query, method: str) -> np.ndarray:
        if method == "vapor" and vapor is not None:
            return vapor.fixes(q)
        assert q.tr.fix_xy is not None
        return q.tr.fix_xy

    return mixtures, fixes


def _write_table1(
    out: Path,
    table: list[dict[str, Any]],
    conditions: list[str],
    eval_q: list[Query],
    const_cov: np.ndarray,
    vapor_info: dict[str, Any] | None,
) -> str:
    """Write table1.md (returned) and table1.csv; VAPOR's rows carry its own fixes' mean
    error per condition."""
    own = (
        {"vapor": {c: v["mean"] for c, v in vapor_info["fix_error"].items()}} if vapor_info else {}
    )
    md = format_table(table, conditions, eval_q, const_cov, own)
    write_text_atomic(out / "table1.md", md)
    write_text_atomic(out / "table1.csv", table_csv(table, conditions))
    return md


def _summary(
    cfg: ExperimentConfig, state: State, t_start: float, ds_dir: Path, refs: list[Traversal],
    eval_q: list[Query], conditions: list[str], table: list[dict[str, Any]],
    calib_rows: list[dict[str, Any]], corr: dict[str, Any], vapor_info: dict[str, Any] | None,
    confidence: dict[str, Any], traj: list[str], consistency: list[str],
) -> dict[str, Any]:  # fmt: skip
    """summary.json's contents: the config, Recall@N, Table I, Fig. 3's coverage, the error
    correlations, the recommended row, VAPOR, the confidence scores, the figures, the step
    timings and the wall time since t_start."""
    return {
        "config": asdict(cfg),
        "recall": _recall(refs, eval_q),
        "conditions": conditions,
        "table1": table,
        "calibration": calib_rows,
        "error_correlation": corr,
        "recommended_row": recommended_row(table, corr),
        "vapor": vapor_info,
        "confidence": {k: v for k, v in confidence.items() if k != "markdown"},
        "figures": {
            "fig3": "fig3_calibration.png",
            "trajectories": traj,
            "consistency": consistency,
        },
        "timings": state.d["timings"],
        "wall_s": round(time.time() - t_start, 1),
        "dataset": str(ds_dir),
        "numerics": record(cfg.threads),  # kse.net.repro: versions, CPU kernels, threads
    }


def run_experiment(
    cfg: ExperimentConfig, out_dir: str | os.PathLike[str], progress: bool = True
) -> dict[str, Any]:
    """Run (or resume) the experiment into out_dir; returns the summary written to
    out_dir/summary.json (Table I rows, calibration coverage, file paths, wall time)."""
    pin_cpu_kernels()  # applies when torch is not loaded yet (kse.net.repro)
    import torch

    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = State(out, cfg)
    t_start = time.time()
    torch.set_num_threads(cfg.threads or max(1, os.cpu_count() or 1))

    # 1. dataset, and the training / evaluation queries
    ds_dir = Path(cfg.dataset) if cfg.dataset else out / "dataset"
    simulate_world(cfg, state, ds_dir, out, progress)
    ds = Dataset.open(ds_dir)
    refs = [ds.load(name) for name in ds.references()]
    train_q = prepare(ds, "train", cfg.len, refs)
    eval_q = prepare(ds, "eval", cfg.len, refs)
    val_q = prepare(ds, "val", cfg.len, refs, required=False)  # held-out drives (recalibration)
    conditions = [q.tr.condition for q in eval_q]
    data = fit_data(train_q, cfg)

    # 2.-4. the uncertainty models
    queries = eval_q + train_q + val_q
    nets, const, models = _uncertainty_models(cfg, data, val_q, queries, out, state, progress)

    # 4a. Table I's row 1: the VAPOR-style pose regressor (fixes of its own)
    vapor = _vapor(cfg, ds, refs, eval_q, out, state, progress)
    mixtures, fixes = _lookups(models, vapor)

    # 4b.-c. time correlation of the fix errors per uncertainty model, and the correlated part's
    # size per recalibration regime, on the held-out drives (the training drives without them)
    corr = error_correlations(val_q or train_q, mixtures, cfg, out)
    sigmas = regime_sigmas(nets, val_q or train_q, mixtures, corr, cfg, out)

    # 5. Fig. 3
    assert const.cov is not None
    raw = max(nets, key=lambda n: n.k).raw_params
    calib_rows = plot_fig3(eval_q, mixtures, const.cov, cfg, out, raw, vapor)
    # 6. Table I
    table = _table1(
        eval_q, mixtures, corr, cfg, state, out, progress, fixes, vapor is not None, sigmas
    )
    vapor_info = _vapor_summary(vapor, table, eval_q)
    md = _write_table1(out, table, conditions, eval_q, const.cov, vapor_info)
    confidence = confidence_section(eval_q, val_q or train_q, mixtures, cfg, out)  # kse.eval
    # 7. trajectories + report
    kfig = max(cfg.components)
    traj = plot_trajectories(eval_q, mixtures, f"k{kfig}", cfg, out, corr, sigmas)
    consistency = plot_consistency_panels(table, eval_q, mixtures, corr, cfg, out, sigmas)
    summary = _summary(
        cfg, state, t_start, ds_dir, refs, eval_q, conditions, table, calib_rows, corr,
        vapor_info, confidence, traj, consistency,
    )  # fmt: skip
    write_json_atomic(out / "summary.json", summary)
    report = write_report(cfg, md, calib_rows, traj, consistency, state, ds, summary["recall"],
                     vapor_info, confidence)  # fmt: skip
    write_text_atomic(out / "report.md", report)
    return summary
