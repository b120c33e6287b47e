# SPDX-License-Identifier: Apache-2.0
"""`kse demo` and `kse experiment`: the paper's evaluation end to end (kse.experiment)."""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

from kse.cli._help import int_at_least

# kse.experiment.STEP_NAMES (the CLI does not import kse.experiment to build its parser;
# tests/python/test_experiment_steps.py checks that they agree)
STEPS = ("simulate", "train", "predict", "vapor", "correlation", "fig3", "table", "confidence",
         "plots", "report")  # fmt: skip


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, help="output folder (default: runs/<profile>)")
    p.add_argument("--seed", type=int, default=None, help="override the config's seed")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="override one config key, e.g. --set train.epochs=5 or --set vapor=false "
        "(repeatable; a section's key dotted)",
    )
    p.add_argument(
        "--from",
        dest="rerun_from",
        default=None,
        metavar="STEP",
        help="on the run in --out, run STEP and the steps after it again (their checkpoints "
        "dropped), resuming those before it; steps: " + ", ".join(STEPS),
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument(
        "--device",
        default=None,
        help="torch device of KSE-Net: cpu, cuda, cuda:N or auto (default: the config's, cpu)",
    )


def register_demo(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "demo",
        help="the whole paper experiment on the built-in simulated world",
        description="Simulate the world, train KSE-Net (K=1, K=3), fit the "
        "baselines, run Table I's filters and draw Fig. 3 (demo scale, <= 10 min "
        "on 2 cores). Re-running with the same --out resumes.",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="the smoke-test scale (< 2 min)")
    g.add_argument(
        "--scale",
        choices=("quick", "demo", "paper"),
        default=None,
        help="profile: quick, demo (default) or paper (the full protocol)",
    )
    _common(p)
    p.set_defaults(func=_run_demo)


def register_experiment(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "experiment",
        help="run an experiment from a config file",
        description="Run kse.experiment from a JSON config "
        "({'base': {...}, 'profiles': {...}}); resumes in --out.",
    )
    p.add_argument("config", help="experiment JSON (see kse/configs/experiment.json)")
    p.add_argument("--profile", default="demo", help="profile in the config (default demo)")
    p.add_argument("--dataset", default=None, help="use this dataset folder, do not simulate")
    p.add_argument(
        "--seeds",
        type=int_at_least(1),
        default=1,
        metavar="N",
        help="train KSE-Net with N training seeds (the config's seed, +1, ...) and report its "
        "Table I cells as mean ± sd over them (sample sd; default 1)",
    )
    p.add_argument(
        "--engine",
        choices=("serial", "ray"),
        default="serial",
        help="where the trainings and Table I's rows run: serial (this process, default) or "
        "ray (Ray tasks; pip install 'kse[ray]'); the results are the same",
    )
    p.add_argument(
        "--address",
        default=None,
        help="with --engine ray: the cluster (auto, HOST:6379, ray://HOST:10001; default "
        "RAY_ADDRESS, else a local one)",
    )
    _common(p)
    p.set_defaults(func=_run_experiment)


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    over: dict[str, object] = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects KEY=JSON, got {item!r}")
        try:
            over[key] = json.loads(value)
        except json.JSONDecodeError:
            over[key] = value
    if args.seed is not None:
        over["seed"] = args.seed
    if args.device is not None:
        over["device"] = args.device
    if getattr(args, "dataset", None):
        over["dataset"] = args.dataset
    return over


def _go(config: str | None, profile: str, args: argparse.Namespace) -> int:
    from kse.net.repro import pin_cpu_kernels

    pin_cpu_kernels()  # before anything imports torch (docs/kse-net.md, "Reproducible training")
    from kse.experiment import ExperimentConfig, run_experiment

    with warnings.catch_warnings():  # an old flat key (--set epochs=3): say where it went
        warnings.filterwarnings("default", category=DeprecationWarning, module="kse")
        cfg = ExperimentConfig.load(config, profile=profile, overrides=_overrides(args))
    out = Path(args.out) if args.out else Path("runs") / cfg.name
    t0 = time.time()
    engine = getattr(args, "engine", "serial")
    if getattr(args, "address", None) is not None and engine != "ray":
        raise ValueError("--address: only with --engine ray")
    if engine == "ray":  # before any work: without ray, the one-line error naming the extra
        from kse.experiment.engine import import_ray

        try:
            import_ray()
        except ImportError as exc:
            raise ValueError(str(exc)) from None
    summary = run_experiment(
        cfg,
        out,
        progress=not args.no_progress,
        seeds=getattr(args, "seeds", 1),
        engine=engine,
        address=getattr(args, "address", None),
        rerun_from=args.rerun_from,
    )
    print()
    print((out / "table1.md").read_text())
    print("Fig. 3 coverage (68.3 / 95.4 / 99.7 %):")
    for r in summary["calibration"]:
        print(
            f"  {r['condition']:>6}  {r['model']:<26} {r['cov_68.3']:5.1f} / {r['cov_95.4']:5.1f}"
            f" / {r['cov_99.7']:5.1f}"
        )
    conf = out / "confidence.md"
    if conf.is_file():  # is this fix right? AUC-PR of the scores (docs/confidence.md)
        print("\nConfidence of the fixes against the place-recognition scores:\n")
        print(conf.read_text())
    print(
        f"\nwall time {time.time() - t0:.0f} s; report: {out / 'report.md'}; Table I: "
        f"{out / 'table1.md'} (+ .csv); Fig. 3: {out / 'fig3_calibration.png'}; trajectories: "
        + ", ".join(str(out / f) for f in summary["figures"]["trajectories"])
    )
    return 0


def _run_demo(args: argparse.Namespace) -> int:
    profile = "quick" if args.quick else (args.scale or "demo")
    return _go(None, profile, args)


def _run_experiment(args: argparse.Namespace) -> int:
    return _go(args.config, args.profile, args)
