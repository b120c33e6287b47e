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
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from kse.commands.track import add_error_args, apply_error_args

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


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
    return LocalFrame(*parts)


def _extractor(args: argparse.Namespace) -> Any:
    from kse.frontend.features import SiftExtractor, TorchScriptExtractor, XFeatExtractor

    kind = args.features
    if kind == "sift":
        return SiftExtractor(max_keypoints=args.max_keypoints)
    if kind == "xfeat":
        return XFeatExtractor(max_keypoints=args.max_keypoints)
    if kind.startswith("torchscript:"):
        return TorchScriptExtractor(kind.split(":", 1)[1], device=args.device)
    raise ValueError(f"--features must be sift, xfeat or torchscript:PATH, got {kind!r}")


def _labels(args: argparse.Namespace) -> Any:
    from kse.frontend.semantics import make_label_source

    return make_label_source(args.segmenter, args.labels, device=args.device)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--segmenter", default=None, help="TorchScript segmenter (19 Cityscapes logits)")
    p.add_argument("--labels", default=None, help="folder of trainId PNGs mirroring the images")
    p.add_argument("--device", default="cpu", help="torch device for learned models")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


# -- kse index ---------------------------------------------------------------------------------


def register_index(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "index",
        help="build the reference index from an image folder",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--manifest", required=True, help="CSV of the reference images")
    p.add_argument("--images", default=None, help="image root (default: the CSV's folder)")
    p.add_argument("--out", required=True, help="index folder to write")
    p.add_argument("--origin", default=None, help="LAT,LON[,H] of the local frame")
    p.add_argument("--features", default="sift", help="sift | xfeat | torchscript:MODEL.pt")
    p.add_argument("--max-keypoints", type=int, default=2000)
    p.add_argument("--clusters", type=int, default=64, help="VLAD codebook size")
    p.add_argument("--pca", type=int, default=256, help="VLAD PCA dimension (0: none)")
    p.add_argument("--global-descriptors", default=None, help="hloc global-descriptor h5")
    p.add_argument("--seed", type=int, default=0)
    _add_common(p)
    p.set_defaults(func=_run_index)


def _run_index(args: argparse.Namespace) -> int:
    from kse.frontend.index import build_index
    from kse.frontend.manifest import read_manifest
    from kse.frontend.retrieval import VladConfig

    m = read_manifest(args.manifest, args.images, frame=_origin(args.origin))
    vc = VladConfig(n_clusters=args.clusters, pca_dim=args.pca or None, seed=args.seed)
    idx = build_index(
        m,
        args.out,
        _extractor(args),
        labels=_labels(args),
        vlad_config=vc,
        global_descriptors=args.global_descriptors,
        progress=not args.no_progress,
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
    p.add_argument("--manifest", required=True, help="CSV of the query images")
    p.add_argument("--images", default=None, help="image root (default: the CSV's folder)")
    p.add_argument("--out", required=True, help="dataset folder to write (or extend)")
    p.add_argument("--split", default="eval", choices=["train", "val", "eval"])
    p.add_argument("--top-n", type=int, default=10, help="retrieval candidates per query")
    p.add_argument("--ratio", type=float, default=0.8, help="Lowe ratio threshold")
    p.add_argument("--global-descriptors", default=None, help="hloc global h5 of the queries")
    p.add_argument("--backend", default="auto", choices=["auto", "numpy", "faiss"])
    p.add_argument("--restart", action="store_true", help="ignore partial results")
    p.add_argument("--export-hloc", default=None, help="also write hloc files to this folder")
    g = p.add_argument_group("from hloc outputs (instead of --index)")
    g.add_argument("--hloc-features", default=None, help="features.h5 of the queries")
    g.add_argument("--hloc-ref-features", default=None, help="of the references (default: same)")
    g.add_argument("--hloc-matches", default=None, help="matches.h5")
    g.add_argument("--hloc-pairs", default=None, help="pairs .txt (query reference)")
    g.add_argument("--references", default=None, help="CSV of the reference images")
    _add_common(p)
    p.set_defaults(func=_run_match)


def _same_frame(idx_frame: Any, m: Any) -> None:
    if idx_frame is None and m.frame is not None:
        raise ValueError(
            f"{m.source}: the index was built from local x/y positions, the queries give "
            "lat/lon: give the queries as x/y in the same frame"
        )


def _query_travs(m: Any) -> list[Any]:
    travs = m.select("query")
    if not travs:
        raise ValueError(f"{m.source}: no query traversals")
    return travs


def _run_match(args: argparse.Namespace) -> int:
    from kse.frontend.manifest import read_manifest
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
    m = read_manifest(args.manifest, args.images, frame=idx.frame)
    _same_frame(idx.frame, m)
    labels = _labels(args)
    matcher = MnnRatioMatcher(ratio=args.ratio)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    exporter = _HlocExporter(Path(args.export_hloc), idx) if args.export_hloc else None
    trs = []
    for q in _query_travs(m):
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
        )
        tr = to_traversal(idx.refs, q, res, split=args.split, attrs={"top_n": args.top_n})
        trs.append(tr)
        print(
            f"kse match: {q.name}: {len(tr)} queries, median n_kpm "
            f"{float(np.median(tr.n_kpm)) if len(tr) else 0:.0f}, median |fix - GPS| "
            f"{float(np.nanmedian(np.hypot(*(tr.fix_xy - tr.gt_xy).T))):.2f} m"
        )
    write_dataset(out, idx.refs, trs, meta={"index": str(Path(args.index).resolve())})
    if (out / ".partial").is_dir() and not any((out / ".partial").iterdir()):
        (out / ".partial").rmdir()
    if exporter is not None:
        exporter.close()
        print(f"kse match: hloc files in {args.export_hloc}")
    print(f"kse match: dataset {out}")
    return 0


class _HlocExporter:
    """Collects query features and chosen matches; writes hloc features/matches/pairs."""

    def __init__(self, out: Path, idx: Any) -> None:
        from kse.dataset import atomic_path

        out.mkdir(parents=True, exist_ok=True)
        self.out, self.idx = out, idx
        self.feat_tmp = atomic_path(out / "features.h5")
        shutil.copyfile(idx.root / "features.h5", self.feat_tmp)
        self.match_tmp = atomic_path(out / "matches.h5")
        self.match_tmp.unlink()
        self.pairs: list[tuple[str, str]] = []

    def add(self, rel: str, fq: Any, row: int, m: Any) -> None:
        from kse.frontend.hloc import write_features, write_matches

        ref = self.idx.refs.paths[row]
        write_features(self.feat_tmp, {rel: fq}, float16=False)
        write_matches(self.match_tmp, {(rel, ref): (m, len(fq))}, float16=False)
        self.pairs.append((rel, ref))

    def close(self) -> None:
        from kse.frontend.hloc import write_pairs

        os.replace(self.feat_tmp, self.out / "features.h5")
        if self.match_tmp.exists():
            os.replace(self.match_tmp, self.out / "matches.h5")
        write_pairs(self.out / "pairs.txt", self.pairs)


def _run_match_hloc(args: argparse.Namespace) -> int:
    from kse.frontend.hloc import read_pairs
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
    qm = read_manifest(args.manifest, args.images, frame=refs_m.frame)
    _same_frame(refs_m.frame, qm)
    ref_travs = refs_m.select("reference")
    table = _table_from_hloc(ref_travs, args.hloc_ref_features or args.hloc_features)
    pairs = read_pairs(args.hloc_pairs)
    trs = []
    for q in _query_travs(qm):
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

    sizes: dict[str, tuple[int, int]] = {}
    with h5py.File(features, "r") as f:
        for tr in ref_travs:
            for p in tr.paths:
                if p not in f or "image_size" not in f[p]:
                    raise ValueError(f"{features}: no features (image_size) for reference {p}")
                w, h = (int(v) for v in f[p]["image_size"][()][:2])
                first = sizes.setdefault(tr.name, (w, h))
                if first != (w, h):
                    raise ValueError(
                        f"mismatched image sizes in traversal {tr.name!r}: {p} is {w}x{h}, "
                        f"the first is {first[0]}x{first[1]}"
                    )
    return ReferenceTable.from_manifest(ref_travs, sizes)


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
    p.add_argument("--manifest", default=None, help="CSV of the queries (time stamps, GPS)")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate without a manifest")
    p.add_argument("--top-n", type=int, default=10)
    p.add_argument("--ratio", type=float, default=0.8)
    p.add_argument("--backend", default="auto", choices=["auto", "numpy", "faiss"])
    from kse import _core

    p.add_argument("--filter", choices=list(_core.FilterKind.__members__), default="gsf")
    p.add_argument("--gating", choices=list(_core.GatingMode.__members__), default="gm")
    p.add_argument("--level", type=float, default=0.01, help="rejection level 1 - alpha")
    p.add_argument("--every", type=int, default=5, help="an ellipse every N steps in the plot")
    p.add_argument("--restart", action="store_true", help="ignore partial results")
    add_error_args(p)
    _add_common(p)
    p.set_defaults(func=_run_localize)


def _list_images(folder: Path) -> list[str]:
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder not found: {folder}")
    files = sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES
    )
    if not files:
        raise ValueError(f"{folder}: no images ({', '.join(sorted(_IMAGE_SUFFIXES))})")
    return files


