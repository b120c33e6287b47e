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
5. ``fig3``      measurement-level calibration histograms, one row per uncertainty model;
6. ``table1``    every row of Table I: n_kpm baseline with SPF at gating 0 / 1 % / 2.5 %, and
                 for each K: SPF, GSF at 0; SPF, SPF with GM gating, GSF at 1 % and 2.5 %;
7. ``report``    trajectory plots with uncertainty ellipses and report.md linking it all.

Evaluation reports numbers as measured: nothing is tuned on the evaluation traversals.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kse import _core
from kse import evaluation as ev
from kse.dataset import Dataset, Traversal, atomic_path, write_json_atomic

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
PROFILES = ("quick", "demo", "paper")


@dataclass
class ExperimentConfig:
    """Every knob of an experiment; JSON files in kse/configs/experiment.json give the profiles."""

    name: str = "demo"
    seed: int = 0
    sim_profile: str = "demo"  # profile of the simulator's config (kse.sim.SimConfig.load)
    sim_config: str | None = None  # a simulator JSON; None = the built-in default
    dataset: str | None = None  # an existing dataset folder instead of simulating
    components: list[int] = field(default_factory=lambda: [1, 3])
    len: int = 256  # D_kpm rows (Len)
    epochs: int = 80
    batch_size: int = 16
    lr: float = 1e-3
    lambda_reg: float = 5e-4
    grad_clip: float = 0.0  # KSE-Net training: clip the gradient norm (0 = off, the paper)
    point_widths: list[int] | None = None  # KSE-Net per-row MLP widths (None = default)
    val_fraction: float = 0.15  # of the training queries, for best-epoch and constant cov
    levels: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.025])
    nkpm_bins: int = 10
    track: dict[str, Any] = field(default_factory=dict)  # kse.TrackConfig overrides
    plot_every: int = 10  # ellipse every n-th step in trajectory plots

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        profile: str = "demo",
        overrides: dict[str, Any] | None = None,
    ) -> ExperimentConfig:
        """A config file holds {"base": {...}, "profiles": {"quick": {...}, ...}}; the profile's
        entries override the base, then ``overrides``."""
        p = Path(path) if path is not None else CONFIG_DIR / "experiment.json"
        if not p.is_file():
            raise FileNotFoundError(f"experiment config not found: {p}")
        raw = json.loads(p.read_text())
        profiles = raw.get("profiles", {})
        if profile not in profiles:
            raise ValueError(f"profile must be one of {sorted(profiles)}, got {profile!r}")
        merged = {**raw.get("base", {}), **profiles[profile], **(overrides or {})}
        merged.setdefault("name", profile)
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(merged) - known)
        if unknown:
            raise ValueError(f"{p}: unknown experiment keys {unknown}")
        cfg = cls(**merged)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if not self.components or any(k < 1 for k in self.components):
            raise ValueError(f"components must be positive integers, got {self.components}")
        if any(not 0 <= lv < 1 for lv in self.levels):
            raise ValueError(f"levels must lie in [0, 1), got {self.levels}")
        if self.epochs < 1 or self.len < 1 or self.batch_size < 1:
            raise ValueError("epochs, len and batch_size must be >= 1")
        if not 0 < self.val_fraction < 0.5:
            raise ValueError(f"val_fraction must lie in (0, 0.5), got {self.val_fraction}")


# ----------------------------------------------------------------------------------------------
# state / checkpointing


class _State:
    def __init__(self, out: Path, cfg: ExperimentConfig) -> None:
        self.path = out / "state.json"
        cfg_d = asdict(cfg)
        if self.path.is_file():
            self.d = json.loads(self.path.read_text())
            if self.d.get("config") != cfg_d:
                raise ValueError(
                    f"{out} holds an experiment with another config; "
                    "use a fresh --out folder (or delete it)"
                )
        else:
            self.d = {"config": cfg_d, "done": {}, "timings": {}}
            write_json_atomic(self.path, self.d)

    def done(self, step: str) -> bool:
        return step in self.d["done"]

    def mark(self, step: str, seconds: float, info: Any = None) -> None:
        self.d["done"][step] = info if info is not None else True
        self.d["timings"][step] = round(seconds, 2)
        write_json_atomic(self.path, self.d)


