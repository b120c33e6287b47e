# SPDX-License-Identifier: Apache-2.0
"""How far apart are two drives of one condition? For a finished `kse demo` / `kse experiment`
folder on a simulated world, simulate the same world again with N held-out drives per condition
(the world's seed and settings; val_<c>, val_<c>_2, ...), run the folder's exported KSE-Net
(largest K, with its recalibration) on each of them and on the evaluation drives, and print per
drive the exact-HPD coverage of the 68.3 / 95.4 / 99.7 % regions, with the spread over the
condition's N drives. Nothing is fitted: it measures how much one drive's coverage varies
between drives of the same condition (docs/kse-net.md, "Calibration").

    PYTHONPATH=python:build/python python scripts/coverage_spread.py OUT [--drives 4]
        [--work DIR]

The extra drives change every drive's observations slightly (the world's parked cars and
people are drawn per drive), so the evaluation drives here are close to, not equal to, OUT's.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from kse.eval.metrics import CREDIBILITY_LEVELS as LEVELS


def spread(out: Path, drives: int, work: Path) -> dict[str, Any]:
    """{"key", "drives": [{name, split, condition, fixes, coverage (3 levels, %)}],
    "conditions": {c: {"mean", "sd", "min", "max"} over the condition's val drives}}."""
    from kse._core import hpd_level_batch
    from kse.dkpm import dkpm_for_traversal
    from kse.net.predictor import load_model
    from kse.sim import SimConfig, simulate

    if drives < 2:
        raise ValueError(f"drives: must be >= 2 (a spread needs two drives), got {drives}")
    summary = json.loads((out / "summary.json").read_text())
    cfg = summary["config"]
    if cfg.get("dataset"):
        raise ValueError(f"{out}: ran on a dataset folder, not a simulated world")
    key = f"k{max(cfg['components'])}"
    sim = SimConfig.load(cfg["sim_config"], profile=cfg["sim_profile"])
    sim.seed = cfg["seed"]
    conds = list(dict.fromkeys(sim.traversals.val_conditions or sim.traversals.eval_conditions))
    sim.traversals.val_conditions = [c for _ in range(drives) for c in conds]
    ds = simulate(sim, work / "dataset", progress=False)
    model = load_model(out / "models" / key / "kse_net.pt")
    sizes = [ds.load(name).frame_sizes() for name in ds.references()]
    rows = []
    for split in ("val", "eval"):
        for tr in ds.queries(split=split):
            dk, mask, _ = dkpm_for_traversal(tr, model.len, sizes)
            err = tr.error_car()
            ok = np.all(np.isfinite(err), axis=1)
            refs = tr.fix_references(ds.references())
            par = np.asarray(model.predict(dk, mask, references=refs), np.float64)[ok]
            level = np.asarray(hpd_level_batch(par, err[ok]))
            cov = [round(100.0 * float(np.mean(level <= lv)), 1) for lv in LEVELS]
            rows.append(
                {"name": tr.name, "split": split, "condition": tr.condition,
                 "fixes": int(ok.sum()), "coverage": cov}
            )  # fmt: skip
    per: dict[str, Any] = {}
    for c in conds:
        v = np.array([r["coverage"] for r in rows if r["split"] == "val" and r["condition"] == c])
        per[c] = {
            "mean": np.round(v.mean(axis=0), 1).tolist(),
            "sd": np.round(v.std(axis=0, ddof=1), 1).tolist(),
            "min": v.min(axis=0).tolist(),
            "max": v.max(axis=0).tolist(),
        }
    return {"key": key, "drives": rows, "conditions": per}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a finished experiment folder (a simulated world)")
    ap.add_argument("--drives", type=int, default=4, help="held-out drives per condition")
    ap.add_argument("--work", type=Path, default=None, help="where the new world is written")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        res = spread(a.out, a.drives, a.work or Path(tmp))
    print(f"KSE-Net {res['key']}: exact-HPD coverage (%) of the 68.3 / 95.4 / 99.7 % regions\n")
    print("| drive | fixes | coverage |\n|---|---|---|")
    for r in res["drives"]:
        print(f"| {r['name']} | {r['fixes']} | {' / '.join(f'{x:.1f}' for x in r['coverage'])} |")
    print("\n| condition | val drives: mean | sd | min | max |\n|---|---|---|---|---|")
    for c, s in res["conditions"].items():
        cells = [" / ".join(f"{x:.1f}" for x in s[k]) for k in ("mean", "sd", "min", "max")]
        print(f"| {c} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
