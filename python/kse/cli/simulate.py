# SPDX-License-Identifier: Apache-2.0
"""``kse simulate CONFIG --out DIR [--profile quick|demo|paper] [--seed N]``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register_simulate(subparsers: Any) -> None:
    p = subparsers.add_parser("simulate", help="generate a simulated dataset")
    p.add_argument(
        "config", nargs="?", default=None, help="JSON config (python/kse/configs/sim.json)"
    )
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--profile", default=None, help="profile in the config: quick | demo | paper")
    p.add_argument("--seed", type=int, default=None, help="override the config's seed")
    p.add_argument("--histograms", default=None, help="also write the error histograms (PNG)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from kse.sim import SimConfig, error_summary, format_summary, plot_error_histograms, simulate

    cfg = SimConfig.load(args.config, profile=args.profile, seed=args.seed)
    ds = simulate(cfg, Path(args.out), progress=not args.no_progress)
    if args.no_progress:  # simulate() prints the summary itself when progress is on
        print(format_summary(error_summary(ds)))
    if args.histograms:
        plot_error_histograms(ds, args.histograms)
        print(f"histograms: {args.histograms}")
    print(f"dataset: {ds.root} ({len(ds.manifest['traversals'])} traversals)")
    return 0
