# SPDX-License-Identifier: Apache-2.0
"""run_experiment: the steps of kse.experiment (STEPS, kse.experiment.pipeline) in order."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kse.experiment.config import ExperimentConfig
from kse.experiment.engine import make_map
from kse.experiment.pipeline import (
    Confidence,
    Fig3,
    Lookups,
    Models,
    Nets,
    Plots,
    Report,
    Run,
    SeedLookups,
    Step,
    Table,
    Vapor,
    World,
    forget_from,
    run_steps,
    step_index,
)
from kse.experiment.regime import regime_sigmas
from kse.experiment.report import (
    confidence_section,
    plot_consistency_panels,
    plot_fig3,
    plot_trajectories,
    write_report,
)
from kse.experiment.seeds import aggregate_seeds, seed_cells, seeds_note
from kse.experiment.steps import (
    ConstantCovariance,
    FitData,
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
    row_cells,
    row_key,
    table_csv,
    table_rows,
)
from kse.experiment.tasks import driver_numerics, light_query, row_task, seed_dir, train_task
from kse.experiment.vapor import VaporModel
from kse.io.atomic import write_json_atomic, write_text_atomic
from kse.io.dataset import Dataset, Traversal
from kse.net.repro import pin_cpu_kernels, record, training_numerics

__all__ = ["STEPS", "STEP_NAMES", "run_experiment"]


def _seed_rows(cfg: ExperimentConfig, vapor: bool, first: bool) -> list[tuple[int, dict[str, Any]]]:
    """(number, spec) of the Table I rows one seed runs: every row for the first seed, the
    KSE-Net rows (the ones that train) for the others."""
    rows = list(enumerate(table_rows(cfg, vapor=vapor), start=1))
    return rows if first else [(n, spec) for n, spec in rows if spec["mixture"].startswith("k")]


def _table_start(
    sdir: Path, state: State, rows: list[tuple[int, dict[str, Any]]], conditions: list[str],
    who: str,
) -> dict[int, dict[str, Any]]:  # fmt: skip
    """The rows of one seed's Table I already run, by number: table1.json's when its step is
    done, else those of an interrupted table in table1.partial.json (written after every row;
    rows are renumbered by the layout)."""
    path, partial = sdir / "table1.json", sdir / "table1.partial.json"
    if state.done("table1") and path.is_file():
        return {int(r["row"]): r for r in json.loads(path.read_text())}
    if not partial.is_file():
        return {}
    prev = {row_key(r): r["results"] for r in json.loads(partial.read_text())}
    log(f"Table I{who}: {len(prev)} rows from {partial.name}")
    return {
        n: {"row": n, **spec, "results": prev[row_key(spec)]}
        for n, spec in rows
        if set(prev.get(row_key(spec), ())) == set(conditions)
    }


def _row_inputs(
    rows: list[tuple[int, dict[str, Any]]], eval_q: list[Query], lookups: SeedLookups
) -> dict[str, Any]:
    """What row_task reads of one seed: the mixtures (and the per-regime sizes of the regime
    rows) of every evaluation drive by (drive, mixture), and the error correlations."""
    mixtures, corr, sigmas = lookups
    keys = sorted({spec["mixture"] for _, spec in rows})
    regime = sorted({spec["mixture"] for _, spec in rows if spec.get("error_model") == "regime"})
    return {
        "params": {(q.tr.name, k): mixtures(q, k) for q in eval_q for k in keys},
        "sigmas": {(q.tr.name, k): np.asarray(sigmas(q, k)) for q in eval_q for k in regime},
        "corr": corr,
    }


def _tables(
    cfg: ExperimentConfig, out: Path, seeds: list[int], states: dict[int, State],
    eval_q: list[Query], lookups: dict[int, SeedLookups], vapor: VaporModel | None,
    progress: bool, engine: Any,
) -> dict[int, list[dict[str, Any]]]:  # fmt: skip
    """Step table for every seed: the rows of Table I it runs (_seed_rows) as row_task jobs on the
    engine; each finished row goes to its seed's table1.partial.json at once, the finished
    table to table1.json (resumed when done)."""
    from tqdm import tqdm

    t0, first = time.time(), seeds[0]
    conditions = [q.tr.condition for q in eval_q]
    rows = {s: _seed_rows(cfg, vapor is not None, s == first) for s in seeds}
    dirs = {s: seed_dir(out, s, first) for s in seeds}
    done = {s: _table_start(dirs[s], states[s], rows[s], conditions,
                            "" if s == first else f" (seed {s})") for s in seeds}  # fmt: skip
    jobs: list[dict[str, Any]] = [
        {"seed": s, "row": n, "spec": spec}
        for s in seeds
        for n, spec in rows[s]
        if n not in done[s]
    ]
    todo = sorted({j["seed"] for j in jobs})
    shared = {
        "cfg": cfg,
        "eval_q": [light_query(q, rows=False) for q in eval_q],
        "inputs": {s: _row_inputs(rows[s], eval_q, lookups[s]) for s in todo},
        "fixes": {(q.tr.name, "vapor"): vapor.fixes(q) for q in eval_q} if vapor else {},
        "numerics": driver_numerics(),
    }
    bar = tqdm(total=len(jobs), desc="table I: filters", unit="row", disable=not progress)

    def finished(i: int, results: dict[str, Any]) -> None:
        s, n = jobs[i]["seed"], jobs[i]["row"]
        done[s][n] = {"row": n, **jobs[i]["spec"], "results": results}
        write_json_atomic(dirs[s] / "table1.partial.json", [done[s][m] for m in sorted(done[s])])
        bar.update(1)

    engine.map(row_task, jobs, shared, finished)
    bar.close()
    tables = {s: [done[s][n] for n, _ in rows[s]] for s in seeds}
    for s in seeds:
        if not (states[s].done("table1") and (dirs[s] / "table1.json").is_file()):
            write_json_atomic(dirs[s] / "table1.json", tables[s])
            (dirs[s] / "table1.partial.json").unlink(missing_ok=True)
            states[s].mark("table1", time.time() - t0)
    return tables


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


def _train(
    cfg: ExperimentConfig, data: FitData, val_q: list[Query], seeds: list[int], out: Path,
    states: dict[int, State], progress: bool, engine: Any,
) -> dict[int, list[KseNetModel]]:  # fmt: skip
    """Step train for every seed: KSE-Net per K (train_task jobs on the engine, each seed in its own
    folder, seed_dir), recalibrated on the held-out drives val_q; each seed's state is marked
    as each training ends. Returns the nets of every seed."""
    nets = {
        s: [KseNetModel(k, cfg, seed_dir(out, s, seeds[0]), states[s], progress, seed=s)
            for k in cfg.components]
        for s in seeds
    }  # fmt: skip
    jobs = [
        {"seed": s, "k": net.k, "dir": str(seed_dir(out, s, seeds[0]))}
        for s in seeds
        for net in nets[s]
        if not states[s].done(f"train_k{net.k}")
    ]
    shared = {
        "cfg": cfg,
        "data": FitData([], [], data.data_tr, data.data_va),
        "calib": [light_query(q, rows=True) for q in val_q],
        "progress": progress and engine.name == "serial",
        "numerics": driver_numerics(),
    }

    def finished(i: int, res: dict[str, Any]) -> None:
        states[res["seed"]].mark(res["step"], res["seconds"], res["info"])

    if jobs:  # the environment a training sets in its process (CUBLAS_WORKSPACE_CONFIG), also in
        # the driver when the trainings run elsewhere: summary.json's numerics record it
        with training_numerics(cfg.threads):
            pass
    engine.map(train_task, jobs, shared, finished)
    return nets


def _seed_lookups(
    cfg: ExperimentConfig, nets: dict[int, list[KseNetModel]], baselines: list[Any],
    vapor: VaporModel | None, fit_q: list[Query], out: Path,
) -> dict[int, SeedLookups]:  # fmt: skip
    """Step correlation per seed: the time correlation of the fix errors per uncertainty model and
    the correlated part's size per recalibration regime, on the held-out drives fit_q. Returns
    per seed (mixtures(q, method), corr, sigmas(q, method))."""
    seeds = list(nets)
    out_by: dict[int, SeedLookups] = {}
    for s in seeds:
        if s != seeds[0]:
            log(f"seed {s}: fix-error correlations of its KSE-Net")
        models: dict[str, UncertaintyModel] = {m.key: m for m in [*nets[s], *baselines]}
        mixtures, _ = _lookups(models, vapor)
        sdir = seed_dir(out, s, seeds[0])
        corr = error_correlations(fit_q, mixtures, cfg, sdir)
        sigmas = regime_sigmas(nets[s], fit_q, mixtures, corr, cfg, sdir)
        out_by[s] = (mixtures, corr, sigmas)
    return out_by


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
    seeds: dict[str, Any] | None = None,
) -> str:
    """Write table1.md (returned) and table1.csv; VAPOR's rows carry its own fixes' mean
    error per condition; ``seeds`` (aggregate_seeds' info): the KSE-Net cells as mean ± sd."""
    own = (
        {"vapor": {c: v["mean"] for c, v in vapor_info["fix_error"].items()}} if vapor_info else {}
    )
    cells = note = None
    if seeds is not None:
        cells, note = seed_cells(seeds, row_cells), seeds_note(seeds["seeds"])
    md = format_table(table, conditions, eval_q, const_cov, own, cells, note)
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
        "config": cfg.to_dict(),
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


def _seed_list(cfg: ExperimentConfig, seeds: int) -> list[int]:
    """The training seeds of ``seeds`` runs: cfg.seed, cfg.seed + 1, ..."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds: must be an integer >= 1, got {seeds!r}")
    return [cfg.seed + i for i in range(seeds)]


def _seed_states(
    cfg: ExperimentConfig, out: Path, state: State, seeds: list[int]
) -> dict[int, State]:
    """The state of every seed: the run's own for the first, its folder's for the others."""
    states = {seeds[0]: state}
    for s in seeds[1:]:
        sdir = seed_dir(out, s, seeds[0])
        sdir.mkdir(parents=True, exist_ok=True)
        states[s] = State(sdir, cfg)
    return states


def _seeds_info(
    info: dict[str, Any], out: Path, states: dict[int, State], lookups: dict[int, SeedLookups]
) -> dict[str, Any]:
    """summary.json's ``seeds`` (kse.experiment.seeds): the rows' statistics, and per seed its
    folder, each K's best epoch and validation NLL, and the error model its val drives chose."""
    seeds = list(states)
    folder = {str(s): seed_dir(out, s, seeds[0]).relative_to(out).as_posix() for s in seeds}
    training = {
        str(s): {
            k[len("train_") :]: {
                "best_epoch": v.get("best_epoch"),
                "best_val_nll": v.get("best_val_nll"),
            }
            for k, v in states[s].d["done"].items()
            if k.startswith("train_k") and isinstance(v, dict)
        }
        for s in seeds
    }
    chosen = {
        str(s): {k: c.get("error_model") for k, c in lookups[s][1].items() if k.startswith("k")}
        for s in seeds
    }
    return {**info, "folders": folder, "training": training, "error_model": chosen}


def _setup(
    cfg: ExperimentConfig, out: Path, state: State, progress: bool
) -> tuple[Path, Dataset, list[Traversal], list[Query], list[Query], list[Query]]:
    """The dataset (simulated unless given) and its training / evaluation / held-out queries."""
    ds_dir = Path(cfg.dataset) if cfg.dataset else out / "dataset"
    simulate_world(cfg, state, ds_dir, out, progress)
    ds = Dataset.open(ds_dir)
    refs = [ds.load(name) for name in ds.references()]
    length = cfg.train.model.len
    train_q = prepare(ds, "train", length, refs)
    eval_q = prepare(ds, "eval", length, refs)
    val_q = prepare(ds, "val", length, refs, required=False)  # held-out drives (recalibration)
    return ds_dir, ds, refs, train_q, eval_q, val_q


# ----------------------------------------------------------------------------------------------
# the steps (kse.experiment.pipeline): fn(run, *the artifacts of the steps it needs)


def simulate_step(run: Run) -> World:
    """The world (state.json: dataset) or the given dataset, its queries with their D_kpm and
    the training queries' train / validation split."""
    ds_dir, ds, refs, train_q, eval_q, val_q = _setup(run.cfg, run.out, run.state, run.progress)
    return World(ds_dir, ds, refs, train_q, eval_q, val_q, fit_data(train_q, run.cfg))


def train_step(run: Run, world: World) -> Nets:
    """KSE-Net per K and seed: trained (the best validation epoch), its post-hoc recalibration
    fitted on the held-out drives, exported (state.json: train_k<K>)."""
    return Nets(_train(run.cfg, world.data, world.val_q, run.seeds, run.out, run.states,
                       run.progress, run.engine))  # fmt: skip


def predict_step(run: Run, world: World, nets: Nets) -> Models:
    """Every net's mixtures of every query (state.json: predict, predictions.npz), the constant
    covariance and the n_kpm baseline."""
    queries = world.eval_q + world.train_q + world.val_q
    for s in run.seeds:
        predict_all(nets.by_seed[s], queries, run.states[s], run.seed_dir(s))
    const, nkpm = ConstantCovariance(), NkpmBaseline(run.cfg.nkpm_bins)
    const.fit(world.data)
    nkpm.fit(world.data)
    return Models(nets.by_seed, const, nkpm)


def vapor_step(run: Run, world: World) -> Vapor:
    """Table I's row 1, the VAPOR-style pose regressor (state.json: vapor_render, vapor_train,
    vapor_predict)."""
    return Vapor(_vapor(run.cfg, world.ds, world.refs, world.eval_q, run.out, run.state,
                        run.progress))  # fmt: skip


def correlation_step(run: Run, world: World, models: Models, vapor: Vapor) -> Lookups:
    """The time correlation of the fix errors per uncertainty model and the correlated part's
    size per recalibration regime, on the held-out drives (error_correlation.json)."""
    by_seed = _seed_lookups(run.cfg, models.nets, [models.const, models.nkpm], vapor.model,
                            world.fit_q, run.out)  # fmt: skip
    return Lookups(by_seed, run.seeds[0])


def fig3_step(run: Run, world: World, models: Models, vapor: Vapor, lookups: Lookups) -> Fig3:
    """Fig. 3, the measurement-level calibration (the first seed's KSE-Net)."""
    assert models.const.cov is not None
    raw = max(models.nets[run.seeds[0]], key=lambda n: n.k).raw_params
    return Fig3(plot_fig3(world.eval_q, lookups.mixtures, models.const.cov, run.cfg, run.out,
                          raw, vapor.model))  # fmt: skip


def table_step(run: Run, world: World, models: Models, vapor: Vapor, lookups: Lookups) -> Table:
    """Table I per seed (state.json: table1, table1.json; resumed row by row from
    table1.partial.json); several seeds: the mean ± sd of the KSE-Net rows; table1.md, .csv."""
    eval_q, seeds = world.eval_q, run.seeds
    tables = _tables(run.cfg, run.out, seeds, run.states, eval_q, lookups.by_seed, vapor.model,
                     run.progress, run.engine)  # fmt: skip
    table, info = tables[seeds[0]], None
    if len(seeds) > 1:
        table, info = aggregate_seeds(tables, seeds)
    vapor_info = _vapor_summary(vapor.model, table, eval_q)
    assert models.const.cov is not None
    md = _write_table1(run.out, table, world.conditions, eval_q, models.const.cov, vapor_info,
                       info)  # fmt: skip
    return Table(tables, table, info, vapor_info, md)


def confidence_step(run: Run, world: World, lookups: Lookups) -> Confidence:
    """The confidence scores of the fixes (kse.eval.confidence; SUE fitted on the held-out
    drives)."""
    return Confidence(confidence_section(world.eval_q, world.fit_q, lookups.mixtures, run.cfg,
                                         run.out))  # fmt: skip


def plots_step(run: Run, world: World, lookups: Lookups, table: Table) -> Plots:
    """The trajectory plots (the largest K) and the filter-consistency panels."""
    mixtures, corr, sigmas = lookups.by_seed[run.seeds[0]]
    kfig = max(run.cfg.components)
    traj = plot_trajectories(world.eval_q, mixtures, f"k{kfig}", run.cfg, run.out, corr, sigmas)
    consistency = plot_consistency_panels(table.table, world.eval_q, mixtures, corr, run.cfg,
                                          run.out, sigmas)  # fmt: skip
    return Plots(traj, consistency)


def report_step(
    run: Run, world: World, lookups: Lookups, fig3: Fig3, table: Table, confidence: Confidence,
    plots: Plots,
) -> Report:  # fmt: skip
    """summary.json and report.md."""
    summary = _summary(
        run.cfg, run.state, run.t_start, world.ds_dir, world.refs, world.eval_q, world.conditions,
        table.table, fig3.rows, lookups.corr, table.vapor, confidence.result, plots.trajectories,
        plots.consistency,
    )  # fmt: skip
    if table.seeds is not None:
        summary["seeds"] = _seeds_info(table.seeds, run.out, run.states, lookups.by_seed)
    write_json_atomic(run.out / "summary.json", summary)
    report = write_report(run.cfg, table.markdown, fig3.rows, plots.trajectories,
                          plots.consistency, run.state, world.ds, summary["recall"], table.vapor,
                          confidence.result)  # fmt: skip
    write_text_atomic(run.out / "report.md", report)
    return Report(summary)


def _step(fn: Callable[..., Any], needs: tuple[str, ...], output: type, **keep: Any) -> Step:
    """A Step named after fn (``<name>_step``), its doc fn's first sentence."""
    doc = (fn.__doc__ or "").split("\n\n")[0]
    return Step(fn.__name__.removesuffix("_step"), fn, needs, output, " ".join(doc.split()),
                **keep)  # fmt: skip


# The experiment's steps in order (docs/experiment.md, "Steps"); a step's markers and files are
# what it resumes from, and what `kse experiment --from STEP` drops.
STEPS: tuple[Step, ...] = (
    _step(simulate_step, (), World, markers=("dataset",)),
    _step(train_step, ("simulate",), Nets, markers=("train_k*",),
          files=("models/k*/checkpoint.pt", "models/k*/best.pt")),
    _step(predict_step, ("simulate", "train"), Models, markers=("predict",)),
    _step(vapor_step, ("simulate",), Vapor, markers=("vapor_*",)),
    _step(correlation_step, ("simulate", "predict", "vapor"), Lookups,
          files=("error_correlation.json",)),
    _step(fig3_step, ("simulate", "predict", "vapor", "correlation"), Fig3),
    _step(table_step, ("simulate", "predict", "vapor", "correlation"), Table, markers=("table1",),
          files=("table1.json", "table1.partial.json")),
    _step(confidence_step, ("simulate", "correlation"), Confidence),
    _step(plots_step, ("simulate", "correlation", "table"), Plots),
    _step(report_step, ("simulate", "correlation", "fig3", "table", "confidence", "plots"),
          Report),
)  # fmt: skip
STEP_NAMES = tuple(s.name for s in STEPS)


def run_experiment(
    cfg: ExperimentConfig, out_dir: str | os.PathLike[str], progress: bool = True,
    seeds: int = 1, engine: str = "serial", address: str | None = None,
    rerun_from: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Run (or resume) the experiment into out_dir: every step of STEPS in order; returns the
    summary written to out_dir/summary.json (Table I rows, calibration coverage, file paths,
    wall time). seeds: train KSE-Net with this many training seeds (cfg.seed, cfg.seed + 1, ...)
    and report Table I's KSE-Net cells as mean ± sd over them (kse.experiment.seeds); engine:
    "serial" or "ray" (at ``address``), where the trainings and Table I's rows run
    (kse.experiment.engine; the results are the same). rerun_from: a step's name: on the run
    already in out_dir, run that step and every step after it again (their markers and files
    dropped, kse.experiment.pipeline.forget_from); the steps before it resume."""
    pin_cpu_kernels()  # applies when torch is not loaded yet (kse.net.repro)
    import torch

    cfg.validate()
    seed_list = _seed_list(cfg, seeds)
    out = Path(out_dir)
    if rerun_from is not None:
        step_index(STEPS, rerun_from)
        if not (out / "state.json").is_file():
            raise ValueError(f"--from {rerun_from}: {out} holds no run (no state.json) to rerun")
    out.mkdir(parents=True, exist_ok=True)
    state = State(out, cfg)
    t_start = time.time()
    torch.set_num_threads(cfg.threads or max(1, os.cpu_count() or 1))
    tasks = make_map(engine, address)  # ray is imported here, and only for engine "ray"
    try:
        states = _seed_states(cfg, out, state, seed_list)
        run = Run(cfg, out, seed_list, states, progress, tasks, t_start)
        if rerun_from is not None:
            forget_from(run, STEPS, rerun_from)
        report: Report = run_steps(run, STEPS)["report"]
        return report.summary
    finally:
        tasks.close()
