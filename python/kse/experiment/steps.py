# SPDX-License-Identifier: Apache-2.0
"""The experiment's steps before the filters: the resumable state, the data (queries, D_kpm,
train / validation split), the uncertainty models (constant covariance, the n_kpm baseline,
KSE-Net per K; all follow :class:`UncertaintyModel`) and the fix-error time correlation.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from kse import _core
from kse.dkpm import dkpm_for_traversal
from kse.eval import measurement as ev
from kse.experiment.config import ExperimentConfig, upgrade_config_record
from kse.io.atomic import atomic_write, write_json_atomic
from kse.io.dataset import Dataset, Traversal
from kse.io.resume import config_differences
from kse.track.error_correlation import INLIER_D2_99, estimate_error_correlation

__all__ = [
    "ConstantCovariance",
    "FitData",
    "KseNetModel",
    "NkpmBaseline",
    "UncertaintyModel",
]


# ExperimentConfig keys (dotted in a section) that change no result (the run's name, how often
# plots draw an ellipse) or change it only within float rounding (the device, the packed
# training path, the thread count): a resumed run may change them.
RESUME_IGNORED = ("name", "plot_every", "device", "train.packed", "threads")


class State:
    """``<out>/state.json``: the run's config (ExperimentConfig.to_dict) and its finished steps
    (``done``: a step's name -> its info, ``timings``). A folder with one resumes when its config
    equals this one but for RESUME_IGNORED; a config recorded in the flat layout of older runs
    is read onto the sections first (upgrade_config_record) and written so at the next mark."""

    def __init__(self, out: Path, cfg: ExperimentConfig) -> None:
        self.path = out / "state.json"
        cfg_d = cfg.to_dict()
        if self.path.is_file():
            try:
                self.d = json.loads(self.path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{self.path}: not valid JSON ({exc})") from exc
            if not isinstance(self.d, dict) or not isinstance(self.d.get("config"), dict):
                raise ValueError(f"{self.path}: config: missing (not a kse experiment state)")
            self.d["config"] = upgrade_config_record(self.d["config"])
            diff = config_differences(self.d["config"], cfg_d, RESUME_IGNORED, where="stored")
            if diff:
                raise ValueError(
                    f"{self.path}: {'; '.join(diff)}; use a fresh --out folder (or delete it)"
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

    def forget(self, steps: list[str]) -> list[str]:
        """Drop these done-markers (and their timings) so that the steps run again; returns
        those that were there."""
        gone = [s for s in steps if s in self.d["done"]]
        for s in gone:
            del self.d["done"][s]
            self.d["timings"].pop(s, None)
        if gone:
            write_json_atomic(self.path, self.d)
        return gone


def log(msg: str) -> None:
    print(f"[kse experiment] {msg}", flush=True)


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    savez: Any = np.savez  # numpy's stub types **kwds as its allow_pickle flag
    with atomic_write(path, "wb") as f:
        savez(f, **arrays)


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
class Query:
    """One evaluation or training traversal, ready for the models and filters."""

    tr: Traversal
    dkpm: np.ndarray  # (N, Len, 7)
    mask: np.ndarray  # (N, Len)
    err: np.ndarray  # (N, 2) car-frame error, NaN where there is no fix
    n_kpm: np.ndarray  # (N,)
    refs: np.ndarray  # (N,) str: the fix's reference traversal, "" where there is no fix


def prepare(
    ds: Dataset, split: str, length: int, refs: list[Traversal], required: bool = True
) -> list[Query]:
    """The query traversals of one split with their D_kpm; refs: the dataset's references (read
    once by the caller, in Dataset.references() order)."""
    ref_sizes = [r.frame_sizes() for r in refs]
    out = []
    for tr in ds.queries(split=split):
        rows, mask, n_kpm = dkpm_for_traversal(tr, length, ref_sizes or None)
        names = tr.fix_references([r.name for r in refs])
        out.append(Query(tr, rows, mask, tr.error_car(), np.asarray(n_kpm), names))
    if not out and required:
        raise ValueError(f"{ds.root}: the dataset has no {split!r} query traversals")
    return out


@dataclass
class FitData:
    """What the uncertainty models are fitted on: the training queries with the indices of their
    training / validation frames (with a fix), and those rows stacked."""

    parts_tr: list[tuple[Query, np.ndarray]]
    parts_va: list[tuple[Query, np.ndarray]]
    data_tr: Any  # kse.net.train.TrainData
    data_va: Any


def fit_data(train_q: list[Query], cfg: ExperimentConfig) -> FitData:
    """Train / validation split of the training queries (per traversal, contiguous blocks)."""
    from kse.net.train import TrainData

    parts_tr, parts_va = [], []
    for i, q in enumerate(train_q):
        ok = np.all(np.isfinite(q.err), axis=1)
        idx_tr, idx_va = _split_train_val(len(q.tr), cfg.val_fraction, cfg.seed + i)
        idx_tr, idx_va = idx_tr[ok[idx_tr]], idx_va[ok[idx_va]]
        parts_tr.append((q, idx_tr))
        parts_va.append((q, idx_va))

    def stack(parts: list[tuple[Query, np.ndarray]]) -> TrainData:
        return TrainData(
            np.concatenate([q.dkpm[i] for q, i in parts]),
            np.concatenate([q.mask[i] for q, i in parts]),
            np.concatenate([q.err[i] for q, i in parts]),
        )

    return FitData(parts_tr, parts_va, stack(parts_tr), stack(parts_va))


def simulate_world(
    cfg: ExperimentConfig, state: State, ds_dir: Path, out: Path, progress: bool
) -> None:
    """Step simulate: simulate the world into ds_dir (unless done or a dataset is given)."""
    if cfg.dataset or state.done("dataset"):
        return
    from kse.sim import SimConfig, error_summary, plot_error_histograms, simulate

    t0 = time.time()
    log(f"simulating the world (profile {cfg.sim_profile}) -> {ds_dir}")
    sim_cfg = SimConfig.load(cfg.sim_config, profile=cfg.sim_profile)
    sim_cfg.seed = cfg.seed
    ds = simulate(sim_cfg, ds_dir, progress=progress)
    plot_error_histograms(ds, out / "raw_fix_errors.png")
    state.mark("dataset", time.time() - t0, error_summary(ds))


# ----------------------------------------------------------------------------------------------
# uncertainty models


@runtime_checkable
class UncertaintyModel(Protocol):
    """An uncertainty model of the fixes: fitted on the training data only, it gives every
    query frame a Gaussian mixture (N, K, 4) rows (w, sigma_x, sigma_y, rho), car frame.
    ``key`` names it in Table I's rows (``mixture``) and in the reports."""

    key: str

    def fit(self, data: FitData) -> None: ...

    def params(self, q: Query) -> np.ndarray: ...


