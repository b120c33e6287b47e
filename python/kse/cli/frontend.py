# SPDX-License-Identifier: Apache-2.0
"""``kse index`` / ``kse match`` / ``kse localize``: the image front end on the command line
(docs/frontend.md).

- ``kse index --manifest refs.csv --out INDEX``: local features + VLAD of the reference images.
- ``kse match --index INDEX --manifest queries.csv --out DATASET``: fixes + keypoint matches of
  the query images, written as a kse dataset (``kse train`` / ``kse experiment`` read it); or
  ``kse match --hloc-features F --hloc-matches M --hloc-pairs P --references refs.csv ...`` to
  turn hloc outputs into the same dataset.
- ``kse localize --index INDEX --images DIR --model kse_net.pt --out OUT``: fixes, KSE-Net
  mixtures and the filtered track (CSV, GeoJSON, PNG with uncertainty ellipses).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from kse.cli.track import add_error_args, add_filter_args, online_track_settings
from kse.frontend.geodesy import parse_origin

if TYPE_CHECKING:
    from kse.frontend.query_shards import DriveTask


def _extractor(args: argparse.Namespace) -> Any:
    from kse.frontend.features import extractor_from_spec

    return extractor_from_spec(args.features, max_keypoints=args.max_keypoints, device=args.device)


def label_source(args: argparse.Namespace) -> Any:
    from kse.frontend.semantics import make_label_source

    return make_label_source(args.segmenter, args.labels, device=args.device)


def add_label_args(p: Any) -> None:
    p.add_argument(
        "--segmenter", metavar="PT", default=None,
        help="TorchScript segmenter for keypoint classes",
    )  # fmt: skip
    p.add_argument(
        "--labels", metavar="DIR", default=None, help="or trainId PNGs mirroring the images"
    )


def _add_performance(p: argparse.ArgumentParser, restart: bool = False) -> Any:
    g = p.add_argument_group("performance")
    g.add_argument(
        "--jobs", type=int, metavar="N", default=None,
        help="frames at once (default: all usable cores)",
    )  # fmt: skip
    g.add_argument("--device", default="cpu", help="torch device of learned models")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")
    if restart:
        g.add_argument("--restart", action="store_true", help="ignore partial results")
    return g


def _add_layout(p: argparse.ArgumentParser, fps: bool = False) -> None:
    from kse.frontend.exif import DEFAULT_FPS
    from kse.frontend.layouts import LAYOUTS

    g = p.add_argument_group("dataset layouts of --manifest (docs/frontend.md)")
    g.add_argument(
        "--layout", choices=LAYOUTS, metavar="NAME", default="auto",
        help=" | ".join(x for x in LAYOUTS if x != "auto"),
    )  # fmt: skip
    g.add_argument("--utm-zone", metavar="ZONE", default=None, help="e.g. 17T, 54S (dbstruct)")
    g.add_argument("--vpr-split", metavar="NAME", default=None, help="images/<split> of vpr")
    if fps:
        g.add_argument("--fps", type=float, default=DEFAULT_FPS,
                       help="frame rate of photos without capture times")  # fmt: skip


def _add_images(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--images", metavar="DIR", default=None,
        help=f"EXIF-geotagged photos{what}; or the --manifest's root",
    )  # fmt: skip
    p.add_argument(
        "--manifest", metavar="PATH", default=None,
        help="CSV of paths, times, positions; or a dataset",
    )  # fmt: skip


BACKENDS = ["auto", "numpy", "faiss", "faiss-ivf"]
NEED_IMAGES = "give --images DIR (a folder of EXIF-geotagged photos) or --manifest CSV"


def _read_input(args: argparse.Namespace, frame: Any) -> Any:
    """The images as a kse Manifest: --manifest of any layout (--images: its image root), or
    --images alone, a folder of EXIF-geotagged photos (the exif layout), in every command."""
    from kse.frontend.layouts import read_layout

    src, images, layout = args.manifest, args.images, args.layout
    if src is None:
        if images is None:
            raise ValueError(f"{NEED_IMAGES} (or a dataset folder, see --layout)")
        if layout not in ("auto", "exif"):
            raise ValueError(
                f"--layout {layout} reads --manifest: give --manifest PATH (--images alone is "
                "a folder of EXIF-geotagged photos)"
            )
        src, images, layout = images, None, "exif"
    return read_layout(
        src, layout, images, frame=frame, utm_zone=args.utm_zone, split=args.vpr_split,
        fps=getattr(args, "fps", None),
    )  # fmt: skip


def add_verify_args(p: argparse.ArgumentParser) -> None:
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS
    from kse.frontend.verify import FIX_RULES, METHODS, FixRule, VerifyConfig

    d = VerifyConfig()
    g = p.add_argument_group("verification of each candidate pair (USAC)")
    g.add_argument(
        "--min-inliers", type=int, metavar="N", default=None,
        help=f"inliers for a fix (default {DEFAULT_MIN_INLIERS}; --verify none: 0)",
    )  # fmt: skip
    g.add_argument("--fix-rule", choices=FIX_RULES, metavar="RULE", default=FixRule().kind,
                   help=" | ".join(FIX_RULES))  # fmt: skip
    g.add_argument("--verify", choices=METHODS, default=d.method, help="none: rank raw matches")
    g.add_argument("--verify-threshold", type=float, metavar="PX", default=d.threshold,
                   help="inlier distance")  # fmt: skip
    g.add_argument("--verify-confidence", type=float, metavar="P", default=d.confidence,
                   help="USAC confidence")  # fmt: skip
    g.add_argument("--verify-iterations", type=int, metavar="N", default=d.max_iterations,
                   help="USAC iterations at most")  # fmt: skip
    g.add_argument("--verify-min-matches", type=int, metavar="N", default=d.min_matches,
                   help="fewest raw matches to verify")  # fmt: skip
    g.add_argument("--verify-seed", type=int, metavar="N", default=d.seed, help="USAC seed")


def verify_config(args: argparse.Namespace) -> Any:
    from kse.frontend.verify import VerifyConfig

    return VerifyConfig(
        method=args.verify,
        threshold=args.verify_threshold,
        confidence=args.verify_confidence,
        max_iterations=args.verify_iterations,
        min_matches=args.verify_min_matches,
        seed=args.verify_seed,
    )


# -- kse index ---------------------------------------------------------------------------------


def command_parser(subparsers: Any, name: str, usage: str, description: str) -> Any:
    from kse.cli._help import HelpFormatter

    return subparsers.add_parser(
        name, help=description.split(";")[0], usage=f"%(prog)s {usage} [options]",
        description=f"{description} (docs/frontend.md)", formatter_class=HelpFormatter,
    )  # fmt: skip


def register_index(subparsers: Any) -> None:
    p = command_parser(
        subparsers, "index", "(--images DIR | --manifest PATH) --out DIR",
        "build the reference index from an image folder; local features + VLAD",
    )  # fmt: skip
    _add_images(p, "")
    p.add_argument("--out", metavar="DIR", required=True, help="index folder to write")
    p.add_argument("--origin", metavar="LAT,LON[,H]", default=None, help="of the local frame")
    p.add_argument("--features", default="sift", help="sift | xfeat | torchscript:MODEL.pt")
    p.add_argument("--max-keypoints", type=int, metavar="N", default=2000, help="per image")
    p.add_argument("--descriptors", metavar="DTYPE", default="float32",
                   help="float32 | float16 (half the disk; exact for sift)")  # fmt: skip
    add_label_args(p)
    g = p.add_argument_group("global descriptors (retrieval)")
    g.add_argument("--clusters", type=int, metavar="N", default=64, help="VLAD codebook size")
    g.add_argument("--pca", type=int, metavar="N", default=256, help="VLAD PCA dim (0: none)")
    g.add_argument("--seed", type=int, default=0, help="of the codebook and the IVF")
    g.add_argument("--global-descriptors", metavar="H5", default=None,
                   help="hloc global descriptors instead of VLAD")  # fmt: skip
    g.add_argument(
        "--backend", default="exact", choices=["exact", "faiss-ivf"],
        help="exact | faiss-ivf (large maps; faiss-cpu)",
    )  # fmt: skip
    g.add_argument("--nprobe", type=int, metavar="N", default=32, help="IVF cells a query visits")
    _add_layout(p)
    _add_performance(p)
    _add_engine(p)
    p.set_defaults(func=_run_index)


def _add_engine(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scale-out (docs/scale-out.md)")
    g.add_argument(
        "--engine", choices=["serial", "ray"], default=None,
        help="build in shards: serial (this process) or ray (kse[ray]); default: one process",
    )  # fmt: skip
    g.add_argument("--address", metavar="ADDR", default=None,
                   help="Ray cluster to join (default RAY_ADDRESS, else a local one)")  # fmt: skip
    g.add_argument("--shard-size", type=int, metavar="N", default=256, help="images per shard")


def _run_index(args: argparse.Namespace) -> int:
    from kse.frontend.ann import IvfConfig
    from kse.frontend.index import build_index, check_descriptors
    from kse.frontend.retrieval import VladConfig

    if args.engine is None and (args.address is not None or args.shard_size != 256):
        raise ValueError("--address and --shard-size: only with --engine serial or ray")
    check_descriptors(args.descriptors, "--descriptors")
    m = _read_input(args, parse_origin(args.origin))
    vc = VladConfig(n_clusters=args.clusters, pca_dim=args.pca or None, seed=args.seed)
    ivf = IvfConfig(nprobe=args.nprobe, seed=args.seed) if args.backend == "faiss-ivf" else None
    if args.engine is not None:
        idx = _index_sharded(args, m, vc, ivf)
    else:
        idx = build_index(
            m,
            args.out,
            _extractor(args),
            labels=label_source(args),
            vlad_config=vc,
            global_descriptors=args.global_descriptors,
            progress=not args.no_progress,
            jobs=args.jobs,
            ivf=ivf,
            descriptors=args.descriptors,
        )
    print(
        f"kse index: {len(idx)} reference images in {len(idx.traversals)} traversal(s), "
        f"global descriptors {idx.global_index.dim}-D ({idx.meta['global']['kind']}) -> {args.out}"
    )
    return 0


def _index_sharded(args: argparse.Namespace, m: Any, vc: Any, ivf: Any) -> Any:
    from kse.app.engines import WorkerEnvironmentError, make_engine
    from kse.frontend.shards import build_index_sharded

    try:  # no ray, or workers without this kse: the user's to fix, one line
        engine = make_engine(args.engine, args.address, progress=not args.no_progress)
    except (ImportError, WorkerEnvironmentError) as exc:
        raise ValueError(str(exc)) from exc
    try:
        idx = build_index_sharded(
            m, args.out, _extractor(args), label_source(args), vc, engine, args.shard_size, ivf,
            args.global_descriptors, args.jobs, args.descriptors,
        )  # fmt: skip
    finally:
        close = getattr(engine, "close", None)
        if close is not None:
            close()
    ran = ", ".join(f"{v} {k}" for k, v in sorted(engine.executed.items())) or "none"
    print(f"kse index: engine {args.engine}: shard tasks run: {ran}")
    return idx


# -- kse match ---------------------------------------------------------------------------------


def register_match(subparsers: Any) -> None:
    p = command_parser(
        subparsers, "match", "--index DIR (--images DIR | --manifest PATH) --out DIR",
        "localise query images: fixes + D_kpm dataset; for kse train / kse experiment",
    )  # fmt: skip
    p.add_argument("--index", metavar="DIR", default=None, help="index folder from kse index")
    _add_images(p, "")
    p.add_argument("--out", metavar="DIR", required=True, help="dataset folder (or extend one)")
    p.add_argument("--split", default="eval", choices=["train", "val", "eval"],
                   help="of the query traversals")  # fmt: skip
    p.add_argument("--top-n", type=int, metavar="N", default=10, help="candidates per query")
    add_label_args(p)
    g = p.add_argument_group("retrieval and matching")
    g.add_argument("--ratio", type=float, default=0.8, help="Lowe ratio threshold")
    g.add_argument("--global-descriptors", metavar="H5", default=None,
                   help="hloc global descriptors of the queries")  # fmt: skip
    g.add_argument("--backend", default="auto", choices=BACKENDS, metavar="NAME",
                   help=" | ".join(BACKENDS))  # fmt: skip
    add_verify_args(p)
    _add_layout(p, fps=True)
    g = p.add_argument_group("outputs")
    g.add_argument("--export-hloc", metavar="DIR", default=None, help="also hloc files there")
    g = p.add_argument_group("from hloc outputs (instead of --index)")
    g.add_argument("--hloc-features", metavar="H5", default=None, help="of the queries")
    g.add_argument("--hloc-ref-features", metavar="H5", default=None,
                   help="of the references (default: --hloc-features)")  # fmt: skip
    g.add_argument("--hloc-matches", metavar="H5", default=None, help="matches.h5")
    g.add_argument("--hloc-pairs", metavar="TXT", default=None, help="query reference pairs")
    g.add_argument("--references", metavar="CSV", default=None, help="the reference images")
    _add_performance(p, restart=True)
    g = p.add_argument_group("scale-out (docs/scale-out.md)")
    _add_query_engine(g, "match the queries in shards (default: no shards)", shards=True)
    p.set_defaults(func=_run_match)


QUERY_SHARD_SIZE = 64  # kse.frontend.query_shards.DEFAULT_QUERY_SHARD_SIZE


def _add_query_engine(g: Any, what: str, shards: bool = False) -> None:
    """--engine and --address (and --shard-size) of kse match / kse localize, in group g (one
    line each: kse localize --help fits a screen)."""
    g.add_argument("--engine", choices=["serial", "ray"], default=None, help=what)
    g.add_argument("--address", metavar="ADDR", default=None,
                   help="Ray cluster (default RAY_ADDRESS, else local)")  # fmt: skip
    if shards:
        g.add_argument("--shard-size", type=int, metavar="N", default=QUERY_SHARD_SIZE,
                       help="query images per shard")  # fmt: skip


def _engine_of(args: argparse.Namespace) -> Any:
    """The engine of --engine / --address; a missing ray or workers without this kse are the
    user's to fix: a ValueError of one line."""
    from kse.app.engines import WorkerEnvironmentError, make_engine

    try:
        return make_engine(args.engine, args.address, progress=not args.no_progress)
    except (ImportError, WorkerEnvironmentError) as exc:
        raise ValueError(str(exc)) from exc


