# SPDX-License-Identifier: Apache-2.0
"""Which recalibration regimes suit a world? For a finished `kse demo` / `kse experiment` folder
with two or more held-out val drives per condition (val_<c>, val_<c>_2, ...), fit the
recalibration of the largest K's raw output with each choice of regimes (by the inputs'
statistics, k-means; by the fix's reference traversal) on all but one set of val drives, read the
held-out set's exact-HPD coverage, and print it per condition, pooled over the sets, with the
mean squared distance from 68.3 / 95.4 / 99.7 % (points^2). Only val drives are read; nothing
of the evaluation drives (kse.net.recalibration.cross_validate; docs/kse-net.md, "Regimes").

    PYTHONPATH=python:build/python python scripts/regime_cv.py OUT
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from kse.eval.metrics import CREDIBILITY_LEVELS as LEVELS


def _dkpm_len(cfg: dict[str, Any]) -> int:
    """Len of a run's config record: train.model.len (nested, since the experiment's named
    steps), else the flat len of older runs."""
    model = cfg.get("train", {}).get("model", {})
    return int(model["len"] if "len" in model else cfg["len"])


def regime_cv(out: Path) -> dict[str, Any]:
    """{"key", "folds", "coverage": {by: {condition: [3 levels, %]}}, "loss": {by: points^2}}."""
    from kse.dkpm import dkpm_for_traversal
    from kse.io.dataset import Dataset
    from kse.net.recalibration import cross_validate

    cfg = json.loads((out / "summary.json").read_text())["config"]
    key = f"k{max(cfg['components'])}"
    ds = Dataset.open(out / "dataset")
    names = ds.references()
    sizes = [ds.load(n).frame_sizes() for n in names]
    cols: dict[str, list[Any]] = {k: [] for k in ("p", "e", "x", "m", "r", "fold", "cond")}
    with np.load(out / "predictions.npz") as z:
        for tr in ds.queries(split="val"):
            raw = f"{tr.name}/{key}/raw"
            if raw not in z.files:
                raise ValueError(f"{out}: no raw predictions of {key} (not recalibrated?)")
            dk, mask, _ = dkpm_for_traversal(tr, _dkpm_len(cfg), sizes)
            err = tr.error_car()
            ok = np.all(np.isfinite(err), axis=1)
            m = re.fullmatch(r"val_.+?(?:_(\d+))?", tr.name)
            fold = int(m.group(1)) if m and m.group(1) else 1
            for k, v in (("p", z[raw].astype(np.float64)), ("e", err), ("x", dk), ("m", mask),
                         ("r", tr.fix_references(names))):  # fmt: skip
                cols[k].append(v[ok])
            cols["fold"].append(np.full(int(ok.sum()), fold))
            cols["cond"].append(np.full(int(ok.sum()), tr.condition, dtype=object))
    if not cols["p"]:
        raise ValueError(f"{out}: the dataset has no val drives")
    a = {k: np.concatenate(v) for k, v in cols.items()}
    if np.unique(a["fold"]).size < 2:
        raise ValueError(f"{out}: needs two or more val drives per condition (val_<c>_2, ...)")
    cov = cross_validate(a["p"], a["e"], a["fold"], a["cond"], a["x"], a["m"],
                         references=a["r"], levels=LEVELS)  # fmt: skip
    nominal = 100 * np.asarray(LEVELS)
    loss = {b: float(np.mean([(np.asarray(v) - nominal) ** 2 for v in c.values()]))
            for b, c in cov.items()}  # fmt: skip
    return {"key": key, "folds": int(np.unique(a["fold"]).size), "coverage": cov, "loss": loss}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a finished experiment folder")
    res = regime_cv(ap.parse_args().out)
    print(f"KSE-Net {res['key']}, {res['folds']} folds of val drives: held-out exact-HPD "
          "coverage (%) of the 68.3 / 95.4 / 99.7 % regions\n")  # fmt: skip
    conds = list(next(iter(res["coverage"].values())))
    print("| regimes by | " + " | ".join(conds) + " | loss (points²) |")
    print("|---|" + "---|" * len(conds) + "---|")
    for by, c in res["coverage"].items():
        cells = [" / ".join(f"{x:.1f}" for x in c[k]) for k in conds]
        print(f"| {by} | " + " | ".join(cells) + f" | {res['loss'][by]:.1f} |")


if __name__ == "__main__":
    main()
