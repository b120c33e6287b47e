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
from pathlib import Path
from typing import Any

import numpy as np

from kse.commands.track import add_error_args, error_settings


def _origin(text: str | None) -> Any:
    from kse.frontend.geodesy import LocalFrame

    if text is None:
        return None
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--origin must be LAT,LON[,H] in degrees, got {text!r}") from None
    if len(parts) not in (2, 3):
        raise ValueError(f"--origin must be LAT,LON[,H] in degrees, got {text!r}")
    try:
        return LocalFrame(*parts)
    except ValueError as exc:  # latitude / longitude out of range
        raise ValueError(f"--origin {text!r}: {exc}") from None


def _extractor(args: argparse.Namespace) -> Any:
    from kse.frontend.features import extractor_from_spec

    return extractor_from_spec(args.features, max_keypoints=args.max_keypoints, device=args.device)


def _labels(args: argparse.Namespace) -> Any:
    from kse.frontend.semantics import make_label_source

    return make_label_source(args.segmenter, args.labels, device=args.device)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--segmenter", default=None, help="TorchScript segmenter (19 Cityscapes logits)")
    p.add_argument("--labels", default=None, help="folder of trainId PNGs mirroring the images")
    p.add_argument("--device", default="cpu", help="torch device for learned models")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_jobs(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--jobs", type=int, default=None,
        help="frames processed at once (default: the usable cores; results do not depend on it)",
    )  # fmt: skip


def _add_layout(p: argparse.ArgumentParser) -> None:
    from kse.frontend.layouts import LAYOUTS

    g = p.add_argument_group("dataset layouts (docs/frontend.md, Dataset layouts)")
    g.add_argument(
        "--layout", choices=LAYOUTS, default="auto",
        help="what --manifest is: a kse csv, a VPR benchmark folder (vpr), Mapillary SLS (sls), "
        "a NetVLAD dbStruct .mat (dbstruct), a folder of photos with EXIF GPS (exif); "
        "auto: detected (a .csv file is a kse manifest)",
    )  # fmt: skip
    g.add_argument("--utm-zone", default=None, help="e.g. 17T (Pittsburgh), 54S (Tokyo)")
    g.add_argument("--vpr-split", default=None, help="images/<split> of a VPR folder (test)")


def _read_input(args: argparse.Namespace, frame: Any) -> Any:
    """The --manifest of any layout as a kse Manifest."""
    from kse.frontend.layouts import read_layout

    return read_layout(
        args.manifest, args.layout, args.images, frame=frame, utm_zone=args.utm_zone,
        split=args.vpr_split,
    )  # fmt: skip


def _add_verify(p: argparse.ArgumentParser) -> None:
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS
    from kse.frontend.verify import METHODS, VerifyConfig

    d = VerifyConfig()
    g = p.add_argument_group("geometric verification of each candidate pair (USAC)")
    g.add_argument("--verify", choices=METHODS, default=d.method, help="none: rank raw matches")
    g.add_argument("--verify-threshold", type=float, default=d.threshold, help="inlier px")
    g.add_argument("--verify-confidence", type=float, default=d.confidence)
    g.add_argument("--verify-iterations", type=int, default=d.max_iterations)
    g.add_argument("--verify-min-matches", type=int, default=d.min_matches)
    g.add_argument("--verify-seed", type=int, default=d.seed, help="USAC random state")
    g.add_argument(
        "--min-inliers", type=int, default=None,
        help=f"no fix below this many verified inliers (default {DEFAULT_MIN_INLIERS}; "
        "0 with --verify none)",
    )  # fmt: skip


def _verify(args: argparse.Namespace) -> Any:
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


def register_index(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "index",
        help="build the reference index from an image folder",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--manifest", required=True, help="CSV of the reference images (or a dataset: --layout)"
    )
    p.add_argument("--images", default=None, help="image root (default: the CSV's folder)")
    p.add_argument("--out", required=True, help="index folder to write")
    p.add_argument("--origin", default=None, help="LAT,LON[,H] of the local frame")
    p.add_argument("--features", default="sift", help="sift | xfeat | torchscript:MODEL.pt")
    p.add_argument("--max-keypoints", type=int, default=2000)
    p.add_argument("--clusters", type=int, default=64, help="VLAD codebook size")
    p.add_argument("--pca", type=int, default=256, help="VLAD PCA dimension (0: none)")
    p.add_argument("--global-descriptors", default=None, help="hloc global-descriptor h5")
    p.add_argument("--seed", type=int, default=0)
    _add_layout(p)
    p.add_argument(
        "--backend", default="exact", choices=["exact", "faiss-ivf"],
        help="faiss-ivf: also build an IVF index for large maps (needs faiss-cpu)",
    )  # fmt: skip
    p.add_argument("--nprobe", type=int, default=32, help="IVF cells a query visits")
    _add_jobs(p)
    _add_common(p)
    p.set_defaults(func=_run_index)