def _close_engine(engine: Any) -> None:
    close = getattr(engine, "close", None)
    if close is not None:
        close()


def _run_match(args: argparse.Namespace) -> int:
    from kse.frontend.pipeline import to_traversal, write_dataset
    from kse.frontend.queries import check_same_frame, query_traversals

    _check_match_engine(args)
    if args.hloc_features or args.hloc_matches or args.hloc_pairs:
        return _run_match_hloc(args)
    if args.index is None:
        raise ValueError("give --index (or the --hloc-* inputs)")
    from kse.frontend.index import ReferenceIndex
    from kse.frontend.matching import MnnRatioMatcher

    idx = ReferenceIndex.load(args.index, backend=args.backend)
    m = _read_input(args, idx.frame)
    check_same_frame(idx.frame, m)
    labels = label_source(args)
    matcher = MnnRatioMatcher(ratio=args.ratio)
    verify = verify_config(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    exporter = _HlocExporter(Path(args.export_hloc), idx) if args.export_hloc else None
    sharded = None
    if args.engine is not None:
        sharded = _match_sharded(args, idx, m, matcher, labels, verify, out)
    trs = []
    summary: dict[str, Any] = {}
    for q in query_traversals(m):
        if sharded is not None:
            res, keypoints = sharded[q.name]
        else:
            res, keypoints = _match_traversal(args, idx, m, q, matcher, labels, verify, exporter)
        attrs = {"top_n": args.top_n, "verify": verify.config(), "min_inliers": args.min_inliers,
                 "fix_rule": fix_rule_of(args).config()}  # fmt: skip
        tr = to_traversal(idx.refs, q, res, split=args.split, attrs=attrs)
        trs.append(tr)
        summary[q.name] = _report_traversal(
            idx, q, res, tr, verify, args.min_inliers, keypoints, fix_rule_of(args)
        )
    _write_match_summary(out, summary)
    write_dataset(out, idx.refs, trs, meta={"index": str(Path(args.index).resolve())})
    if (out / ".partial").is_dir() and not any((out / ".partial").iterdir()):
        (out / ".partial").rmdir()
    if exporter is not None:
        exporter.close()
        print(f"kse match: hloc files in {args.export_hloc}")
    print(f"kse match: dataset {out}")
    return 0


def _check_match_engine(args: argparse.Namespace) -> None:
    """ValueError for --address / --shard-size without --engine, --export-hloc or the --hloc-*
    inputs with it."""
    if args.engine is None and (args.address is not None or args.shard_size != QUERY_SHARD_SIZE):
        raise ValueError("--address and --shard-size: only with --engine serial or ray")
    if args.engine is not None and args.export_hloc is not None:
        raise ValueError("--export-hloc: not with --engine (the hloc files are written in one "
                         "process; leave out --engine)")  # fmt: skip
    if args.engine is not None and (args.hloc_features or args.hloc_matches or args.hloc_pairs):
        raise ValueError("--engine: not with the --hloc-* inputs (they are read, not matched)")
    if args.shard_size < 1:
        raise ValueError(f"--shard-size: must be >= 1, got {args.shard_size}")


def _match_traversal(
    args: argparse.Namespace, idx: Any, m: Any, q: Any, matcher: Any, labels: Any, verify: Any,
    exporter: Any,
) -> tuple[Any, list[int]]:  # fmt: skip
    """One query traversal in this process (no --engine): its results and the keypoints of
    each query image processed (not those of a checkpoint)."""
    from kse.frontend.hloc import read_global_descriptors
    from kse.frontend.pipeline import localize_images

    keypoints: list[int] = []

    def on_query(rel: str, fq: Any, row: int, mm: Any) -> None:
        keypoints.append(len(fq))
        if exporter is not None:
            exporter.add(rel, fq, row, mm)

    g = None
    if args.global_descriptors:
        _, g = read_global_descriptors(args.global_descriptors, q.paths)
    ck = Path(args.out) / ".partial" / q.name
    if (args.restart or exporter is not None) and ck.exists():
        shutil.rmtree(ck)
    res = localize_images(
        idx, q.paths, m.root, matcher=matcher, labels=labels, top_n=args.top_n,
        global_descriptors=g, checkpoint=ck, progress=not args.no_progress, on_query=on_query,
        verify=verify, min_inliers=args.min_inliers, jobs=args.jobs, fix_rule=fix_rule_of(args),
    )  # fmt: skip
    return res, keypoints


def _match_sharded(
    args: argparse.Namespace, idx: Any, m: Any, matcher: Any, labels: Any, verify: Any, out: Path
) -> dict[str, tuple[Any, list[int]]]:
    """Every query traversal in shards on --engine (kse.frontend.query_shards)."""
    from kse.frontend.hloc import read_global_descriptors
    from kse.frontend.queries import query_traversals
    from kse.frontend.query_shards import match_sharded

    qs = query_traversals(m)
    g = None
    if args.global_descriptors:
        g = {q.name: read_global_descriptors(args.global_descriptors, q.paths)[1] for q in qs}
    engine = _engine_of(args)
    try:
        got = match_sharded(
            idx, qs, m.root, out, engine, args.shard_size, matcher=matcher, labels=labels,
            top_n=args.top_n, verify=verify, min_inliers=args.min_inliers,
            global_descriptors=g, backend=args.backend, jobs=args.jobs, restart=args.restart,
            fix_rule=fix_rule_of(args),
        )  # fmt: skip
    finally:
        _close_engine(engine)
    total = sum(-(-len(q.paths) // args.shard_size) for q in qs)
    ran = engine.executed.get("queries", 0)
    print(f"kse match: engine {args.engine}: query shard tasks run: {ran} of {total}")
    return got


def _report_traversal(
    idx: Any,
    q: Any,
    res: Any,
    tr: Any,
    verify: Any,
    min_inliers: int | None,
    kp: list[int],
    rule: Any,
) -> dict[str, Any]:
    """Print a query traversal's lines (stdout; why there is no fix on stderr) and return its
    match_summary.json entry."""
    from kse.app.nofix import no_fix_diagnosis

    no_fix = int(np.sum(res.ref < 0))
    if no_fix < len(tr):
        print(
            f"kse match: {q.name}: {len(tr)} queries, median n_kpm "
            f"{float(np.median(tr.n_kpm)):.0f}, median |fix - GPS| "
            f"{_median_fix_error(tr)}, no fix {no_fix}"
        )
    else:
        print(f"kse match: {q.name}: {len(tr)} queries, no fix for any")
    entry = _match_summary(idx, q, res, tr)
    print(f"kse match: {q.name}: {entry.pop('recall_line')}")
    diag = no_fix_diagnosis(
        idx, res, min_inliers_for(min_inliers, verify), verify.enabled, kp, fix_rule=rule
    )
    if diag is not None:
        print(f"kse match: {q.name}: {diag['line']}", file=sys.stderr)
    entry["no_fix_diagnosis"] = diag
    return entry


def fix_rule_of(args: argparse.Namespace) -> Any:
    """The fix decision of --fix-rule (kse.frontend.verify.FixRule)."""
    from kse.frontend.verify import FixRule

    return FixRule(kind=args.fix_rule)


def min_inliers_for(given: int | None, verify: Any) -> int:
    """The --min-inliers in force (its default depends on --verify)."""
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS

    if given is not None:
        return int(given)
    return DEFAULT_MIN_INLIERS if verify.enabled else 0


def _match_summary(idx: Any, q: Any, res: Any, tr: Any) -> dict[str, Any]:
    """A query traversal's fix error, no-fix rate and Recall@N (retrieval order, and after the
    re-ranking by verified inliers) against the manifest GPS."""
    from kse.frontend.recall import format_recall, recall_at_n, rerank_by_inliers

    d = np.hypot(*(tr.fix_xy - tr.gt_xy).T)
    ok = np.isfinite(d)
    retrieval = recall_at_n(res.cand_ref, idx.refs.xy, q.xy)
    verified = recall_at_n(rerank_by_inliers(res.cand_ref, res.cand_inliers), idx.refs.xy, q.xy)
    return {
        "n_queries": len(tr),
        "no_fix": int(np.sum(res.ref < 0)),
        "no_fix_rate": float(np.mean(res.ref < 0)) if len(tr) else None,
        "median_fix_error_m": float(np.median(d[ok])) if ok.any() else None,
        "recall_retrieval": retrieval,
        "recall_verified": verified,
        "recall_line": f"retrieval {format_recall(retrieval)}; verified {format_recall(verified)}",
    }


def _write_match_summary(out: Path, summary: dict[str, Any]) -> None:
    """DATASET/match_summary.json: one entry per query traversal, kept across runs that add
    traversals to the same dataset."""
    from kse.io.atomic import write_json_atomic

    path = out / "match_summary.json"
    old: dict[str, Any] = {}
    if path.is_file():
        with contextlib.suppress(ValueError, OSError):
            old = json.loads(path.read_text()).get("traversals", {})
    write_json_atomic(path, {"traversals": {**old, **summary}})


def _median_fix_error(tr: Any) -> str:
    d = np.hypot(*(tr.fix_xy - tr.gt_xy).T)
    return f"{float(np.median(d[np.isfinite(d)])):.2f} m" if np.isfinite(d).any() else "-"


class _HlocExporter:
    """Collects query features and chosen matches; writes hloc features/matches/pairs."""

    def __init__(self, out: Path, idx: Any) -> None:
        from kse.io.atomic import atomic_write

        out.mkdir(parents=True, exist_ok=True)
        self.out, self.idx = out, idx
        self._files = contextlib.ExitStack()  # close() commits both files
        self.feat_tmp = self._files.enter_context(atomic_write(out / "features.h5", "path"))
        shutil.copyfile(idx.root / "features.h5", self.feat_tmp)
        self.match_tmp = self._files.enter_context(atomic_write(out / "matches.h5", "path"))
        self.match_tmp.unlink()  # created by the first write_matches (none: no matches.h5)
        self.pairs: list[tuple[str, str]] = []

    def add(self, rel: str, fq: Any, row: int, m: Any) -> None:
        from kse.frontend.hloc import write_features, write_matches

        write_features(self.feat_tmp, {rel: fq}, float16=False)
        if row < 0:  # no fix: the query's features, no pair
            return
        ref = self.idx.refs.paths[row]
        write_matches(self.match_tmp, {(rel, ref): (m, len(fq))}, float16=False)
        self.pairs.append((rel, ref))

    def close(self) -> None:
        from kse.frontend.hloc import write_pairs

        self._files.close()
        write_pairs(self.out / "pairs.txt", self.pairs)


def _run_match_hloc(args: argparse.Namespace) -> int:
    from kse.frontend.hloc import read_pairs
    from kse.frontend.manifest import read_manifest
    from kse.frontend.pipeline import results_from_hloc, to_traversal, write_dataset
    from kse.frontend.queries import check_same_frame, query_traversals

    missing = [
        n
        for n, v in (
            ("--hloc-features", args.hloc_features),
            ("--hloc-matches", args.hloc_matches),
            ("--hloc-pairs", args.hloc_pairs),
            ("--references", args.references),
        )
        if v is None
    ]
    if missing:
        raise ValueError(f"from hloc outputs, also give {', '.join(missing)}")
    refs_m = read_manifest(args.references, args.images if args.manifest is not None else None)
    qm = _read_input(args, refs_m.frame)
    check_same_frame(refs_m.frame, qm)
    ref_travs = refs_m.select("reference")
    table = _table_from_hloc(ref_travs, args.hloc_ref_features or args.hloc_features)
    pairs = read_pairs(args.hloc_pairs)
    trs = []
    for q in query_traversals(qm):
        res = results_from_hloc(
            q.paths,
            table,
            pairs,
            args.hloc_features,
            args.hloc_matches,
            features_r=args.hloc_ref_features,
        )
        trs.append(to_traversal(table, q, res, split=args.split, attrs={"source": "hloc"}))
        print(f"kse match: {q.name}: {len(q)} queries from hloc outputs")
    write_dataset(args.out, table, trs, meta={"source": "hloc"})
    print(f"kse match: dataset {args.out}")
    return 0


def _table_from_hloc(ref_travs: list[Any], features: str) -> Any:
    import h5py

    from kse.frontend.index import ReferenceTable

    sizes: list[tuple[int, int]] = []  # per image: a traversal may mix sizes
    with h5py.File(features, "r") as f:
        for tr in ref_travs:
            for p in tr.paths:
                if p not in f or "image_size" not in f[p]:
                    raise ValueError(f"{features}: no features (image_size) for reference {p}")
                w, h = (int(v) for v in f[p]["image_size"][()][:2])
                sizes.append((w, h))
    return ReferenceTable.from_manifest(ref_travs, np.array(sizes, np.int32).reshape(-1, 2))


# -- kse localize ------------------------------------------------------------------------------


def register_localize(subparsers: Any) -> None:
    p = command_parser(
        subparsers, "localize", "--index DIR --model PT (--images DIR | --manifest PATH) --out DIR",
        "images + KSE-Net -> fixes, mixtures, filtered track; CSV, TUM, GeoJSON, PNG",
    )  # fmt: skip
    p.add_argument("--index", metavar="DIR", required=True, help="index folder from kse index")
    p.add_argument("--model", metavar="PT", required=True, help="TorchScript KSE-Net (kse export)")
    _add_images(p, ", GPS optional")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder")
    add_filter_args(p)
    add_label_args(p)
    g = p.add_argument_group("retrieval and matching")
    g.add_argument("--top-n", type=int, metavar="N", default=10, help="candidates per query")
    g.add_argument("--ratio", type=float, default=0.8, help="Lowe ratio threshold")
    g.add_argument("--backend", default="auto", choices=BACKENDS, metavar="NAME",
                   help=" | ".join(BACKENDS))  # fmt: skip
    g.add_argument("--prior", action="store_true",
                   help="only candidates in the filter's 99.7%% region")  # fmt: skip
    add_verify_args(p)
    _add_layout(p)
    g = p.add_argument_group("tracking")
    g.add_argument("--fps", type=float, default=10.0, help="frame rate of photos without times")
    g.add_argument(
        "--heading-sigma", type=float, metavar="RAD", default=None,
        help="the first manifest heading's spread (default 0.1)",
    )  # fmt: skip
    add_error_args(p, g)
    g = p.add_argument_group("outputs")
    g.add_argument("--every", type=int, metavar="N", default=5, help="an ellipse every N steps")
    g.add_argument("--rosbag", metavar="DIR", default=None, help="also a ROS 2 bag (kse[ros])")
    g.add_argument("--rerun", metavar="FILE.rrd", default=None,
                   help="also a Rerun recording (kse[rerun])")  # fmt: skip
    g = _add_performance(p, restart=True)
    _add_query_engine(g, "one task per drive (docs/scale-out.md)")
    p.set_defaults(func=_run_localize)


def _run_localize(args: argparse.Namespace) -> int:
    from kse.frontend.index import ReferenceIndex
    from kse.frontend.queries import read_query_images
    from kse.net.predictor import load_model

    if args.engine is None and args.address is not None:
        raise ValueError("--address: only with --engine serial or ray")
    if args.engine is not None:
        for name, v in (("--rosbag", args.rosbag), ("--rerun", args.rerun)):
            if v is not None:
                raise ValueError(f"{name}: not with --engine (one file for one drive)")
    if args.rerun is not None:  # before the run: rerun-sdk installed, a file name
        from kse.io.rerun import check_target

        check_target(args.rerun)
    model = load_model(args.model)
    idx = ReferenceIndex.load(args.index, backend=args.backend)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.engine is not None:
        return _localize_drives(args, idx, model, out)
    q = _localize_queries(args, idx, read_query_images)
    _localize_one(args, idx, model, q, out)
    return 0


def _localize_one(
    args: argparse.Namespace, idx: Any, model: Any, q: Any, out: Path, on_error: Any = None
) -> dict[str, Any]:
    """Localise one drive (QueryImages q) into out: kse localize's outputs and lines; returns
    summary.json's content."""
    from kse.app.localize import NoFixError, localize, write_outputs
    from kse.app.nofix import no_fix_diagnosis
    from kse.frontend.matching import MnnRatioMatcher

    cfg, regime, line = online_track_settings(args, args.model)
    print(f"kse localize: {line}")
    extra: dict[str, Any] = {}
    if args.heading_sigma is not None:
        extra["heading_sigma"] = args.heading_sigma
    verify = verify_config(args)
    min_inliers = min_inliers_for(args.min_inliers, verify)
    rule = fix_rule_of(args)
    try:
        loc = localize(
            idx, model, q.paths, q.root, q.t, cfg, q.gps,
            matcher=MnnRatioMatcher(ratio=args.ratio), labels=label_source(args), top_n=args.top_n,
            checkpoint=out / ".partial", restart=args.restart, progress=not args.no_progress,
            verify=verify, min_inliers=min_inliers, jobs=args.jobs, heading=q.heading,
            prior=args.prior, regime_sigma=regime, on_error=on_error, fix_rule=rule,
            scale_bank=args.noise_scale == "bank", **extra,
        )  # fmt: skip
    except NoFixError as exc:  # say why, as the error line
        diag = no_fix_diagnosis(idx, exc.results, min_inliers, verify.enabled, fix_rule=rule)
        raise ValueError(diag["line"] if diag is not None else str(exc)) from None
    diag = no_fix_diagnosis(idx, loc.results, min_inliers, verify.enabled, fix_rule=rule)
    if diag is not None:
        print(f"kse localize: {diag['line']}", file=sys.stderr)
    if q.heading is not None:
        print("kse localize: the filter starts from the manifest's heading")
    summary = write_outputs(
        loc, out, args.filter, args.gating, every=args.every, rosbag=args.rosbag,
        rerun=args.rerun,
    )  # fmt: skip
    print(f"kse localize: {json.dumps(summary)} -> {out}")
    if diag is not None:  # summary.json carries it too
        from kse.io.atomic import write_json_atomic

        summary = {**summary, "no_fix_diagnosis": diag}
        write_json_atomic(out / "summary.json", summary)
    return summary


# -- kse localize --engine: one drive per task -------------------------------------------------

DRIVE_KIND = "drives"
# settings that do not change a drive's outputs (left out of its key)
_NOT_IN_DRIVE_KEY = ("func", "engine", "address", "no_progress", "jobs", "restart", "config", "out")


@dataclass(frozen=True)
class DriveJob:
    """What every drive task needs (picklable): the command's options, the drives' query
    images (kse.frontend.queries.QueryImages) by name, and whether torch (loaded by the task)
    runs one thread, as the engine's other libraries do (a Ray task)."""

    args: dict[str, Any]
    drives: dict[str, Any]
    one_thread: bool = False


_DRIVE_MODELS: dict[str, tuple[Any, Any]] = {}  # per process: (index, model) by file state


def _file_record(path: str) -> list[Any]:
    st = Path(path).stat()
    return [str(Path(path).resolve()), st.st_size, st.st_mtime_ns]


def _models_key(args: argparse.Namespace) -> str:
    from kse.frontend.query_shards import index_identity
    from kse.frontend.shards import digest

    return digest([
        str(Path(args.index).resolve()), args.backend, index_identity(args.index),
        _file_record(args.model),
    ])  # fmt: skip


def localize_drive(task: DriveTask, job: DriveJob) -> dict[str, Any]:
    """Localise one drive into ``--out/<drive>`` exactly as ``kse localize`` does for that drive
    alone, then list its outputs (name: [bytes, SHA-256]) in the task's file; returns its
    manifest. An image that fails raises ShardError naming the drive and the image; a drive
    without any fix, naming the drive."""
    from kse.frontend.index import ReferenceIndex
    from kse.frontend.query_shards import finish_shard
    from kse.frontend.shards import ShardError
    from kse.io.atomic import write_json_atomic
    from kse.net.predictor import load_model

    args = argparse.Namespace(**job.args)
    key = _models_key(args)
    if key not in _DRIVE_MODELS:
        idx = ReferenceIndex.load(args.index, backend=args.backend)
        _DRIVE_MODELS[key] = (idx, load_model(args.model))
    idx, model = _DRIVE_MODELS[key]
    if job.one_thread:  # torch was not loaded yet when the engine set one thread per library
        from kse.app.engines import one_thread

        one_thread()
    out = Path(args.out) / task.drive
    out.mkdir(parents=True, exist_ok=True)

    def on_error(rel: str, exc: Exception) -> Exception:
        return ShardError(f"{task.describe()}: image {rel}: {exc}")

    try:
        _localize_one(args, idx, model, job.drives[task.drive], out, on_error)
    except ShardError:
        raise
    except ValueError as exc:
        raise ShardError(f"{task.describe()}: {exc}") from exc
    write_json_atomic(Path(task.file), _outputs_of(out))
    return finish_shard(task)


def _outputs_of(folder: Path) -> dict[str, list[Any]]:
    """name: [bytes, SHA-256] of the files under a drive's output folder (not its checkpoint)."""
    import hashlib

    return {
        f.relative_to(folder).as_posix(): [
            f.stat().st_size,
            hashlib.sha256(f.read_bytes()).hexdigest(),
        ]
        for f in sorted(folder.rglob("*"))
        if f.is_file() and ".partial" not in f.relative_to(folder).parts
    }


def _drive_done(task: DriveTask, out: Path) -> bool:
    """Whether a drive is done: its listing's manifest holds its key and every output it lists
    is there with its size."""
    from kse.frontend.shards import shard_done

    if not shard_done(task):
        return False
    try:
        listing = json.loads(Path(task.file).read_text())
    except (OSError, ValueError):
        return False
    folder = out / task.drive
    return all(
        (folder / n).is_file() and (folder / n).stat().st_size == v[0] for n, v in listing.items()
    )


def _array_sha(a: Any) -> str | None:
    import hashlib

    if a is None:
        return None
    a = np.ascontiguousarray(a, np.float64)
    return hashlib.sha256(a.tobytes() + str(a.shape).encode()).hexdigest()


def _drive_tasks(
    args: argparse.Namespace, drives: list[tuple[str, Any]], out: Path
) -> list[DriveTask]:
    """One DriveTask per drive, keyed by the options, the index's and the model's files and the
    drive's images (os.stat), time stamps, positions and headings."""
    from kse.frontend.query_shards import DriveTask, index_identity
    from kse.frontend.shards import SHARD_DIR, digest, input_record

    settings = {k: v for k, v in sorted(vars(args).items()) if k not in _NOT_IN_DRIVE_KEY}
    common = {"step": DRIVE_KIND, "v": 1, "settings": settings,
              "index": index_identity(args.index), "model": _file_record(args.model)}  # fmt: skip
    labels = label_source(args)
    tasks = []
    for name, q in drives:
        key = digest({
            **common, "root": str(q.root),
            "inputs": [input_record(Path(q.root), p, labels) for p in q.paths],
            "t": _array_sha(q.t), "gps": _array_sha(q.gps), "heading": _array_sha(q.heading),
        })  # fmt: skip
        file = str(out / SHARD_DIR / f"drive_{name}.outputs")
        tasks.append(DriveTask(DRIVE_KIND, 0, tuple(q.paths), key, file, name))
    return tasks


def _localize_drives(args: argparse.Namespace, idx: Any, model: Any, out: Path) -> int:
    """kse localize --engine: every drive of the input, one task each, into --out/<drive>."""
    from kse.frontend.shards import SHARD_DIR

    drives = _localize_drive_inputs(args, idx)
    names = [n for n, _ in drives]
    if len(set(names)) != len(names) or SHARD_DIR in names or "" in names:
        raise ValueError(f"drives: names must be distinct, not empty, not {SHARD_DIR!r}: {names}")
    tasks = _drive_tasks(args, drives, out)
    (out / SHARD_DIR).mkdir(exist_ok=True)
    todo = tasks if args.restart else [t for t in tasks if not _drive_done(t, out)]
    _DRIVE_MODELS.setdefault(_models_key(args), (idx, model))  # the serial engine reuses them
    engine = _engine_of(args)
    job_args = {k: v for k, v in vars(args).items() if k != "func"}
    job_args["jobs"] = engine.threads_per_task or args.jobs
    job = DriveJob(job_args, dict(drives), engine.threads_per_task == 1)
    try:
        if todo:
            engine.run(localize_drive, todo, job, "localize: drives")
    finally:
        _close_engine(engine)
    ran = engine.executed.get(DRIVE_KIND, 0)
    print(f"kse localize: engine {args.engine}: drive tasks run: {ran} of {len(tasks)}")
    for name in names:
        summary = json.loads((out / name / "summary.json").read_text())
        print(f"kse localize: {name}: {json.dumps(summary)} -> {out / name}")
    return 0


def _localize_drive_inputs(args: argparse.Namespace, idx: Any) -> list[tuple[str, Any]]:
    """(name, QueryImages) of every drive: each query traversal of --manifest (any layout) or
    of an EXIF-geotagged --images folder (its sub-folders), else each sub-folder of --images
    holding images (the folder itself when it has none), read as kse localize reads one."""
    from kse.frontend.layouts import detect_layout
    from kse.frontend.manifest import read_manifest
    from kse.frontend.queries import QueryImages, check_same_frame, query_traversals

    src = args.manifest
    if src is None:
        if args.images is None:
            raise ValueError(f"{NEED_IMAGES} (the query images; or a dataset, see --layout)")
        if args.layout == "auto" and not _has_exif_gps(args.images):
            return _folder_drives(args, idx)
        m = _read_input(args, idx.frame)
    elif (args.layout if args.layout != "auto" else detect_layout(src)) == "csv":
        m = read_manifest(src, args.images, frame=idx.frame)
    else:
        m = _read_input(args, idx.frame)
    check_same_frame(idx.frame, m)
    drives = []
    for q in query_traversals(m):
        heading = q.heading if q.heading_source == "manifest" else None
        drives.append((q.name, QueryImages(list(q.paths), m.root, q.t, q.xy, heading)))
    return drives


def _folder_drives(args: argparse.Namespace, idx: Any) -> list[tuple[str, Any]]:
    """The drives of a folder of photos without GPS: one per sub-folder holding images (at
    --fps), or the folder itself when none does."""
    from kse.frontend.queries import IMAGE_SUFFIXES, read_query_images

    root = Path(args.images)

    def is_image(f: Path) -> bool:
        return f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES

    subs = [d for d in sorted(root.iterdir()) if d.is_dir() and any(map(is_image, d.rglob("*")))]
    if not subs:
        return [(root.resolve().name, read_query_images(idx, root, None, args.fps))]
    loose = [f.name for f in sorted(root.iterdir()) if is_image(f)]
    if loose:
        raise ValueError(
            f"--images: {root} holds images ({loose[0]}, ...) beside drive sub-folders: put "
            "them in a sub-folder of their own"
        )
    return [(d.name, read_query_images(idx, d, None, args.fps)) for d in subs]


def _has_exif_gps(folder: str) -> bool:
    """Whether a photo under ``folder`` carries an EXIF GPS position (the first one found ends
    the search)."""
    from kse.frontend.exif import EXIF_SUFFIXES, read_exif

    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"--images: image folder not found: {root}")
    return any(
        f.is_file() and f.suffix.lower() in EXIF_SUFFIXES and read_exif(f).lat is not None
        for f in sorted(root.rglob("*"))
    )


def _localize_queries(args: argparse.Namespace, idx: Any, read_csv_queries: Any) -> Any:
    """kse localize's one query traversal: --images alone as in kse index / kse match (a folder
    of EXIF-geotagged photos; one without any GPS: its images in file order at --fps, as
    ``read_csv_queries`` reads them), a kse manifest (``read_csv_queries``), or any other
    layout of --manifest."""
    from kse.frontend.layouts import detect_layout
    from kse.frontend.queries import QueryImages, check_same_frame, query_traversals

    src = args.manifest
    if src is None:
        if args.images is None:
            raise ValueError(f"{NEED_IMAGES} (the query images; or a dataset, see --layout)")
        if args.layout == "auto" and not _has_exif_gps(args.images):
            return read_csv_queries(idx, args.images, None, args.fps)
    elif (args.layout if args.layout != "auto" else detect_layout(src)) == "csv":
        return read_csv_queries(idx, args.images, src, args.fps)
    m = _read_input(args, idx.frame)
    check_same_frame(idx.frame, m)
    qs = query_traversals(m)
    if len(qs) != 1:
        where = src if src is not None else args.images
        raise ValueError(f"{where}: kse localize runs one traversal, found {[q.name for q in qs]}")
    q = qs[0]
    heading = q.heading if q.heading_source == "manifest" else None
    return QueryImages(list(q.paths), m.root, q.t, q.xy, heading)
