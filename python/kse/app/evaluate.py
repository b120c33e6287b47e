# SPDX-License-Identifier: Apache-2.0
"""``evaluate_dataset``: the confidence evaluation (kse.eval.confidence) of a kse dataset with
one or more exported KSE-Net models -- what ``kse evaluate`` runs."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kse.eval.confidence import (
    DEFAULT_TAUS,
    ConfidenceInputs,
    ConfidenceResult,
    evaluate_confidence,
    format_confidence_table,
    plot_pr_curves,
)
from kse.io.atomic import write_json_atomic, write_text_atomic
from kse.io.dataset import Dataset

__all__ = ["dataset_tolerance", "evaluate_dataset", "model_mixtures"]


def dataset_tolerance(ds: Dataset) -> float | None:
    """The dataset's own "right fix" radius in metres: its manifest's ``meta.tolerance_m``
    (e.g. 25 m for St Lucia in the VPR benchmarks), or None. ValueError naming the field when
    it is not a number > 0."""
    tol = ds.manifest.get("meta", {}).get("tolerance_m")
    if tol is None:
        return None
    if isinstance(tol, bool) or not isinstance(tol, int | float) or not tol > 0:
        raise ValueError(f"{ds.root / 'manifest.json'}: meta.tolerance_m: must be a number > 0 "
                         f"metres, got {tol!r}")  # fmt: skip
    return float(tol)


def model_mixtures(
    ds: Dataset, models: Sequence[str | os.PathLike[str]], split: str, device: str = "cpu"
) -> dict[str, dict[str, np.ndarray]]:
    """traversal name -> {"KSE-Net K=<k>" (the file's stem where two models share K): (N, K, 4)
    recalibrated mixtures} for every query traversal of ``split``, from exported models."""
    from kse.dkpm import dkpm_for_traversal
    from kse.net.predictor import load_model

    refs = [ds.load(name) for name in ds.references()]
    sizes = [r.frame_sizes() for r in refs]
    names = [r.name for r in refs]
    preds = [load_model(m, device=device) for m in models]
    ks = [p.k for p in preds]
    labels = [
        f"KSE-Net K={p.k}" if ks.count(p.k) == 1 else f"KSE-Net {Path(m).stem}"
        for p, m in zip(preds, models, strict=True)
    ]
    out: dict[str, dict[str, np.ndarray]] = {}
    for tr in ds.queries(split=split):
        mix = {}
        for label, pred in zip(labels, preds, strict=True):
            rows, mask, _ = dkpm_for_traversal(tr, pred.len, sizes or None)
            mix[label] = pred.predict(rows, mask, references=tr.fix_references(names))
        out[tr.name] = mix
    return out


def evaluate_dataset(
    dataset: str | os.PathLike[str],
    models: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    split: str = "eval",
    fit_split: str = "val",
    taus: Sequence[float] = DEFAULT_TAUS,
    tolerance_m: float | None = None,
    device: str = "cpu",
) -> tuple[ConfidenceResult, dict[str, Any]]:
    """Evaluate the query traversals of ``split`` (SUE's slope and the primary KSE-Net score
    fitted on ``fit_split``, never on ``split``; the training drives when the dataset has none
    of it, with a note); writes confidence.json,
    confidence.md and pr_<condition>.png into ``out_dir``. Returns the result and the paths."""
    ds = Dataset.open(dataset)
    tol = tolerance_m if tolerance_m is not None else dataset_tolerance(ds)
    if not models:
        raise ValueError("models: give at least one exported KSE-Net (--model)")
    mixtures = model_mixtures(ds, models, split, device)
    if not mixtures:
        raise ValueError(f"{ds.root}: split: the dataset has no {split!r} query traversals")
    ev = [ConfidenceInputs.from_traversal(tr, mixtures[tr.name], tol) for tr in ds.queries(split)]
    extra = []
    if not ds.queries(split=fit_split) and fit_split != "train":
        extra.append(f"SUE's slope and the primary score fitted on the train drives (the "
                     f"dataset has no {fit_split!r})")  # fmt: skip
        fit_split = "train"
    fit_mix = model_mixtures(ds, models, fit_split, device)
    fit = [ConfidenceInputs.from_traversal(tr, fit_mix[tr.name]) for tr in ds.queries(fit_split)]
    res = evaluate_confidence(ev, fit, taus)
    res.notes[:0] = extra
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = plot_pr_curves(res, out)
    files = {"json": str(out / "confidence.json"), "table": str(out / "confidence.md"),
             "figures": [str(out / f) for f in figures]}  # fmt: skip
    meta = {"dataset": str(ds.root), "models": [str(m) for m in models], "split": split,
            "fit_split": fit_split, "tolerance_m": tol}  # fmt: skip
    write_json_atomic(out / "confidence.json", {**meta, **res.to_json(), "figures": figures})
    write_text_atomic(out / "confidence.md", format_confidence_table(res))
    return res, files
