# SPDX-License-Identifier: Apache-2.0
"""`kse track`: run the SPF or GSF over a CSV of fixes and car-frame mixtures (the same format as
the C++ program apps/kse_track), write the track CSV, the same track as TUM beside it (OUT with
the suffix .tum), and optionally a PNG plot and a ROS 2 bag (--rosbag; NavSatFix fixes only with
--origin LAT,LON[,H], the geodetic origin of the CSV's x east / y north metres)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from kse.cli._help import noise_scale_value
from kse.track.configure import RECOMMENDED, configuration_line

__all__ = [
    "add_error_args",
    "add_filter_args",
    "apply_error_args",
    "error_settings",
    "register_track",
]


def add_filter_args(p: argparse.ArgumentParser) -> None:
    """--filter, --gating and --level, whose defaults are the recommended configuration
    (kse.track.configure.RECOMMENDED), shared by kse track, kse localize and kse follow."""
    from kse import _core

    filters, gates = list(_core.FilterKind.__members__), list(_core.GatingMode.__members__)
    p.add_argument("--filter", choices=filters, metavar="NAME", default=RECOMMENDED["filter"],
                   help=" | ".join(filters))  # fmt: skip
    p.add_argument("--gating", choices=gates, metavar="NAME", default=RECOMMENDED["gating"],
                   help="|".join(gates))  # fmt: skip
    p.add_argument(
        "--level", type=float, default=RECOMMENDED["level"], help="rejection level 1 - alpha"
    )
    # TrackConfig.noise_scale_window: 20 for a model from another domain on sparse fixes with
    # the GSF; it hurts dense time-correlated fixes (docs/filters.md, "Noise scale"); "bank":
    # the scale bank (kse.track.bank, docs/filters.md "Scale bank"), offline only
    p.add_argument(
        "--noise-scale", type=noise_scale_value, default=0, metavar="W|bank",
        help="online sigma scale: W fixes, or bank",
    )  # fmt: skip


def window(args: argparse.Namespace) -> int:
    """TrackConfig.noise_scale_window of --noise-scale (0 with the bank)."""
    return 0 if args.noise_scale == "bank" else int(args.noise_scale)


def bank_line(args: argparse.Namespace, line: str) -> str:
    """The configuration line with the bank named (--noise-scale bank)."""
    if args.noise_scale != "bank":
        return line
    from kse.track.bank import DEFAULT_MEMBERS

    return (
        line
        + f"; a bank of {DEFAULT_MEMBERS} filters over the fixes' sigma scale (no correlated state)"
    )


def check_bank(args: argparse.Namespace) -> None:
    """--noise-scale bank runs without the correlated fix-error state: refuse its options."""
    if args.noise_scale == "bank" and (
        args.error_correlation is not None or args.error_share or args.error_tau is not None
    ):
        raise ValueError("--noise-scale bank: cannot be combined with --error-correlation, "
                         "--error-share or --error-tau (no correlated state)")  # fmt: skip


def add_error_args(p: argparse.ArgumentParser, group: Any = None) -> None:
    """The time-correlated fix-error options shared by `kse track` and `kse localize`, in
    ``group`` (default: a group of their own)."""
    g = group or p.add_argument_group("time-correlated fix errors (docs/filters.md)")
    g.add_argument(
        "--error-correlation",
        metavar="JSON",
        default=None,
        help="{share, tau} of kse experiment (localize: beside the model)",
    )
    g.add_argument(
        "--error-share", type=float, metavar="S", default=None, help="correlated share in [0, 1)"
    )
    g.add_argument("--error-tau", type=float, metavar="SEC", default=None, help="correlation time")


def apply_error_args(cfg: Any, args: argparse.Namespace, model: str | None = None) -> str:
    """Sets cfg.error_share / error_tau from the options (explicit values win over the file);
    returns a note saying where they came from."""
    return error_settings(cfg, args, model)[0]


def error_settings(
    cfg: Any, args: argparse.Namespace, model: str | None = None, per_regime: bool = False
) -> tuple[str, list[float] | None]:
    """kse.track.configure.error_settings with the values of add_error_args's options."""
    from kse.track.configure import error_settings as settings

    return settings(
        cfg, args.error_correlation, args.error_share, args.error_tau, model, per_regime
    )


def online_track_settings(
    args: argparse.Namespace, model: str | None
) -> tuple[Any, list[float] | None, str]:
    """kse localize's and kse follow's filter: the TrackConfig of add_filter_args's options, the
    error correlation of add_error_args's (per regime, next to ``model``) and the line that names
    the configuration. Returns (config, per-regime error sigmas or None, line)."""
    import kse

    cfg = kse.TrackConfig(
        filter=args.filter,
        gating=args.gating,
        reject_level=args.level,
        noise_scale_window=window(args),
    )
    check_bank(args)
    if args.noise_scale == "bank":  # no correlated state: the model's sizes are not read
        return cfg, None, bank_line(args, configuration_line(args.filter, args.gating, args.level,
                                                             "white fix errors"))  # fmt: skip
    note, regime = error_settings(cfg, args, model, per_regime=True)
    line = configuration_line(args.filter, args.gating, args.level, note, window(args))
    return cfg, regime, line