def _run_localize(args: argparse.Namespace) -> int:
    import kse
    from kse.dataset import atomic_path, write_json_atomic
    from kse.dkpm import build_dkpm_batch
    from kse.frontend.index import ReferenceIndex
    from kse.frontend.manifest import read_manifest
    from kse.frontend.matching import MnnRatioMatcher
    from kse.frontend.pipeline import localize_images
    from kse.predictor import load_model

    model = load_model(args.model)
    idx = ReferenceIndex.load(args.index, backend=args.backend)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gps: np.ndarray | None = None
    if args.manifest is not None:
        m = read_manifest(args.manifest, args.images, frame=idx.frame)
        _same_frame(idx.frame, m)
        qs = _query_travs(m)
        if len(qs) != 1:
            raise ValueError(
                f"{args.manifest}: kse localize runs one traversal, found {[q.name for q in qs]}"
            )
        paths, root, t, gps = qs[0].paths, m.root, qs[0].t, qs[0].xy
    else:
        if args.images is None:
            raise ValueError("give --images (a folder) or --manifest")
        if not args.fps > 0:
            raise ValueError(f"--fps must be > 0, got {args.fps}")
        root = Path(args.images)
        paths = _list_images(root)
        t = np.arange(len(paths)) / args.fps
    ck = out / ".partial"
    if args.restart and ck.exists():
        shutil.rmtree(ck)
    res = localize_images(
        idx,
        paths,
        root,
        matcher=MnnRatioMatcher(ratio=args.ratio),
        labels=_labels(args),
        top_n=args.top_n,
        checkpoint=ck,
        progress=not args.no_progress,
    )
    size_r = np.array(
        [idx.traversals[int(idx.refs.traversal[max(j, 0)])]["image_size"] for j in res.ref],
        np.int32,
    )
    rows, mask, n_kpm = build_dkpm_batch(
        res.offsets,
        res.kp_q,
        res.kp_r,
        res.scores,
        res.class_q,
        res.class_r,
        np.ascontiguousarray(res.image_size),
        np.ascontiguousarray(size_r),
        len=model.len,
    )
    mix = model.predict(rows, mask)  # (N, K, 4) car frame
    cfg = kse.TrackConfig(filter=args.filter, gating=args.gating, reject_level=args.level)
    print(f"kse localize: {apply_error_args(cfg, args, args.model)}")
    track = kse.run_track(t, res.fix_xy, mix, cfg, gps)
    states = np.asarray(track.states)
    covs = np.asarray(track.covs)
    k = mix.shape[1]
    names = [f"{c}{i}" for i in range(k) for c in ("w", "sx", "sy", "rho")]

    def write_csv(path: Path, header: list[str], cols: list[Any]) -> None:
        import csv

        tmp = atomic_path(path)
        with tmp.open("w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(header)
            for r in zip(*cols, strict=True):
                wr.writerow([v if isinstance(v, str) else repr(float(v)) for v in r])
        os.replace(tmp, path)

    ll = idx.frame.to_latlon(res.fix_xy) if idx.frame is not None else None
    fix_cols: list[Any] = [t, paths, res.fix_xy[:, 0], res.fix_xy[:, 1], res.n_kpm]
    fix_cols.append([idx.refs.paths[j] if j >= 0 else "" for j in res.ref])
    fix_head = ["t", "path", "x", "y", "n_kpm", "reference"]
    if ll is not None:
        fix_cols += [ll[:, 0], ll[:, 1]]
        fix_head += ["lat", "lon"]
    write_csv(out / "fixes.csv", fix_head, fix_cols)
    write_csv(out / "mixtures.csv", ["t", *names], [t, *mix.reshape(len(t), -1).T])
    tr_head = ["t", "x", "y", "theta", "v", "theta_dot", "p_xx", "p_xy", "p_yy", "rejected"]
    tr_cols: list[Any] = [t, *states.T, covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]]
    tr_cols.append(np.asarray(track.rejected, float))
    tl = idx.frame.to_latlon(states[:, :2]) if idx.frame is not None else None
    if tl is not None:
        tr_cols += [tl[:, 0], tl[:, 1]]
        tr_head += ["lat", "lon"]
    write_csv(out / "track.csv", tr_head, tr_cols)
    if tl is not None and ll is not None:
        ok = np.asarray(track.initialized, bool)
        feats: list[dict[str, Any]] = [
            {
                "type": "Feature",
                "geometry": {
                    "type": "LineString",
                    "coordinates": [[float(b), float(a)] for a, b in tl[ok]],
                },
                "properties": {"name": "filtered track", "filter": args.filter},
            }
        ]
        for i in range(len(t)):
            if not np.all(np.isfinite(ll[i])):
                continue
            feats.append(
                {
                    "type": "Feature",
                    "geometry": {
                        "type": "Point",
                        "coordinates": [float(ll[i, 1]), float(ll[i, 0])],
                    },
                    "properties": {
                        "t": float(t[i]),
                        "kind": "fix",
                        "n_kpm": int(res.n_kpm[i]),
                        "rejected": bool(track.rejected[i]),
                        "track_sigma_m": float(np.sqrt(max(covs[i, 0, 0] + covs[i, 1, 1], 0))),
                    },
                }
            )
        write_json_atomic(out / "track.geojson", {"type": "FeatureCollection", "features": feats})
    else:
        print("kse localize: no geodetic origin (x/y manifest): track.geojson not written")
    from kse.plotting import plot_track

    plot_track(
        out / "track.png",
        t,
        states,
        covs,
        gt=gps,
        fixes=res.fix_xy,
        rejected=np.asarray(track.rejected, bool),
        every=args.every,
        title=f"kse localize ({args.filter}, gating {args.gating})",
    )
    summary = {
        "images": len(paths),
        "n_fixes": int(track.n_fixes),
        "n_rejected": int(track.n_rejected),
        "median_n_kpm": float(np.median(n_kpm)) if len(n_kpm) else 0.0,
        "filter": args.filter,
        "gating": args.gating,
    }
    if gps is not None and track.d_err is not None:
        summary["d_err_vs_manifest_gps_m"] = float(track.d_err)
    write_json_atomic(out / "summary.json", summary)
    print(f"kse localize: {json.dumps(summary)} -> {out}")
    return 0
