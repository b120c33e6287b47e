# SPDX-License-Identifier: Apache-2.0
"""`kse train DATASET --out DIR` and `kse export CHECKPOINT --out model.pt [--format onnx]`."""

from __future__ import annotations

import argparse
import json
import os
from typing import Any


def register_train(subparsers: Any) -> None:
    p = subparsers.add_parser("train", help="train KSE-Net on a dataset")
    p.add_argument("dataset", help="kse dataset folder (manifest.json + traversals)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, loss curve)")
    p.add_argument("--k", type=int, default=3, help="mixture components K (default 3)")
    p.add_argument("--len", type=int, default=256, help="D_kpm rows Len (default 256)")
    p.add_argument("--point-widths", default="64,128,256", help="per-row MLP widths")
    p.add_argument("--head-widths", default="128,64", help="head MLP widths")
    p.add_argument("--epochs", type=int, default=80)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lambda-reg", type=float, default=5e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-splits", default="train", help="comma-separated query splits")
    p.add_argument(
        "--val-splits",
        default="val",
        help="comma-separated validation splits; if none exist, --val-fraction of the training "
        "rows is held out",
    )
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads of the training (0: 1; the bits depend on it, docs/kse-net.md)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="torch device: cpu (default), cuda, cuda:N or auto (cuda if available, else cpu)",
    )
    p.add_argument(
        "--packed",
        action="store_true",
        help="run the per-row MLP on the valid D_kpm rows only (same training up to float "
        "rounding, several times faster; docs/kse-net.md)",
    )
    p.set_defaults(func=_train)


def register_export(subparsers: Any) -> None:
    p = subparsers.add_parser("export", help="export a checkpoint to TorchScript or ONNX")
    p.add_argument("checkpoint", help="best.pt or checkpoint.pt written by kse train")
    p.add_argument("--out", required=True, help="file to write, e.g. model.pt or model.onnx")
    p.add_argument(
        "--format",
        choices=["torchscript", "onnx"],
        default="torchscript",
        help="torchscript (kse localize, C++) or onnx (onnxruntime; needs kse[onnx])",
    )
    p.add_argument(
        "--calibrate-on",
        default=None,
        metavar="DATASET",
        help="fit a post-hoc recalibration (kse.net.recalibration) on held-out query fixes of this "
        "kse dataset and store it in the export; use fixes the model was NOT trained on",
    )
    p.add_argument(
        "--calibrate-splits",
        default="val",
        help="comma-separated query splits of --calibrate-on to fit on (default val)",
    )
    p.add_argument(
        "--regimes",
        type=int,
        default=3,
        help="recalibration regimes chosen from the inputs (default 3; 1 = one global map)",
    )
    p.add_argument(
        "--regimes-by",
        choices=("auto", "reference", "inputs"),
        default="auto",
        help="what the recalibration's regimes follow: the reference traversal of each fix, "
        "the inputs' statistics, or auto (references when two or more hold enough fixes)",
    )
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed of the fit")
    p.set_defaults(func=_export)


def _widths(s: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in s.split(",") if v.strip())
    except ValueError as exc:
        raise ValueError(f"widths must be comma-separated integers, got {s!r}") from exc


def _train(args: argparse.Namespace) -> int:
    from kse.net.repro import pin_cpu_kernels

    pin_cpu_kernels()  # before anything imports torch (docs/kse-net.md, "Reproducible training")
    from kse.io.dataset import Dataset
    from kse.net.model import ModelConfig
    from kse.net.train import TrainConfig, load_training_data, train

    cfg = TrainConfig(
        model=ModelConfig(
            k=args.k,
            len=args.len,
            point_widths=_widths(args.point_widths),
            head_widths=_widths(args.head_widths),
        ),
        lr=args.lr,
        batch_size=args.batch_size,
        lambda_reg=args.lambda_reg,
        epochs=args.epochs,
        val_fraction=args.val_fraction,
        seed=args.seed,
        progress=not args.no_progress,
        num_threads=args.threads,
        device=args.device,
        packed=args.packed,
    )
    ds = Dataset.open(args.dataset)
    train_splits = [s for s in args.train_splits.split(",") if s]
    val_splits = [s for s in args.val_splits.split(",") if s and ds.names(role="query", split=s)]
    data = load_training_data(args.dataset, cfg.model.len, train_splits)
    val = load_training_data(args.dataset, cfg.model.len, val_splits) if val_splits else None
    res = train(cfg, data, val, out_dir=args.out, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        summary = {"best_epoch": res.best_epoch, "best_val_nll": res.best_val, "out": args.out}
        print(json.dumps(summary))
    return 0


def _export(args: argparse.Namespace) -> int:
    from kse.net.predictor import export_checkpoint

    recal = None
    if args.calibrate_on:
        from kse.net.recalibration import fit_model_recalibration
        from kse.net.train import load_checkpoint, load_training_data, model_from_checkpoint

        model = model_from_checkpoint(load_checkpoint(args.checkpoint))
        splits = [s for s in args.calibrate_splits.split(",") if s]
        data = load_training_data(args.calibrate_on, model.len, splits)
        recal = fit_model_recalibration(
            model, data.dkpm, data.mask, data.err, references=data.references,
            by=args.regimes_by, regimes=args.regimes, seed=args.seed,
        )  # fmt: skip
        named = f" ({recal.references})" if recal.by == "reference" else ""
        print(
            f"recalibration on {len(data)} fixes of {args.calibrate_on} ({','.join(splits)}): "
            f"regimes by {recal.by}{named}, scale {[round(v, 3) for v in recal.scale]}, floor "
            f"{[round(v, 3) for v in recal.floor]} m, fixes per regime {recal.n_fit}"
        )
    if args.format == "onnx":
        from kse.net.onnx import export_onnx_checkpoint

        path = export_onnx_checkpoint(args.checkpoint, args.out, recalibration=recal)
    else:
        path = export_checkpoint(args.checkpoint, args.out, recalibration=recal)
    print(f"wrote {path}")
    return 0
