# SPDX-License-Identifier: Apache-2.0
"""How far does the recommended row's credibility move between drives of one condition? For a
finished `kse demo` / `kse experiment` folder on a simulated world, simulate the same world again
with N more held-out drives per condition, planned after all of the run's drives (val_<c>_<m>
beyond the run's own val drives: nothing was trained, recalibrated or fitted on them), and run
the recommended filter of Table I (the largest K's mixtures, the GSF with the mixture chi2 gate
at 1 %, the error model and sizes of the folder's error_correlation.json) on the run's
evaluation drives and on those fresh drives. Prints per drive the exact credibility (% of steps
inside the 68.3 / 95.4 / 99.7 % regions) and d_err, and per condition the cells pooled over the
evaluation drive and its fresh drives (docs/experiment.md, "Fresh drives").

    PYTHONPATH=python:build/python python scripts/track_spread.py OUT [--drives 2] [--work DIR]
        [--seed-dir OUT/seeds/seed<S>]

``--seed-dir``: another training seed of a ``kse experiment --seeds N`` run (its models,
error_correlation.json and predictions.npz; the world is OUT's).

The evaluation drives are the run's own (its dataset and predictions.npz), so their cells are
Table I's recommended row. The fresh drives come from the re-simulated world, whose
observations (parked cars, people) are drawn anew for every drive.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from kse.eval.metrics import CREDIBILITY_LEVELS as LEVELS


def _cells(res: Any) -> tuple[np.ndarray, np.ndarray]:
    """(inside (M, 3) bool, error (M,)) of a run_track result over its steps from the start on,
    the steps its credibility_exact and d_err are taken over."""
    ok = np.asarray(res.initialized)
    start = int(np.argmax(ok)) if ok.any() else len(ok)
    level = np.asarray(res.level_exact)[start:]
    return np.stack([level <= p for p in LEVELS], axis=1), np.asarray(res.error)[start:]


def _drive(name: str, split: str, cond: str, inside: np.ndarray, err: np.ndarray) -> dict:
    return {"name": name, "split": split, "condition": cond, "steps": len(err),
            "credibility_exact": np.round(100 * inside.mean(axis=0), 1).tolist(),
            "d_err": round(float(err.mean()), 3)}  # fmt: skip


def track_spread(
    out: Path, drives: int, work: Path, seed_dir: Path | None = None
) -> dict[str, Any]:
    """{"key", "error_model", "drives": [{name, split ("eval" | "fresh"), condition, steps,
    credibility_exact (3, %), d_err}], "conditions": {c: {"drives", "pooled" (3, %), "d_err",
    "sd" (3, over the condition's drives)}}}."""
    import kse
    from kse.dkpm import dkpm_for_traversal
    from kse.experiment import RECOMMENDED, ExperimentConfig
    from kse.experiment.table import track_config
    from kse.io.dataset import Dataset
    from kse.net.predictor import load_model
    from kse.sim import SimConfig, simulate

    if drives < 1:
        raise ValueError(f"drives: must be >= 1, got {drives}")
    summary = json.loads((out / "summary.json").read_text())
    raw = summary["config"]
    if raw.get("dataset"):
        raise ValueError(f"{out}: ran on a dataset folder, not a simulated world")
    cfg = ExperimentConfig.from_dict(raw)
    key = f"k{max(cfg.components)}"
    own_dir = out if seed_dir is None else seed_dir  # the training seed's models and predictions
    corr = json.loads((own_dir / "models" / key / "error_correlation.json").read_text())
    model_kind = corr.get("error_model", "correlated")
    tc = track_config({**RECOMMENDED, "mixture": key, "error_model": model_kind}, cfg, {key: corr})
    model = load_model(own_dir / "models" / key / "kse_net.pt")
    rc = model.recalibration

    def sigma(dk: np.ndarray, mask: np.ndarray, refs: Any, n: int) -> np.ndarray | None:
        if model_kind != "regime":
            return None
        reg = np.zeros(n, np.int64) if rc is None else np.asarray(rc.regimes(dk, mask, refs, n=n))
        return np.asarray(corr["regime_sigma"], np.float64)[reg]

    def run(ds: Dataset, split: str, skip: set[str], params: Any) -> list[Any]:
        names = ds.references()
        sizes = [ds.load(name).frame_sizes() for name in names]
        rows = []
        for tr in ds.queries(split=split):
            if tr.name in skip:
                continue
            dk, mask, _ = dkpm_for_traversal(tr, model.len, sizes)
            refs = tr.fix_references(names)
            p = params(tr, dk, mask, refs)
            assert tr.fix_xy is not None
            res = kse.run_track(tr.t, tr.fix_xy, p, tc, ground_truth=tr.gt_xy,
                                error_sigma=sigma(dk, mask, refs, len(tr)))  # fmt: skip
            inside, err = _cells(res)
            rows.append((_drive(tr.name, split if split == "eval" else "fresh", tr.condition,
                                inside, err), inside, err))  # fmt: skip
        return rows

    own = Dataset.open(out / "dataset")
    with np.load(own_dir / "predictions.npz") as z:
        preds = {k: z[k] for k in z.files if k.endswith(f"/{key}")}
    rows = run(own, "eval", set(), lambda tr, *_: preds[f"{tr.name}/{key}"].astype(np.float64))
    sim = SimConfig.load(cfg.sim_config, profile=cfg.sim_profile)
    sim.seed = cfg.seed
    conds = list(dict.fromkeys(sim.traversals.eval_conditions))
    sim.traversals.val_conditions = list(sim.traversals.val_conditions) + conds * drives
    new = simulate(sim, work / "dataset", progress=False)
    seen = {tr.name for tr in own.queries(split="val")}
    rows += run(new, "val", seen,
                lambda tr, dk, mask, refs: np.asarray(model.predict(dk, mask, references=refs),
                                                      np.float64))  # fmt: skip
    per: dict[str, Any] = {}
    for c in conds:
        mine = [r for r in rows if r[0]["condition"] == c]
        cells = np.array([r[0]["credibility_exact"] for r in mine])
        per[c] = {
            "drives": len(mine),
            "pooled": np.round(100 * np.concatenate([r[1] for r in mine]).mean(axis=0), 1).tolist(),
            "d_err": round(float(np.concatenate([r[2] for r in mine]).mean()), 3),
            "sd": np.round(cells.std(axis=0, ddof=1), 1).tolist() if len(mine) > 1 else None,
        }
    return {"key": key, "error_model": model_kind, "drives": [r[0] for r in rows],
            "conditions": per}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a finished experiment folder (a simulated world)")
    ap.add_argument("--drives", type=int, default=2, help="fresh drives per condition")
    ap.add_argument("--work", type=Path, default=None, help="where the new world is written")
    ap.add_argument("--seed-dir", type=Path, default=None, help="another training seed's folder")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        res = track_spread(a.out, a.drives, a.work or Path(tmp), a.seed_dir)
    print(f"recommended row ({res['key']}, {res['error_model']} errors): exact credibility (%)\n")
    print("| drive | split | steps | 68.3 / 95.4 / 99.7 % | d_err (m) |\n|---|---|---|---|---|")
    for r in res["drives"]:
        cells = " / ".join(f"{x:.1f}" for x in r["credibility_exact"])
        print(f"| {r['name']} | {r['split']} | {r['steps']} | {cells} | {r['d_err']:.3f} |")
    print(
        "\n| condition | drives | pooled | sd between drives | d_err (m) |\n|---|---|---|---|---|"
    )
    for c, s in res["conditions"].items():
        sd = "-" if s["sd"] is None else " / ".join(f"{x:.1f}" for x in s["sd"])
        pooled = " / ".join(f"{x:.1f}" for x in s["pooled"])
        print(f"| {c} | {s['drives']} | {pooled} | {sd} | {s['d_err']:.3f} |")


if __name__ == "__main__":
    main()
