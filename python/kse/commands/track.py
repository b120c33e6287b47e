# SPDX-License-Identifier: Apache-2.0
"""`kse track`: run the SPF or GSF over a CSV of fixes and car-frame mixtures (the same format as
the C++ program apps/kse_track), write the track CSV, the same track as TUM beside it (OUT with
the suffix .tum), and optionally a PNG plot and a ROS 2 bag (--rosbag; NavSatFix fixes only with
--origin LAT,LON[,H], the geodetic origin of the CSV's x east / y north metres)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np


def read_track_csv(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Columns t,x,y,w0,sx0,sy0,rho0[,...][,gt_x,gt_y]; empty x, y = no fix."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    lines = p.read_text().splitlines()
    if not lines:
        raise ValueError(f"{p}: empty file (expected a header t,x,y,w0,sx0,sy0,rho0)")
    header = lines[0].strip().split(",")
    if header[:3] != ["t", "x", "y"]:
        raise ValueError(f"{p}: header must start with t,x,y,w0,sx0,sy0,rho0")
    data = np.genfromtxt(p, delimiter=",", skip_header=1, dtype=np.float64, ndmin=2)
    has_gt = header[-2:] == ["gt_x", "gt_y"]
    mix_cols = len(header) - 3 - (2 if has_gt else 0)
    if mix_cols < 4 or mix_cols % 4:
        raise ValueError(f"{p}: after t,x,y there must be 4 columns (w,sx,sy,rho) per component")
    n = data.shape[0]
    return {
        "t": data[:, 0],
        "fixes": data[:, 1:3],
        "mixtures": data[:, 3 : 3 + mix_cols].reshape(n, mix_cols // 4, 4),
        "ground_truth": data[:, -2:] if has_gt else None,
    }


# keys of error_correlation.json beside share and tau: the per-regime sizes (their filters need
# each fix's recalibration regime, so `kse localize` reads them and `kse track` does not), their
# fit, and the error model the experiment's val drives chose ("correlated": the share model;
# "regime": the per-regime sizes)
REGIME_KEYS = (
    "regime_sigma", "regime_scale", "regime_fit", "share_loss", "regime_loss", "error_model",
)  # fmt: skip


# The recommended configuration (docs/experiment.md): the Gaussian-sum filter with the mixture
# chi2 gate at 1 %, and the time-correlated fix-error state of error_correlation.json. The
# defaults of kse localize and kse track.
RECOMMENDED = ("gsf", "mixture_chi2", 0.01)


def configuration_line(filt: str, gating: str, level: float, errors: str) -> str:
    """One line naming the filter configuration a run uses, and whether it is the recommended
    one (printed at the start of kse localize and kse track)."""
    gate = "no gate" if gating == "none" else f"{gating} gate at {100 * level:g} %"
    same = (filt, gating, level) == RECOMMENDED
    correlated = not errors.startswith("white")
    if same and correlated:
        tag = "the recommended configuration"
    elif same:
        tag = "the recommended configuration without its correlated fix-error state"
    else:
        tag = "not the recommended gsf + mixture_chi2 at 1 % (docs/experiment.md)"
    return f"configuration: {filt}, {gate}, {errors} -- {tag}"


def add_error_args(p: argparse.ArgumentParser, group: Any = None) -> None:
    """The time-correlated fix-error options shared by `kse track` and `kse localize`, in
    ``group`` (default: a group of their own)."""
    g = group or p.add_argument_group("time-correlated fix errors (docs/filters.md)")
    g.add_argument(
        "--error-correlation",
        metavar="JSON",
        default=None,
        help="{share, tau}: error_correlation.json of kse experiment (kse localize: the "
        "one beside the model by default)",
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
    """apply_error_args, and with ``per_regime`` (kse localize: it has each fix's D_kpm, so the
    model's recalibration regime) the experiment's per-regime sizes of the correlated part when
    the file holds them, its val drives chose them (error_model "regime", or no choice recorded)
    and --error-share is not given: then cfg.error_share = 0, tau from the file, and the sizes
    are returned for run_track's error_sigma (docs/filters.md)."""
    from kse.error_correlation import ErrorCorrelation

    path = args.error_correlation
    note = "white fix errors"
    if path is None and model is not None:
        beside = Path(model).with_name("error_correlation.json")
        path = str(beside) if beside.is_file() else None
        if path is None and args.error_share is None:
            note = (
                f"white fix errors: no {beside.name} beside the model (kse experiment writes "
                "it; or give --error-correlation FILE), so the correlated fix-error state is off"
            )
    note_choice = ""
    regime: list[float] | None = None
    if path is not None:
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--error-correlation: cannot read {path}: {e}") from e
        max_sigma = raw.pop("max_sigma", None) if isinstance(raw, dict) else None
        if isinstance(raw, dict):
            regime = raw.get("regime_sigma")
            choice = raw.get("error_model", "regime")
            if choice not in ("regime", "correlated"):
                raise ValueError(
                    f"{path}: error_model: must be 'regime' or 'correlated', got {choice!r}"
                )
            if choice == "correlated" and regime is not None:
                regime = None
                note_choice = " (the share model: the val drives' choice)"
            for key in REGIME_KEYS:
                raw.pop(key, None)
        c = ErrorCorrelation.from_json(raw)
        cfg.error_share, cfg.error_tau = c.share, c.tau
        if max_sigma is not None:
            cfg.error_max_sigma = float(max_sigma)
        note = f"fix-error correlation from {path}{note_choice}"
        if regime is not None and not (
            isinstance(regime, list)
            and regime
            and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in regime)
        ):
            raise ValueError(f"{path}: regime_sigma: must be a list of sizes > 0 m, got {regime!r}")
    if args.error_share is not None:
        cfg.error_share = args.error_share
        note = "fix-error correlation from the options"
        regime = None
    if args.error_tau is not None:
        cfg.error_tau = args.error_tau
    if per_regime and regime is not None:
        cfg.error_share = 0.0
        cfg.error_max_sigma = math.inf
        sizes = ", ".join(f"{v:.2f}" for v in regime)
        note = f"{note} (per regime: {sizes} m, tau {cfg.error_tau:g} s)"
        return note, [float(v) for v in regime]
    return f"{note} (share {cfg.error_share:g}, tau {cfg.error_tau:g} s)", None