class ConstantCovariance:
    """One car-frame covariance for every fix, tuned on the validation rows."""

    key = "const"

    def __init__(self) -> None:
        self.cov: np.ndarray | None = None

    def fit(self, data: FitData) -> None:
        self.cov = ev.constant_covariance(data.data_va.err.astype(np.float64))

    def params(self, q: Query) -> np.ndarray:
        assert self.cov is not None, "fit first"
        return np.repeat(ev.params_from_covs(self.cov), len(q.tr), axis=0)


class NkpmBaseline:
    """The per-condition isotropic sigma(n_kpm) model of [chen2023], fitted on the training
    frames of that condition's training traversal."""

    key = "nkpm"

    def __init__(self, bins: int) -> None:
        self.bins = bins
        self.models: dict[str, ev.NkpmModel] = {}

    def fit(self, data: FitData) -> None:
        for q, idx in data.parts_tr:
            self.models[q.tr.condition] = ev.NkpmModel.fit(q.n_kpm[idx], q.err[idx], self.bins)

    def params(self, q: Query) -> np.ndarray:
        return self.models[q.tr.condition].params(q.n_kpm)


class KseNetModel:
    """KSE-Net with K components: ``fit`` trains it, keeps the epoch with the lowest validation
    NLL (checkpointed in the state as ``train_k<K>``), fits the post-hoc recalibration on the
    held-out ``val`` drives (``calib``; none: no recalibration) and exports both to TorchScript;
    ``params`` reads the (recalibrated) predictions of the ``predict`` step (``predict_all``),
    ``raw_params`` the network's own output."""

    def __init__(
        self, k: int, cfg: ExperimentConfig, out: Path, state: Any, progress: bool,
        seed: int | None = None,
    ) -> None:  # fmt: skip
        self.k, self.cfg, self.state, self.progress = k, cfg, state, progress
        # the seed of this net's training streams (kse experiment --seeds): the weights' init and
        # the epoch order (seed + K) and the recalibration's; default the config's seed
        self.seed = cfg.seed if seed is None else int(seed)
        self.key = f"k{k}"
        self.dir = out / "models" / f"k{k}"
        self.path = self.dir / "kse_net.pt"
        self.predictions: dict[str, np.ndarray] = {}

    def _recalibration(self, model: Any, calib: list[Query]) -> Any:
        """kse.net.recalibration fitted on the model's raw output for the fixes of the held-out
        drives; None without them (or with too few fixes)."""
        from kse.net.recalibration import MIN_FIXES, fit_model_recalibration

        parts = [(q, np.flatnonzero(np.all(np.isfinite(q.err), axis=1))) for q in calib]
        n = sum(len(i) for _, i in parts)
        if not self.cfg.recalibrate or n < MIN_FIXES:
            if self.cfg.recalibrate:
                log(f"K={self.k}: {n} held-out val fixes (< {MIN_FIXES}): not recalibrated")
            return None
        dkpm = np.concatenate([q.dkpm[i] for q, i in parts])
        mask = np.concatenate([q.mask[i] for q, i in parts])
        err = np.concatenate([q.err[i] for q, i in parts])
        refs = np.concatenate([q.refs[i] for q, i in parts])
        rc = fit_model_recalibration(model, dkpm, mask, err, references=refs, seed=self.seed)
        log(f"K={self.k}: recalibrated on {n} held-out val fixes: {rc}")
        return rc

    def fit(self, data: FitData, calib: list[Query] | None = None) -> None:
        from kse.net.checkpoint import load_checkpoint
        from kse.net.predictor import export_model
        from kse.net.train import train

        cfg, k, step = self.cfg, self.k, f"train_k{self.k}"
        if self.state.done(step):
            return
        t0 = time.time()
        log(
            f"training KSE-Net K={k}: {len(data.data_tr)} training / {len(data.data_va)} "
            f"validation fixes, {cfg.train.epochs} epochs"
        )
        tcfg = cfg.train_config(k, self.seed, self.progress)  # the train section, this K, seed
        resume = (self.dir / "checkpoint.pt").is_file()
        res = train(tcfg, data.data_tr, val=data.data_va, out_dir=self.dir, resume=resume)
        model = res.model.cpu()  # recalibration and export on the CPU, as in a CPU run
        if (self.dir / "best.pt").is_file():  # the best validation epoch, not the last one
            model.load_state_dict(load_checkpoint(self.dir / "best.pt")["model"])
            model.eval()
        recal = self._recalibration(model, calib or [])
        export_model(
            model,
            self.path,
            extra={"experiment": cfg.name, "K": k, "best_epoch": res.best_epoch},
            recalibration=recal,
        )
        self.state.mark(
            step,
            time.time() - t0,
            {
                "best_epoch": res.best_epoch,
                "epochs": cfg.train.epochs,
                "best_val_nll": res.best_val,
                "recalibration": None if recal is None else recal.to_dict(),
            },
        )

    def params(self, q: Query) -> np.ndarray:
        return self.predictions[f"{q.tr.name}/{self.key}"].astype(np.float64)

    def recalibration(self) -> Any:
        """The Recalibration exported with the model (state.json's train_k<K>), or None."""
        from kse.net.recalibration import Recalibration

        d = self.state.d["done"].get(f"train_k{self.k}", {})
        rc = d.get("recalibration") if isinstance(d, dict) else None
        return None if rc is None else Recalibration.from_dict(rc)

    def regimes(self, q: Query) -> np.ndarray:
        """The recalibration's regime of every fix of q (all 0 without one)."""
        rc = self.recalibration()
        if rc is None:
            return np.zeros(len(q.tr), dtype=np.int64)
        return np.asarray(rc.regimes(q.dkpm, q.mask, q.refs))

    def raw_params(self, q: Query) -> np.ndarray:
        """The network's output before the recalibration (= params without one)."""
        key = f"{q.tr.name}/{self.key}/raw"
        return (self.predictions[key] if key in self.predictions else self.params(q)).astype(
            np.float64
        )


