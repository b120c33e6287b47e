# SPDX-License-Identifier: Apache-2.0
"""``kse evaluate DATASET --model M``: is this fix right? AUC-PR, R@100P and ECE of KSE-Net's
and the place-recognition field's confidence scores (kse.eval, docs/confidence.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register_evaluate(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="confidence scores of the fixes: AUC-PR, R@100P, ECE",
        description="Per query traversal of a kse dataset: how well KSE-Net's predicted mass "
        "within tau and the baselines (n_kpm, inliers, L2, PA, SUE, random) separate fixes "
        "within tau metres from the others (docs/confidence.md).",
    )
    p.add_argument("dataset", help="kse dataset folder (kse simulate / kse match)")
    p.add_argument(
        "--model",
        action="append",
        required=True,
        metavar="M",
        help="exported KSE-Net (kse_net.pt); repeatable",
    )
    p.add_argument(
        "--out", default=None, help="output folder (default: DATASET_confidence beside the dataset)"
    )
    p.add_argument("--split", default="eval", help="query split to evaluate (default eval)")
    p.add_argument(
        "--fit-split",
        default="val",
        help="split SUE's slope and the primary KSE-Net score are fitted on (default val; train "
        "if there is none)",
    )
    p.add_argument(
        "--tau",
        type=float,
        action="append",
        default=None,
        metavar="M",
        help="'right fix' radius in metres, repeatable (default 25 and 5)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=None,
        metavar="M",
        help="the dataset's own radius (default: its manifest's meta.tolerance_m)",
    )
    p.add_argument("--device", default="cpu", help="torch device of KSE-Net (default cpu)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from kse.app.evaluate import evaluate_dataset
    from kse.eval.confidence import DEFAULT_TAUS, format_confidence_table

    ds = Path(args.dataset)
    out = Path(args.out) if args.out else ds.parent / f"{ds.resolve().name}_confidence"
    res, files = evaluate_dataset(
        ds,
        args.model,
        out,
        split=args.split,
        fit_split=args.fit_split,
        taus=tuple(args.tau) if args.tau else DEFAULT_TAUS,
        tolerance_m=args.tolerance,
        device=args.device,
    )
    print(format_confidence_table(res))
    print(
        f"json: {files['json']}; table: {files['table']}; PR curves: " + ", ".join(files["figures"])
    )
    return 0