def _run_index(args: argparse.Namespace) -> int:
    from kse.frontend.ann import IvfConfig
    from kse.frontend.index import build_index
    from kse.frontend.retrieval import VladConfig

    m = _read_input(args, _origin(args.origin))
    vc = VladConfig(n_clusters=args.clusters, pca_dim=args.pca or None, seed=args.seed)
    idx = build_index(
        m,
        args.out,
        _extractor(args),
        labels=_labels(args),
        vlad_config=vc,
        global_descriptors=args.global_descriptors,
        progress=not args.no_progress,
        jobs=args.jobs,
        ivf=IvfConfig(nprobe=args.nprobe, seed=args.seed) if args.backend == "faiss-ivf" else None,
    )
    print(
        f"kse index: {len(idx)} reference images in {len(idx.traversals)} traversal(s), "
        f"global descriptors {idx.global_index.dim}-D ({idx.meta['global']['kind']}) -> {args.out}"
    )
    return 0


# -- kse match ---------------------------------------------------------------------------------


def register_match(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "match",
        help="localise query images: fixes + D_kpm dataset",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--index", default=None, help="index folder from kse index")
    p.add_argument(
        "--manifest", required=True, help="CSV of the query images (or a dataset: --layout)"
    )
    p.add_argument("--images", default=None, help="image root (default: the CSV's folder)")
    p.add_argument("--out", required=True, help="dataset folder to write (or extend)")
    p.add_argument("--split", default="eval", choices=["train", "val", "eval"])
    p.add_argument("--top-n", type=int, default=10, help="retrieval candidates per query")
    p.add_argument("--ratio", type=float, default=0.8, help="Lowe ratio threshold")
    p.add_argument("--global-descriptors", default=None, help="hloc global h5 of the queries")
    p.add_argument("--backend", default="auto", choices=["auto", "numpy", "faiss", "faiss-ivf"])
    p.add_argument("--restart", action="store_true", help="ignore partial results")
    p.add_argument("--export-hloc", default=None, help="also write hloc files to this folder")
    g = p.add_argument_group("from hloc outputs (instead of --index)")
    g.add_argument("--hloc-features", default=None, help="features.h5 of the queries")
    g.add_argument("--hloc-ref-features", default=None, help="of the references (default: same)")
    g.add_argument("--hloc-matches", default=None, help="matches.h5")
    g.add_argument("--hloc-pairs", default=None, help="pairs .txt (query reference)")
    g.add_argument("--references", default=None, help="CSV of the reference images")
    _add_layout(p)
    _add_verify(p)
    _add_jobs(p)
    _add_common(p)
    p.set_defaults(func=_run_match)


def _run_match(args: argparse.Namespace) -> int:
    from kse.frontend.localize import check_same_frame, query_traversals
    from kse.frontend.pipeline import to_traversal, write_dataset

    if args.hloc_features or args.hloc_matches or args.hloc_pairs:
        return _run_match_hloc(args)
    if args.index is None:
        raise ValueError("give --index (or the --hloc-* inputs)")
    from kse.frontend.hloc import read_global_descriptors
    from kse.frontend.index import ReferenceIndex
    from kse.frontend.matching import MnnRatioMatcher
    from kse.frontend.pipeline import localize_images

    idx = ReferenceIndex.load(args.index, backend=args.backend)
    m = _read_input(args, idx.frame)
    check_same_frame(idx.frame, m)
    labels = _labels(args)
    matcher = MnnRatioMatcher(ratio=args.ratio)
    verify = _verify(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    exporter = _HlocExporter(Path(args.export_hloc), idx) if args.export_hloc else None
    trs = []
    summary: dict[str, Any] = {}
    for q in query_traversals(m):
        g = None
        if args.global_descriptors:
            _, g = read_global_descriptors(args.global_descriptors, q.paths)
        ck = out / ".partial" / q.name
        if (args.restart or exporter is not None) and ck.exists():
            shutil.rmtree(ck)
        res = localize_images(
            idx,
            q.paths,
            m.root,
            matcher=matcher,
            labels=labels,
            top_n=args.top_n,
            global_descriptors=g,
            checkpoint=ck,
            progress=not args.no_progress,
            on_query=exporter.add if exporter is not None else None,
            verify=verify,
            min_inliers=args.min_inliers,
            jobs=args.jobs,
        )
        attrs = {"top_n": args.top_n, "verify": verify.config(), "min_inliers": args.min_inliers}
        tr = to_traversal(idx.refs, q, res, split=args.split, attrs=attrs)
        trs.append(tr)
        print(
            f"kse match: {q.name}: {len(tr)} queries, median n_kpm "
            f"{float(np.median(tr.n_kpm)) if len(tr) else 0:.0f}, median |fix - GPS| "
            f"{_median_fix_error(tr)}, no fix {int(np.sum(res.ref < 0))}"
        )
        summary[q.name] = _match_summary(idx, q, res, tr)
        print(f"kse match: {q.name}: {summary[q.name].pop('recall_line')}")
    _write_match_summary(out, summary)
    write_dataset(out, idx.refs, trs, meta={"index": str(Path(args.index).resolve())})
    if (out / ".partial").is_dir() and not any((out / ".partial").iterdir()):
        (out / ".partial").rmdir()
    if exporter is not None:
        exporter.close()
        print(f"kse match: hloc files in {args.export_hloc}")
    print(f"kse match: dataset {out}")
    return 0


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
    from kse._io import write_json_atomic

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
        from kse._io import atomic_write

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
    from kse.frontend.localize import check_same_frame, query_traversals
    from kse.frontend.manifest import read_manifest
    from kse.frontend.pipeline import results_from_hloc, to_traversal, write_dataset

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
    refs_m = read_manifest(args.references, args.images)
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
    p = subparsers.add_parser(
        "localize",
        help="images + KSE-Net -> fixes, mixtures, filtered track",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--index", required=True, help="index folder from kse index")
    p.add_argument("--model", required=True, help="TorchScript KSE-Net (kse export)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--images", default=None, help="query image folder (or the manifest's root)")
    p.add_argument(
        "--manifest", default=None, help="CSV of the queries (time stamps, GPS; or --layout)"
    )
    p.add_argument("--fps", type=float, default=10.0, help="frame rate without a manifest")
    p.add_argument("--top-n", type=int, default=10)
    p.add_argument("--ratio", type=float, default=0.8)
    p.add_argument("--backend", default="auto", choices=["auto", "numpy", "faiss", "faiss-ivf"])
    from kse import _core

    p.add_argument("--filter", choices=list(_core.FilterKind.__members__), default="gsf")
    p.add_argument("--gating", choices=list(_core.GatingMode.__members__), default="gm")
    p.add_argument("--level", type=float, default=0.01, help="rejection level 1 - alpha")
    p.add_argument("--every", type=int, default=5, help="an ellipse every N steps in the plot")
    p.add_argument("--rosbag", default=None, help="also write a ROS 2 bag folder (kse[ros])")
    p.add_argument("--restart", action="store_true", help="ignore partial results")
    p.add_argument(
        "--prior", action="store_true",
        help="skip candidates outside the filter's 99.7%% prediction region",
    )  # fmt: skip
    p.add_argument(
        "--heading-sigma", type=float, default=None,
        help="spread (rad) of the manifest heading the filter starts from (default 0.1)",
    )  # fmt: skip
    _add_layout(p)
    _add_verify(p)
    _add_jobs(p)
    add_error_args(p)
    _add_common(p)
    p.set_defaults(func=_run_localize)


def _run_localize(args: argparse.Namespace) -> int:
    import kse
    from kse.frontend.index import ReferenceIndex
    from kse.frontend.localize import localize, read_query_images, write_outputs
    from kse.frontend.matching import MnnRatioMatcher
    from kse.predictor import load_model

    model = load_model(args.model)
    idx = ReferenceIndex.load(args.index, backend=args.backend)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    q = _localize_queries(args, idx, read_query_images)
    cfg = kse.TrackConfig(filter=args.filter, gating=args.gating, reject_level=args.level)
    note, regime = error_settings(cfg, args, args.model, per_regime=True)
    extra: dict[str, Any] = {}
    if args.heading_sigma is not None:
        extra["heading_sigma"] = args.heading_sigma
    loc = localize(
        idx, model, q.paths, q.root, q.t, cfg, q.gps,
        matcher=MnnRatioMatcher(ratio=args.ratio), labels=_labels(args), top_n=args.top_n,
        checkpoint=out / ".partial", restart=args.restart, progress=not args.no_progress,
        verify=_verify(args), min_inliers=args.min_inliers, jobs=args.jobs, heading=q.heading,
        prior=args.prior, regime_sigma=regime, **extra,
    )  # fmt: skip
    if q.heading is not None:
        print("kse localize: the filter starts from the manifest's heading")
    print(f"kse localize: {note}")
    summary = write_outputs(
        loc, out, args.filter, args.gating, every=args.every, rosbag=args.rosbag
    )
    print(f"kse localize: {json.dumps(summary)} -> {out}")
    return 0


def _localize_queries(args: argparse.Namespace, idx: Any, read_csv_queries: Any) -> Any:
    """kse localize's one query traversal: a kse manifest or a plain folder as before
    (``read_csv_queries``), or any other layout (``--layout``; ``exif`` also from --images)."""
    from kse.frontend.layouts import detect_layout
    from kse.frontend.localize import QueryImages, check_same_frame, query_traversals

    src = args.manifest
    if src is None and args.layout == "exif":
        src, args.images = args.images, None
    kind = args.layout if args.layout != "auto" or src is None else detect_layout(src)
    if src is None or kind == "csv":
        return read_csv_queries(idx, args.images, args.manifest, args.fps)
    args.manifest, args.layout = src, kind
    m = _read_input(args, idx.frame)
    check_same_frame(idx.frame, m)
    qs = query_traversals(m)
    if len(qs) != 1:
        raise ValueError(f"{src}: kse localize runs one traversal, found {[q.name for q in qs]}")
    q = qs[0]
    heading = q.heading if q.heading_source == "manifest" else None
    return QueryImages(list(q.paths), m.root, q.t, q.xy, heading)