def _run(args: argparse.Namespace) -> int:
    import kse
    from kse.io.track_csv import read_track_csv, write_track_csv

    if Path(args.output).suffix == ".tum":
        raise ValueError(
            f"output: the track CSV must not end in .tum (the TUM file's), got {args.output}"
        )
    d = read_track_csv(args.input)
    cfg = kse.TrackConfig(
        filter=args.filter,
        gating=args.gating,
        reject_level=args.level,
        process_noise=kse.CtrvNoise(
            sigma_accel=args.sigma_accel, sigma_yaw_accel=args.sigma_yaw_accel
        ),
        sigma_points=kse.SigmaPointParams(alpha=args.alpha, beta=args.beta, kappa=args.kappa),
        gsf=kse.GsfOptions(max_components=args.max_components),
        noise_scale_window=window(args),
    )
    check_bank(args)
    note = apply_error_args(cfg, args)
    line = configuration_line(args.filter, args.gating, args.level, note, window(args))
    print(f"kse track: {bank_line(args, line)}")
    res: Any
    if args.noise_scale == "bank":
        from kse.track.bank import run_track_bank

        res = run_track_bank(d["t"], d["fixes"], d["mixtures"], cfg, ground_truth=d["ground_truth"])
    else:
        res = kse.run_track(d["t"], d["fixes"], d["mixtures"], cfg, d["ground_truth"])
    write_track_csv(args.output, d["t"], res)
    msg = f"kse track: {len(d['t'])} steps, {res.n_fixes} fixes, n_r = {res.n_r:.4f}"
    c = res.credibility
    if res.d_err is not None and c is not None:
        msg += f", d_err = {res.d_err:.3f} m, credibility = {c[0]:.3f}/{c[1]:.3f}/{c[2]:.3f}"
    ce = res.credibility_exact
    if ce is not None:
        msg += f", exact credibility = {ce[0]:.3f}/{ce[1]:.3f}/{ce[2]:.3f}, ANEES {res.anees:.2f}"
    if res.n_restarts:
        msg += f", {res.n_restarts} lost-track restarts ({res.n_consistent_restarts} consistent)"
    from kse.track.guard import track_guard

    guard = track_guard(res)
    msg += f", rejected {guard['rejected_share']:.0%} (longest run {res.longest_rejected_run})"
    if res.fix_error is not None:
        msg += f", raw fixes' error {res.fix_error:.3f} m"
    if "noise_scale_final" in guard:
        final, median = guard["noise_scale_final"], guard["noise_scale_median"]
        msg += f", noise scale {final:.2f} (median {median:.2f})"
    print(msg)
    if "warning" in guard:
        print(f"kse track: warning: {guard['warning']}", file=sys.stderr)
    _write_interchange(args, d, res)
    if args.plot:
        from kse.io.plotting import plot_track

        plot_track(
            args.plot,
            d["t"],
            res.states,
            res.covs,
            gt=d["ground_truth"],
            fixes=d["fixes"],
            rejected=res.rejected,
            every=args.every,
        )
    return 0


def _write_interchange(args: argparse.Namespace, d: dict[str, Any], res: Any) -> None:
    """OUT.tum beside the track CSV; the ROS 2 bag with --rosbag (fixes need --origin)."""
    from kse.io.outputs import fix_covariances_enu, write_tum

    states, ok = np.asarray(res.states), np.asarray(res.initialized, bool)
    tum = write_tum(Path(args.output).with_suffix(".tum"), d["t"], states, ok)  # checked in _run
    print(f"kse track: TUM trajectory {tum}")
    if args.rosbag is None:
        if args.origin is not None:
            raise ValueError("--origin is used only with --rosbag (for its NavSatFix fixes)")
        return
    from kse.frontend.geodesy import parse_origin
    from kse.io.rosbag import write_rosbag

    frame = parse_origin(args.origin)
    ll = fc = None
    if frame is not None:
        ll = frame.to_latlon(d["fixes"])
        fc = fix_covariances_enu(d["mixtures"], states[:, 2])
    else:
        print("kse track: no --origin: the bag has the filtered pose only (no /kse/fix)")
    write_rosbag(args.rosbag, d["t"], states, res.covs, ok, res.rejected, ll, fc)
    print(f"kse track: ROS 2 bag {args.rosbag}")


def register_track(subparsers: Any) -> None:
    from kse.cli._help import HelpFormatter

    p = subparsers.add_parser(
        "track", help="run a filter over fixes and mixtures (CSV)", description=__doc__,
        formatter_class=HelpFormatter,
    )  # fmt: skip
    p.add_argument("input", help="CSV: t,x,y,w0,sx0,sy0,rho0[,...][,gt_x,gt_y]")
    p.add_argument("output", help="track CSV to write")
    from kse import _core

    # the defaults are the recommended configuration (docs/experiment.md, configuration_line)
    add_filter_args(p)

    noise = _core.CtrvNoise()  # the library's defaults, so CLI and run_track agree
    p.add_argument("--sigma-accel", type=float, metavar="A", default=noise.sigma_accel,
                   help="process noise, m/s^2")  # fmt: skip
    p.add_argument("--sigma-yaw-accel", type=float, metavar="A", default=noise.sigma_yaw_accel,
                   help="process noise, rad/s^2")  # fmt: skip
    p.add_argument("--alpha", type=float, default=0.5, help="sigma-point spread")
    p.add_argument("--beta", type=float, default=2.0, help="sigma-point prior knowledge")
    p.add_argument("--kappa", type=float, default=0.0, help="sigma-point scaling")
    p.add_argument("--max-components", type=int, metavar="N", default=6, help="GSF mixture cap")
    add_error_args(p)
    p.add_argument("--plot", default=None, help="write a PNG of the track with ellipses")
    p.add_argument("--every", type=int, default=10, help="an ellipse every N steps")
    p.add_argument("--rosbag", default=None, help="also write a ROS 2 bag folder (kse[ros])")
    p.add_argument(
        "--origin", default=None, help="LAT,LON[,H] of the CSV's x/y frame (the bag's NavSatFix)"
    )
    p.set_defaults(func=_run)