def _run(args: argparse.Namespace) -> int:
    import kse
    from kse._io import atomic_write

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
    )
    note = apply_error_args(cfg, args)
    print(f"kse track: {configuration_line(args.filter, args.gating, args.level, note)}")
    res = kse.run_track(d["t"], d["fixes"], d["mixtures"], cfg, d["ground_truth"])
    cols = [d["t"][:, None], res.states, res.covs[:, 0, 0:2], res.covs[:, 1, 1:2]]
    cols += [res.rejected[:, None].astype(float), res.initialized[:, None].astype(float)]
    header = "t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized"
    if res.error is not None and res.level is not None:
        cols += [res.error[:, None], res.level[:, None]]
        header += ",error,level"
    with atomic_write(args.output, "path") as tmp:
        np.savetxt(tmp, np.hstack(cols), delimiter=",", header=header, comments="", fmt="%.17g")
    msg = f"kse track: {len(d['t'])} steps, {res.n_fixes} fixes, n_r = {res.n_r:.4f}"
    c = res.credibility
    if res.d_err is not None and c is not None:
        msg += f", d_err = {res.d_err:.3f} m, credibility = {c[0]:.3f}/{c[1]:.3f}/{c[2]:.3f}"
    ce = res.credibility_exact
    if ce is not None:
        msg += f", exact credibility = {ce[0]:.3f}/{ce[1]:.3f}/{ce[2]:.3f}, ANEES {res.anees:.2f}"
    if res.n_restarts:
        msg += f", {res.n_restarts} lost-track restarts ({res.n_consistent_restarts} consistent)"
    from kse.frontend.localize import track_guard

    guard = track_guard(res)
    msg += f", rejected {guard['rejected_share']:.0%} (longest run {res.longest_rejected_run})"
    if res.fix_error is not None:
        msg += f", raw fixes' error {res.fix_error:.3f} m"
    print(msg)
    if "warning" in guard:
        print(f"kse track: warning: {guard['warning']}", file=sys.stderr)
    _write_interchange(args, d, res)
    if args.plot:
        from kse.plotting import plot_track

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


def _parse_origin(text: str | None) -> Any:
    """--origin LAT,LON[,H] as a kse.frontend.geodesy.LocalFrame (None: not given)."""
    from kse.frontend.geodesy import LocalFrame

    if text is None:
        return None
    try:
        parts = [float(v) for v in text.split(",")]
        if len(parts) not in (2, 3):
            raise ValueError
    except ValueError:
        raise ValueError(f"--origin must be LAT,LON[,H] in degrees, got {text!r}") from None
    try:
        return LocalFrame(*parts)
    except ValueError as exc:
        raise ValueError(f"--origin {text!r}: {exc}") from None


def _write_interchange(args: argparse.Namespace, d: dict[str, Any], res: Any) -> None:
    """OUT.tum beside the track CSV; the ROS 2 bag with --rosbag (fixes need --origin)."""
    from kse.outputs import fix_covariances_enu, write_tum

    states, ok = np.asarray(res.states), np.asarray(res.initialized, bool)
    tum = write_tum(Path(args.output).with_suffix(".tum"), d["t"], states, ok)  # checked in _run
    print(f"kse track: TUM trajectory {tum}")
    if args.rosbag is None:
        if args.origin is not None:
            raise ValueError("--origin is used only with --rosbag (for its NavSatFix fixes)")
        return
    from kse.rosbag import write_rosbag

    frame = _parse_origin(args.origin)
    ll = fc = None
    if frame is not None:
        ll = frame.to_latlon(d["fixes"])
        fc = fix_covariances_enu(d["mixtures"], states[:, 2])
    else:
        print("kse track: no --origin: the bag has the filtered pose only (no /kse/fix)")
    write_rosbag(args.rosbag, d["t"], states, res.covs, ok, res.rejected, ll, fc)
    print(f"kse track: ROS 2 bag {args.rosbag}")


def register_track(subparsers: Any) -> None:
    from kse.commands._help import HelpFormatter

    p = subparsers.add_parser(
        "track", help="run a filter over fixes and mixtures (CSV)", description=__doc__,
        formatter_class=HelpFormatter,
    )  # fmt: skip
    p.add_argument("input", help="CSV: t,x,y,w0,sx0,sy0,rho0[,...][,gt_x,gt_y]")
    p.add_argument("output", help="track CSV to write")
    from kse import _core

    # the defaults are the recommended configuration (docs/experiment.md, configuration_line)
    p.add_argument("--filter", choices=list(_core.FilterKind.__members__), default=RECOMMENDED[0],
                   help="sigma-point or Gaussian-sum filter")  # fmt: skip
    p.add_argument("--gating", choices=list(_core.GatingMode.__members__), default=RECOMMENDED[1],
                   help="outlier gate of the fixes")  # fmt: skip
    p.add_argument("--level", type=float, default=RECOMMENDED[2], help="rejection level 1 - alpha")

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