def predict_all(nets: list[KseNetModel], queries: list[Query], state: State, out: Path) -> None:
    """Step predict: every net's mixtures of every query, in one predictions.npz (resumable)."""
    from kse.net.predictor import load_model

    pred_path = out / "predictions.npz"
    if not state.done("predict"):
        t0 = time.time()
        arrays: dict[str, np.ndarray] = {}
        for net in nets:
            pred = load_model(net.path, device=net.cfg.device)
            for q in queries:
                arrays[f"{q.tr.name}/{net.key}"] = pred.predict(q.dkpm, q.mask, references=q.refs)
                if pred.recalibration is not None:
                    raw = pred.predict(q.dkpm, q.mask, calibrated=False)
                    arrays[f"{q.tr.name}/{net.key}/raw"] = raw
        save_npz(pred_path, **arrays)
        state.mark("predict", time.time() - t0)
    with np.load(pred_path) as z:
        preds = {key: z[key] for key in z.files}
    for net in nets:
        net.predictions = preds


# ----------------------------------------------------------------------------------------------
# time correlation of the fix errors


def error_correlations(
    train_q: list[Query], mixtures: Any, cfg: ExperimentConfig, out: Path
) -> dict[str, dict[str, Any]]:
    """(share, tau, max_sigma) of each uncertainty model's fix errors, estimated on the training
    traversals (never the evaluation ones), written to error_correlation.json and beside each
    model. max_sigma bounds the correlated part's size: sqrt(share * the median of
    tr(R_dom) / 2 over the training inlier fixes)."""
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
        log(
            f"fix-error correlation ({method}): share {c.share:.2f}, tau {c.tau:.1f} s, "
            f"max sigma {max_sigma:.2f} m"
        )
    write_json_atomic(path, result)
    for k in cfg.components:  # beside each model, where `kse localize` looks for it
        write_json_atomic(out / "models" / f"k{k}" / "error_correlation.json", result[f"k{k}"])
    return result