def _log(msg: str) -> None:
    print(f"[kse experiment] {msg}", flush=True)


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    tmp = atomic_path(path)
    savez: Any = np.savez  # numpy's stub types **kwds as its allow_pickle flag
    with open(tmp, "wb") as f:
        savez(f, **arrays)
    os.replace(tmp, path)


def _write_text(path: Path, text: str) -> None:
    tmp = atomic_path(path)
    tmp.write_text(text)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# data


def _split_train_val(n: int, frac: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Validation = contiguous blocks of frames (neighbouring frames are nearly duplicates, so a
    random split would leak): every traversal is cut into 20 blocks and a seeded choice of
    round(20 * frac) of them is held out."""
    blocks = np.array_split(np.arange(n), 20)
    rng = np.random.default_rng(seed)
    pick = rng.choice(20, size=max(1, round(20 * frac)), replace=False)
    val = np.sort(np.concatenate([blocks[i] for i in pick]))
    train = np.setdiff1d(np.arange(n), val)
    return train, val


@dataclass
class _Query:
    """One evaluation or training traversal, ready for the models and filters."""

    tr: Traversal
    dkpm: np.ndarray  # (N, Len, 7)
    mask: np.ndarray  # (N, Len)
    err: np.ndarray  # (N, 2) car-frame error, NaN where there is no fix
    n_kpm: np.ndarray  # (N,)


def _prepare(ds: Dataset, split: str, length: int) -> list[_Query]:
    from kse.dkpm import dkpm_for_traversal

    ref_sizes = [ds.load(name).image_size for name in ds.references()]
    out = []
    for tr in ds.queries(split=split):
        rows, mask, n_kpm = dkpm_for_traversal(tr, length, ref_sizes or None)
        out.append(_Query(tr, rows, mask, tr.error_car(), np.asarray(n_kpm)))
    if not out:
        raise ValueError(f"{ds.root}: the dataset has no {split!r} query traversals")
    return out


# ----------------------------------------------------------------------------------------------
# the experiment


def run_experiment(
    cfg: ExperimentConfig, out_dir: str | os.PathLike[str], progress: bool = True
) -> dict[str, Any]:
    """Run (or resume) the experiment into out_dir; returns the summary written to
    out_dir/summary.json (Table I rows, calibration coverage, file paths, wall time)."""
    import torch

    from kse.model import ModelConfig
    from kse.predictor import export_model, load_model
    from kse.train import TrainConfig, TrainData, train

    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = _State(out, cfg)
    t_start = time.time()
    torch.set_num_threads(max(1, os.cpu_count() or 1))

    # 1. dataset ------------------------------------------------------------------------------
    ds_dir = Path(cfg.dataset) if cfg.dataset else out / "dataset"
    if not cfg.dataset and not state.done("dataset"):
        from kse.sim import SimConfig, error_summary, plot_error_histograms, simulate

        t0 = time.time()
        _log(f"simulating the world (profile {cfg.sim_profile}) -> {ds_dir}")
        sim_cfg = SimConfig.load(cfg.sim_config, profile=cfg.sim_profile)
        sim_cfg.seed = cfg.seed
        ds = simulate(sim_cfg, ds_dir, progress=progress)
        plot_error_histograms(ds, out / "raw_fix_errors.png")
        state.mark("dataset", time.time() - t0, error_summary(ds))
    ds = Dataset.open(ds_dir)

    train_q = _prepare(ds, "train", cfg.len)
    eval_q = _prepare(ds, "eval", cfg.len)
    conditions = [q.tr.condition for q in eval_q]

    # train / validation split of the training queries (per traversal, contiguous blocks)
    parts_tr, parts_va = [], []
    for i, q in enumerate(train_q):
        ok = np.all(np.isfinite(q.err), axis=1)
        idx_tr, idx_va = _split_train_val(len(q.tr), cfg.val_fraction, cfg.seed + i)
        idx_tr, idx_va = idx_tr[ok[idx_tr]], idx_va[ok[idx_va]]
        parts_tr.append((q, idx_tr))
        parts_va.append((q, idx_va))

    def stack(parts: list[tuple[_Query, np.ndarray]]) -> TrainData:
        return TrainData(
            np.concatenate([q.dkpm[i] for q, i in parts]),
            np.concatenate([q.mask[i] for q, i in parts]),
            np.concatenate([q.err[i] for q, i in parts]),
        )

    data_tr, data_va = stack(parts_tr), stack(parts_va)

    # 2. KSE-Net per K ------------------------------------------------------------------------
    models: dict[int, Path] = {}
    for k in cfg.components:
        step = f"train_k{k}"
        mdir = out / "models" / f"k{k}"
        models[k] = mdir / "kse_net.pt"
        if state.done(step):
            continue
        t0 = time.time()
        _log(
            f"training KSE-Net K={k}: {len(data_tr)} training / {len(data_va)} validation "
            f"fixes, {cfg.epochs} epochs"
        )
        model_kw: dict[str, Any] = {"k": k, "len": cfg.len}
        if cfg.point_widths is not None:
            model_kw["point_widths"] = tuple(cfg.point_widths)
        tcfg = TrainConfig(
            model=ModelConfig(**model_kw),
            lr=cfg.lr,
            batch_size=cfg.batch_size,
            lambda_reg=cfg.lambda_reg,
            grad_clip=cfg.grad_clip,
            epochs=cfg.epochs,
            seed=cfg.seed + k,
            progress=progress,
        )
        res = train(
            tcfg, data_tr, val=data_va, out_dir=mdir, resume=(mdir / "checkpoint.pt").is_file()
        )
        export_model(res.model, models[k], extra={"experiment": cfg.name, "K": k})
        state.mark(
            step, time.time() - t0, {"best_epoch": res.best_epoch, "best_val_nll": res.best_val}
        )

    # 3. predictions on evaluation (and validation, for reporting) ----------------------------
    pred_path = out / "predictions.npz"
    if not state.done("predict"):
        t0 = time.time()
        arrays: dict[str, np.ndarray] = {}
        for k, path in models.items():
            pred = load_model(path)
            for q in eval_q + train_q:  # training traversals: for the error correlation
                arrays[f"{q.tr.name}/k{k}"] = pred.predict(q.dkpm, q.mask)
        _save_npz(pred_path, **arrays)
        state.mark("predict", time.time() - t0)
    with np.load(pred_path) as z:
        preds = {key: z[key] for key in z.files}

    # 4. baselines ----------------------------------------------------------------------------
    cov_const = ev.constant_covariance(data_va.err.astype(np.float64))
    nkpm_models: dict[str, ev.NkpmModel] = {}
    for q, idx in parts_tr:
        nkpm_models[q.tr.condition] = ev.NkpmModel.fit(q.n_kpm[idx], q.err[idx], cfg.nkpm_bins)

    def mixtures(q: _Query, method: str) -> np.ndarray:
        if method == "nkpm":
            return nkpm_models[q.tr.condition].params(q.n_kpm)
        if method == "const":
            return np.repeat(ev.params_from_covs(cov_const), len(q.tr), axis=0)
        return preds[f"{q.tr.name}/{method}"].astype(np.float64)

    # 4b. time correlation of the fix errors, per uncertainty model, from training data only --
    corr = _error_correlations(train_q, mixtures, cfg, out)

    # 5. Fig. 3 -------------------------------------------------------------------------------
    kfig = max(cfg.components)
    panels: list[ev.CalibrationPanel] = []
    for q in eval_q:
        ok = np.all(np.isfinite(q.err), axis=1)
        e = q.err[ok]
        panels.append(
            ev.CalibrationPanel("constant covariance", q.tr.condition, ev.d2_gaussian(e, cov_const))
        )
        panels.append(
            ev.CalibrationPanel(
                "n_kpm baseline",
                q.tr.condition,
                _core.mahalanobis2_batch(mixtures(q, "nkpm")[ok], e),
            )
        )
        gm = mixtures(q, f"k{kfig}")[ok]
        panels.append(
            ev.CalibrationPanel(
                f"GM condensed (K={kfig})", q.tr.condition, _core.mahalanobis2_batch(gm, e)
            )
        )
        panels.append(
            ev.CalibrationPanel(
                f"GM marginalised (K={kfig})", q.tr.condition, ev.d2_marginalised(e, gm)
            )
        )
        panels.append(
            ev.CalibrationPanel(f"GM 2-D HPD level (K={kfig})", q.tr.condition, ev.d2_hpd(e, gm))
        )
    ev.plot_calibration(panels, out / "fig3_calibration.png")
    calib_rows = [
        {
            "model": p.model,
            "condition": p.condition,
            **{
                f"cov_{lv}": round(float(c) * 100, 1)
                for lv, c in zip(("68.3", "95.4", "99.7"), p.coverage, strict=True)
            },
        }
        for p in panels
    ]
    _write_text(out / "fig3_coverage.csv", _csv(calib_rows))

    # 6. Table I ------------------------------------------------------------------------------
    rows_spec = _table_rows(cfg)
    table_path = out / "table1.json"
    if state.done("table1") and table_path.is_file():
        table = json.loads(table_path.read_text())
    else:
        t0 = time.time()
        table = _run_table(rows_spec, eval_q, mixtures, corr, cfg, progress)
        write_json_atomic(table_path, table)
        state.mark("table1", time.time() - t0)
    md = format_table(table, conditions, eval_q, cov_const)
    _write_text(out / "table1.md", md)
    _write_text(out / "table1.csv", _table_csv(table, conditions))

    # 7. trajectories + report ----------------------------------------------------------------
    traj = _plot_trajectories(eval_q, mixtures, f"k{kfig}", cfg, out, corr)
    consistency = _plot_consistency(table, eval_q, mixtures, corr, cfg, out)
    summary = {
        "config": asdict(cfg),
        "conditions": conditions,
        "table1": table,
        "calibration": calib_rows,
        "error_correlation": corr,
        "recommended_row": _recommended_row(table),
        "figures": {
            "fig3": "fig3_calibration.png",
            "trajectories": traj,
            "consistency": consistency,
        },
        "timings": state.d["timings"],
        "wall_s": round(time.time() - t_start, 1),
        "dataset": str(ds_dir),
    }
    write_json_atomic(out / "summary.json", summary)
    _write_text(out / "report.md", _report(cfg, md, calib_rows, traj, consistency, state, ds))
    return summary


def _table_rows(cfg: ExperimentConfig) -> list[dict[str, Any]]:
    """Table I's layout: (method, filter, gating, level) per row."""
    rows: list[dict[str, Any]] = []
    for lv in cfg.levels:
        rows.append(
            {
                "group": "baseline [chen2023]",
                "mixture": "nkpm",
                "label": "baseline SPF",
                "filter": "spf",
                "gating": "chi2" if lv > 0 else "none",
                "level": lv,
            }
        )
    for k in cfg.components:
        for lv in cfg.levels:
            g = f"KSE-Net K={k}"
            if lv == 0:
                rows.append(
                    {
                        "group": g,
                        "mixture": f"k{k}",
                        "label": "SPF",
                        "filter": "spf",
                        "gating": "none",
                        "level": 0.0,
                    }
                )
                rows.append(
                    {
                        "group": g,
                        "mixture": f"k{k}",
                        "label": "GSF",
                        "filter": "gsf",
                        "gating": "none",
                        "level": 0.0,
                    }
                )
            else:
                rows.append(
                    {
                        "group": g,
                        "mixture": f"k{k}",
                        "label": "SPF",
                        "filter": "spf",
                        "gating": "chi2",
                        "level": lv,
                    }
                )
                rows.append(
                    {
                        "group": g,
                        "mixture": f"k{k}",
                        "label": "SPF w/ GM gating",
                        "filter": "spf",
                        "gating": "gm",
                        "level": lv,
                    }
                )
                rows.append(
                    {
                        "group": g,
                        "mixture": f"k{k}",
                        "label": "GSF",
                        "filter": "gsf",
                        "gating": "gm",
                        "level": lv,
                    }
                )
    # Beyond the paper: the same uncertainty models with the time-correlated fix-error state
    # (docs/filters.md), SPF with chi2 gating and GSF with the mixture chi2 gate.
    methods = [("baseline [chen2023]", "nkpm")] + [
        (f"KSE-Net K={k}", f"k{k}") for k in cfg.components
    ]
    for group, mix in methods:
        for filt in ("spf", "gsf"):
            if mix == "nkpm" and filt == "gsf":
                continue  # one Gaussian: the GSF is the SPF
            for lv in cfg.levels:
                gating = "none" if lv == 0 else ("chi2" if filt == "spf" else "mixture_chi2")
                rows.append(
                    {
                        "group": f"{group}, correlated fix errors",
                        "mixture": mix,
                        "label": f"{filt.upper()} + corr.",
                        "filter": filt,
                        "gating": gating,
                        "level": lv,
                        "error_model": "correlated",
                    }
                )
    return rows


def _error_correlations(
    train_q: list[_Query], mixtures: Any, cfg: ExperimentConfig, out: Path
) -> dict[str, dict[str, Any]]:
    """(share, tau, max_sigma) of each uncertainty model's fix errors, estimated on the training
    traversals (never the evaluation ones), written to error_correlation.json and beside each
    model. max_sigma bounds the correlated part's size: sqrt(share * the median of
    tr(R_dom) / 2 over the training inlier fixes)."""
    from kse.error_correlation import INLIER_D2_99, estimate_error_correlation

    path = out / "error_correlation.json"
    if path.is_file():
        return dict(json.loads(path.read_text()))
    result: dict[str, dict[str, Any]] = {}
    for method in ["nkpm"] + [f"k{k}" for k in cfg.components]:
        segments = [(q.tr.t, q.err, mixtures(q, method)) for q in train_q]
        c = estimate_error_correlation(segments)
        var, d2 = [], []
        for _, err, par in segments:
            ok = np.all(np.isfinite(err), axis=1)
            dom = par[ok, np.argmax(par[ok, :, 0], axis=1)].copy()  # (n, 4) heaviest component
            dom[:, 0] = 1.0
            cov = np.asarray(_core.covs_from_params_batch(dom[:, None, :]))[:, 0]
            d2.append(np.einsum("ni,nij,nj->n", err[ok], np.linalg.inv(cov), err[ok]))
            var.append(0.5 * np.trace(cov, axis1=1, axis2=2))
        inl = np.concatenate(d2) < INLIER_D2_99
        max_sigma = float(np.sqrt(c.share * np.median(np.concatenate(var)[inl])))
        result[method] = {**c.to_json(), "max_sigma": max_sigma if c.share > 0 else None}
        _log(
            f"fix-error correlation ({method}): share {c.share:.2f}, tau {c.tau:.1f} s, "
            f"max sigma {max_sigma:.2f} m"
        )
    write_json_atomic(path, result)
    for k in cfg.components:  # beside each model, where `kse localize` looks for it
        write_json_atomic(out / "models" / f"k{k}" / "error_correlation.json", result[f"k{k}"])
    return result


def _track_config(spec: dict[str, Any], cfg: ExperimentConfig, corr: Any = None) -> Any:
    import kse

    tc = kse.TrackConfig(filter=spec["filter"], gating=spec["gating"], reject_level=spec["level"])
    if spec.get("error_model") == "correlated" and corr is not None:
        c = corr[spec["mixture"]]
        tc.error_share = c["share"]
        tc.error_tau = float("inf") if c["tau"] is None else c["tau"]
        if c.get("max_sigma"):
            tc.error_max_sigma = c["max_sigma"]
    return tc.with_overrides(cfg.track, prefix="track")


def _run_table(
    rows_spec: list[dict[str, Any]],
    eval_q: list[_Query],
    mixtures: Any,
    corr: dict[str, Any],
    cfg: ExperimentConfig,
    progress: bool,
) -> list[dict[str, Any]]:
    from tqdm import tqdm

    import kse

    table = []
    bar = tqdm(
        total=len(rows_spec) * len(eval_q),
        desc="table I: filters",
        unit="run",
        disable=not progress,
    )
    for i, spec in enumerate(rows_spec, start=1):
        row = {"row": i, **spec, "results": {}}
        for q in eval_q:
            assert q.tr.fix_xy is not None
            res = kse.run_track(
                q.tr.t,
                q.tr.fix_xy,
                mixtures(q, spec["mixture"]),
                _track_config(spec, cfg, corr),
                ground_truth=q.tr.gt_xy,
            )
            assert res.d_err is not None and res.credibility is not None
            assert res.credibility_exact is not None and res.anees is not None
            row["results"][q.tr.condition] = {
                "d_err": float(res.d_err),
                "credibility": [round(float(c) * 100, 1) for c in res.credibility],
                "credibility_exact": [round(float(c) * 100, 1) for c in res.credibility_exact],
                "anees": round(float(res.anees), 2),
                "n_r": round(float(res.n_r) * 100, 1),
                "n_restarts": int(res.n_restarts),
            }
            bar.update(1)
        table.append(row)
    bar.close()
    return table


# The recommended configuration, fixed before any evaluation (docs/experiment.md): the largest
# KSE-Net mixture in the GSF with the correlated fix-error state and the mixture chi2 gate at 1 %
# (a gate whose false-rejection rate is at most its level, plus the lost-track restart).
RECOMMENDED = {
    "filter": "gsf",
    "gating": "mixture_chi2",
    "level": 0.01,
    "error_model": "correlated",
}


def _recommended_row(table: list[dict[str, Any]]) -> int | None:
    kmax = max((int(r["mixture"][1:]) for r in table if r["mixture"].startswith("k")), default=0)
    for r in table:
        if r["mixture"] == f"k{kmax}" and all(r.get(k) == v for k, v in RECOMMENDED.items()):
            return int(r["row"])
    return None


def _plot_consistency(
    table: list[dict[str, Any]],
    eval_q: list[_Query],
    mixtures: Any,
    corr: dict[str, Any],
    cfg: ExperimentConfig,
    out: Path,
) -> list[str]:
    """Per condition: error over time against the filter's 68.3 / 95.4 / 99.7 % radius and the
    windowed NEES with its band, for the baseline (row 1), the paper's K=max row with the lowest
    mean d_err, and the recommended row."""
    import kse
    from kse.consistency import ConsistencyPanel, plot_consistency

    kmax = max(cfg.components)
    paper = [r for r in table if r["mixture"] == f"k{kmax}" and "error_model" not in r]
    best = min(paper, key=lambda r: np.mean([v["d_err"] for v in r["results"].values()]))
    picks = [table[0], best]
    rec = _recommended_row(table)
    if rec is not None:
        picks.append(table[rec - 1])
    files = []
    for q in eval_q:
        assert q.tr.fix_xy is not None and q.tr.gt_xy is not None
        panels = []
        for r in picks:
            res = kse.run_track(
                q.tr.t,
                q.tr.fix_xy,
                mixtures(q, r["mixture"]),
                _track_config(r, cfg, corr),
                ground_truth=q.tr.gt_xy,
            )
            on = np.asarray(res.initialized)
            gate = "" if r["level"] == 0 else f", {r['gating']} {r['level'] * 100:g}%"
            panels.append(
                ConsistencyPanel(
                    label=f"row {r['row']}: {r['group']} {r['label']}{gate}",
                    condition=q.tr.condition,
                    t=q.tr.t[on],
                    covs=np.asarray(res.covs)[on, :2, :2],
                    error_xy=(q.tr.gt_xy - np.asarray(res.states)[:, :2])[on],
                    rejected=np.asarray(res.rejected)[on],
                    restarts=np.asarray(res.restarted)[on],
                )
            )
        name = f"consistency_{q.tr.condition}.png"
        plot_consistency(panels, out / name, title=f"{q.tr.condition}: filter consistency")
        files.append(name)
    return files


def _mean_fix_error(q: _Query) -> float:
    e = q.err[np.all(np.isfinite(q.err), axis=1)]
    return float(np.mean(np.linalg.norm(e, axis=1)))


def format_table(
    table: list[dict[str, Any]],
    conditions: list[str],
    eval_q: list[_Query],
    cov_const: np.ndarray | None = None,
) -> str:
    """Table I as Markdown: one line per row, per condition d_err / credibility / n_r."""
    head = "| Row | Method | Gating (1-α) | " + " | ".join(
        f"{c} d_err (m) | {c} Cov-cred. 68.3/95.4/99.7 (%) | {c} exact cred. (%) | {c} ANEES | "
        f"{c} n_r (%)"
        for c in conditions
    )
    sep = "|" + "---|" * (3 + 5 * len(conditions))
    errs = " / ".join(f"{q.tr.condition} {_mean_fix_error(q):.3f} m" for q in eval_q)
    lines = [f"Average measurement error: {errs}.", "", head, sep]
    group = None
    for r in table:
        if r["group"] != group:
            group = r["group"]
            lines.append(f"| | **{group}** |" + " |" * (1 + 5 * len(conditions)))
        cells = []
        for c in conditions:
            res = r["results"][c]
            cred = "/".join(f"{x:.1f}" for x in res["credibility"])
            exact = "/".join(f"{x:.1f}" for x in res.get("credibility_exact", [np.nan] * 3))
            anees = f"{res.get('anees', np.nan):.2f}"
            cells += [f"{res['d_err']:.3f}", cred, exact, anees, f"{res['n_r']:.1f}"]
        gate = "0" if r["level"] == 0 else f"{r['level'] * 100:g}%"
        lines.append(f"| {r['row']} | {r['label']} | {gate} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _table_csv(table: list[dict[str, Any]], conditions: list[str]) -> str:
    rows = []
    for r in table:
        for c in conditions:
            res = r["results"][c]
            rows.append(
                {
                    "row": r["row"],
                    "group": r["group"],
                    "method": r["label"],
                    "filter": r["filter"],
                    "gating": r["gating"],
                    "level": r["level"],
                    "error_model": r.get("error_model", "white"),
                    "condition": c,
                    "d_err_m": round(res["d_err"], 4),
                    "cred_68.3": res["credibility"][0],
                    "cred_95.4": res["credibility"][1],
                    "cred_99.7": res["credibility"][2],
                    "exact_68.3": res["credibility_exact"][0],
                    "exact_95.4": res["credibility_exact"][1],
                    "exact_99.7": res["credibility_exact"][2],
                    "anees": res["anees"],
                    "n_r_pct": res["n_r"],
                    "n_restarts": res["n_restarts"],
                }
            )
    return _csv(rows)


def _plot_trajectories(
    eval_q: list[_Query],
    mixtures: Any,
    method: str,
    cfg: ExperimentConfig,
    out: Path,
    corr: dict[str, Any],
) -> list[str]:
    import kse
    from kse.plotting import plot_track

    files = []
    for q in eval_q:
        spec = {**RECOMMENDED, "mixture": method}
        assert q.tr.fix_xy is not None
        res = kse.run_track(
            q.tr.t,
            q.tr.fix_xy,
            mixtures(q, method),
            _track_config(spec, cfg, corr),
            ground_truth=q.tr.gt_xy,
        )
        name = f"trajectory_{q.tr.condition}.png"
        plot_track(
            out / name,
            q.tr.t,
            np.asarray(res.states),
            np.asarray(res.covs),
            gt=q.tr.gt_xy,
            fixes=q.tr.fix_xy,
            rejected=np.asarray(res.rejected),
            every=cfg.plot_every,
            title=f"{q.tr.condition}: recommended GSF + corr. with KSE-Net {method.upper()} "
            f"(d_err {res.d_err:.2f} m)",
        )
        files.append(name)
    return files


def _report(
    cfg: ExperimentConfig,
    table_md: str,
    calib: list[dict[str, Any]],
    traj: list[str],
    consistency: list[str],
    state: _State,
    ds: Dataset,
) -> str:
    cal = "| model | condition | 68.3 % | 95.4 % | 99.7 % |\n|---|---|---|---|---|\n" + "".join(
        f"| {r['model']} | {r['condition']} | {r['cov_68.3']} | {r['cov_95.4']} | "
        f"{r['cov_99.7']} |\n"
        for r in calib
    )
    cfg_json = json.dumps(asdict(cfg), indent=2)
    timings = ", ".join(f"{k} {v:.0f} s" for k, v in state.d["timings"].items())
    return f"""# kse experiment `{cfg.name}` (seed {cfg.seed})

Dataset: `{ds.root}`. Step timings: {timings}.

## Table I

{table_md}
## Fig. 3: measurement-level calibration

![Fig. 3](fig3_calibration.png)

Observed coverage of the 68.3 / 95.4 / 99.7 % regions (ideal: 68.3 / 95.4 / 99.7):

{cal}
## Trajectories

{"".join(f"![{t}]({t})" + chr(10) for t in traj)}
## Filter consistency

{"".join(f"![{c}]({c})" + chr(10) for c in consistency)}
Raw fix errors of the dataset: ![raw fix errors](raw_fix_errors.png)

## Config

```json
{cfg_json}
```
"""
