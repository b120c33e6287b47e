# SPDX-License-Identifier: Apache-2.0
"""How precise is one drive's coverage? For a finished `kse demo` / `kse experiment` folder,
print per drive (evaluation and val) the exact-HPD coverage of KSE-Net's largest-K mixtures in
the 68.3 % region, the effective number of independent fixes and the standard error of that
coverage from the indicator's autocorrelation and from a moving-block bootstrap
(kse.eval.metrics.coverage_standard_error).

    PYTHONPATH=python:build/python python scripts/coverage_se.py OUT [--level 0.683] [--key k3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from kse import _core
from kse.eval.metrics import coverage_standard_error
from kse.io.dataset import Dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a finished experiment folder")
    ap.add_argument("--level", type=float, default=0.683)
    ap.add_argument("--key", default=None, help="mixture key (default: the largest K)")
    ap.add_argument("--block", type=int, default=150)
    a = ap.parse_args()
    summary = json.loads((a.out / "summary.json").read_text())
    key = a.key or f"k{max(summary['config']['components'])}"
    ds = Dataset.open(summary["dataset"])
    print(f"| drive | fixes | coverage {100 * a.level:.1f} % | n_eff | se (acf) | se (block) |")
    print("|---|---|---|---|---|---|")
    with np.load(a.out / "predictions.npz") as z:
        for split in ("eval", "val"):
            for tr in ds.queries(split=split):
                err = tr.error_car()
                ok = np.all(np.isfinite(err), axis=1)
                params = z[f"{tr.name}/{key}"][ok]
                level = np.asarray(_core.hpd_level_batch(params, err[ok]))
                se = coverage_standard_error(level <= a.level, block=a.block)
                print(
                    f"| {tr.name} | {len(level)} | {100 * se['coverage']:.1f} | "
                    f"{se['n_eff']:.0f} | {100 * se['se_acf']:.1f} | {100 * se['se_block']:.1f} |"
                )


if __name__ == "__main__":
    main()
