# SPDX-License-Identifier: Apache-2.0
"""`kse follow`: localize a stream of images as they come, one NDJSON line per frame as soon as
the frame is done (kse.app.localizer.Localizer; docs/frontend.md, "Online").

Input: image paths on standard input, one per line, optionally with the frame's time stamp
(``PATH`` or ``PATH,T`` or ``PATH T``, T in seconds; without one, frame i is at i / --fps), or
with --watch DIR the image files that appear in a folder (in name order). Output, on standard
output (or --out FILE), one JSON object per line:

- ``{"type": "frame", "line": n, "frame": i, ...}``: the frame's fix (or ``no_fix_reason``),
  its KSE-Net mixture in the car and east-north frames, and ``track``: the filter's row of
  this step (state, position covariance, ``rejected`` and the gate statistic);
  ``track.final`` is false while a start waits for the fixes that decide it;
- ``{"type": "final", "frame": i, "track": ...}``: the final row of a frame whose row was
  provisional, once the start is decided (every provisional frame gets exactly one);
- ``{"type": "error", "line": n, "image": ..., "error": ...}``: an input that could not be
  read or localized; the stream goes on without it (frames count the good inputs only;
  ``line`` counts every input, from 0).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from kse.cli.track import add_error_args, add_filter_args, online_track_settings

__all__ = ["parse_line", "register_follow"]


def parse_line(line: str) -> tuple[str, float | None]:
    """(path, time or None) of one input line: ``PATH``, ``PATH,T`` or ``PATH T``."""
    text = line.strip()
    for sep in (",", " ", "\t"):
        head, _, tail = text.rpartition(sep)
        if head and tail:
            try:
                t = float(tail)
            except ValueError:
                continue
            if not math.isfinite(t):
                raise ValueError(f"time stamp must be finite, got {tail!r}")
            return head.strip(), t
    return text, None


def _stdin_frames(stream: IO[str]) -> Iterator[tuple[str, float | None]]:
    for line in stream:
        if line.strip() and not line.lstrip().startswith("#"):
            yield parse_line(line)


def _watched_frames(folder: Path, poll: float, max_idle: float) -> Iterator[tuple[str, None]]:
    """The names of new image files of ``folder`` in name order, polled every ``poll`` s; ends after
    ``max_idle`` s without a new file (inf: never)."""
    from kse.frontend.queries import IMAGE_SUFFIXES

    if not folder.is_dir():
        raise FileNotFoundError(f"--watch: folder not found: {folder}")
    seen: set[str] = set()
    idle_since = time.monotonic()
    while True:
        new = sorted(
            p.name
            for p in folder.iterdir()
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.name not in seen
        )
        for name in new:
            seen.add(name)
            yield name, None
        if new:
            idle_since = time.monotonic()
        elif time.monotonic() - idle_since >= max_idle:
            return
        time.sleep(poll)


def _emit(out: IO[str], obj: dict[str, Any]) -> None:
    out.write(json.dumps(obj) + "\n")
    out.flush()


def _emit_final(out: IO[str], loc: Any, rows: list[Any], provisional: set[int]) -> None:
    from kse.app.localizer import row_dict

    for r in rows:
        if int(r.index) in provisional:
            provisional.discard(int(r.index))
            _emit(out, {"type": "final", "frame": int(r.index), "track": row_dict(r)})


def _localizer(args: argparse.Namespace) -> Any:
    from kse.app.localizer import Localizer
    from kse.cli.frontend import fix_rule_of, label_source, min_inliers_for, verify_config
    from kse.frontend.matching import MnnRatioMatcher

    if args.noise_scale == "bank":
        raise ValueError("--noise-scale bank: the scale bank runs over a whole drive (kse track, "
                         "kse localize); kse follow is online: use a window W")  # fmt: skip
    cfg, regime, line = online_track_settings(args, args.model)
    print(f"kse follow: {line}", file=sys.stderr)
    verify = verify_config(args)
    return Localizer(
        args.index, args.model, cfg, top_n=args.top_n, matcher=MnnRatioMatcher(ratio=args.ratio),
        labels=label_source(args), verify=verify,
        min_inliers=min_inliers_for(args.min_inliers, verify), regime_sigma=regime,
        fix_rule=fix_rule_of(args),
    )  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    if not args.fps > 0:
        raise ValueError(f"--fps must be > 0, got {args.fps}")
    loc = _localizer(args)
    frames = (
        _watched_frames(Path(args.watch), args.poll, args.max_idle)
        if args.watch is not None
        else _stdin_frames(sys.stdin)
    )
    root = args.watch if args.watch is not None else args.root
    out = open(args.out, "w") if args.out is not None else sys.stdout  # noqa: SIM115
    provisional: set[int] = set()
    last_t = -math.inf
    try:
        for i, (path, t) in enumerate(frames):
            t = i / args.fps if t is None else t
            try:
                if not t > last_t:
                    raise ValueError(f"time stamp {t:g} s is not after the previous {last_t:g} s")
                r = loc.localize(path, t, root=root)
            except (OSError, ValueError) as exc:
                _emit(out, {"type": "error", "line": i, "image": path, "error": str(exc)})
                continue
            last_t = t
            _emit(out, {"type": "frame", "line": i, **r.to_json()})
            if not r.track.final:
                provisional.add(int(r.track.index))
            _emit_final(out, loc, loc.final_rows(), provisional)
        _emit_final(out, loc, loc.finish(), provisional)
    finally:
        if out is not sys.stdout:
            out.close()
    return 0


def register_follow(subparsers: Any) -> None:
    from kse.cli.frontend import add_label_args, add_verify_args, command_parser

    p = command_parser(
        subparsers, "follow", "--index DIR --model PT [--watch DIR] < paths",
        "localize images as they come: one NDJSON line per frame (fix, mixture, filter state)",
    )  # fmt: skip
    p.description = __doc__
    p.add_argument("--index", metavar="DIR", required=True, help="index folder from kse index")
    p.add_argument("--model", metavar="PT", required=True, help="TorchScript KSE-Net (kse export)")
    p.add_argument("--watch", metavar="DIR", default=None,
                   help="follow the images that appear in DIR (default: stdin)")  # fmt: skip
    p.add_argument("--root", metavar="DIR", default=None,
                   help="the paths are relative to DIR (and --labels mirror them)")  # fmt: skip
    p.add_argument("--out", metavar="FILE", default=None, help="NDJSON file (default: stdout)")
    add_filter_args(p)
    add_label_args(p)
    g = p.add_argument_group("retrieval and matching")
    g.add_argument("--top-n", type=int, metavar="N", default=10, help="candidates per query")
    g.add_argument("--ratio", type=float, default=0.8, help="Lowe ratio threshold")
    add_verify_args(p)
    g = p.add_argument_group("stream")
    g.add_argument("--fps", type=float, default=10.0, help="frame rate of lines without a time")
    g.add_argument("--poll", type=float, metavar="SEC", default=0.5, help="--watch: poll interval")
    g.add_argument("--max-idle", type=float, metavar="SEC", default=math.inf,
                   help="--watch: stop after SEC without a new image (default: never)")  # fmt: skip
    g = p.add_argument_group("tracking")
    add_error_args(p, g)
    p.add_argument("--device", default="cpu", help="torch device of learned models")
    p.set_defaults(func=_run)
