# SPDX-License-Identifier: Apache-2.0
"""Low-resolution routes: how often kse's defaults fix a 160x120 query right, against a
denseVLAD baseline run side by side (issue 27).

The simulator's renders of a stretch of road (a reference drive and query drives in the other
conditions) are downscaled to 160x120 (cv2.INTER_AREA), as a low-resolution camera gives them.
kse index + kse match run with their defaults; a query's fix is right when the fixed reference
lies within ``--tol`` metres of the query's true position. The baseline is denseVLAD's recipe
(Torii et al., "24/7 place recognition by view synthesis", CVPR 2015): RootSIFT on a dense grid
at four region sizes, a VLAD codebook on the references, the top-1 retrieved reference as the
fix (it always gives one). kse's fix decision is ``--fix-rule`` (default ``distinct``:
kse.frontend.verify.FixRule); the table also gives the fixed-count rule's right / wrong
(``count``: at least ``--min-inliers``) from the same run.

    python scripts/lowres_route.py --out /tmp/lowres [--seed 7] [--size 160x120]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np


def _render(out: Path, seed: int, size: tuple[int, int], stretch: tuple[float, float]) -> Path:
    from kse.sim.config import SimConfig
    from kse.sim.render import render_traversals
    from kse.sim.world import build_world

    cfg = SimConfig.load(profile="quick", seed=seed)
    world = build_world(cfg)
    s0, s1 = stretch
    frames = {}
    for name in ("ref_sunny", "eval_sunny", "eval_night", "eval_snowy"):
        p = world.traversal(name)
        sel = np.flatnonzero((p.s > s0 + (0 if name.startswith("ref") else 5)) & (p.s < s1 - 5))
        frames[name] = sel[:: (2 if name.startswith("ref") else 5)]
    # rendered at 4x the target and downscaled: what a small sensor records
    big = (size[0] * 4, size[1] * 4)
    mf = render_traversals(world, out, list(frames), frames, big, progress=False)
    for png in (out / "images").rglob("*.png"):
        img = cv2.imread(str(png))
        cv2.imwrite(str(png), cv2.resize(img, size, interpolation=cv2.INTER_AREA))
    for png in (out / "labels").rglob("*.png"):
        lab = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST))
    return mf


def dense_rootsift(grey: np.ndarray, sizes: tuple[int, ...] = (4, 6, 8, 10)) -> np.ndarray:
    """RootSIFT on a dense grid (step 2 px at 160x120, scaled with the image) at the region
    sizes of denseVLAD (Torii et al. 2015: 4, 6, 8, 10 px bins at step 2)."""
    h, w = grey.shape
    step = max(2, round(2 * max(w, h) / 160))
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]
    out = []
    for s in sizes:
        m = 2 * s
        kps = [
            cv2.KeyPoint(float(x), float(y), float(4 * s))
            for y in range(m, h - m, step)
            for x in range(m, w - m, step)
        ]
        _, d = sift.compute(grey, kps)
        if d is not None:
            out.append(d)
    d = np.concatenate(out).astype(np.float32)
    d /= np.maximum(d.sum(1, keepdims=True), 1e-12)
    return np.sqrt(d)


def _dense_vlad_top1(m, root: Path) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    from kse.frontend.retrieval import GlobalIndex, Vlad, VladConfig

    def desc(path: str) -> np.ndarray:
        return dense_rootsift(cv2.imread(str(root / path), cv2.IMREAD_GRAYSCALE))

    refs = [p for t in m.select("reference") for p in t.paths]
    rd = [desc(p) for p in refs]
    vlad = Vlad.fit(rd, VladConfig(n_clusters=64, pca_dim=256, seed=0))
    index = GlobalIndex(np.stack([vlad.encode(d) for d in rd]), backend="numpy")
    out = {}
    for q in m.select("query"):
        g = np.stack([vlad.encode(desc(p)) for p in q.paths])
        out[q.name] = index.search(g, 1)[0][:, 0]
    return out


def _args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0, help="the simulated world's seed")
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--tol", type=float, default=10.0, help="right fix: within this many metres")
    ap.add_argument("--stretch", default="40,240", help="metres of road s0,s1")
    ap.add_argument(
        "--resize-min",
        type=int,
        default=None,
        help="SiftExtractor's resize_min (upsampling; default its own, 0 = none)",
    )
    ap.add_argument("--no-dense", action="store_true", help="skip the denseVLAD baseline (slow)")
    ap.add_argument(
        "--min-inliers", type=int, default=None, help="kse match's --min-inliers (default its own)"
    )
    ap.add_argument(
        "--fix-rule",
        choices=("distinct", "count"),
        default="distinct",
        help="the fix decision (kse.frontend.verify.FixRule kind; default distinct)",
    )
    return ap.parse_args(argv)


def _extractor(resize_min: int | None):  # type: ignore[no-untyped-def]
    """(SiftExtractor, index folder name) for --resize-min: None = the default policy."""
    from kse.frontend import SiftExtractor

    if resize_min is None:
        return SiftExtractor(), "index"
    if resize_min == 0:
        return SiftExtractor(resize_min=None), "index_up0"
    return SiftExtractor(resize_min=resize_min), f"index_up{resize_min}"


def main(argv: list[str] | None = None) -> int:
    from kse.frontend import build_index, localize_images
    from kse.frontend.manifest import read_manifest
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS
    from kse.frontend.semantics import PngLabels
    from kse.frontend.verify import FixRule

    a = _args(argv)
    size = tuple(int(v) for v in a.size.split("x"))
    s0, s1 = (float(v) for v in a.stretch.split(","))
    mf = a.out / "manifest.csv"
    if not mf.is_file():
        mf = _render(a.out, a.seed, size, (s0, s1))  # type: ignore[arg-type]
    m = read_manifest(mf)
    labels = PngLabels(a.out / "labels")
    ext, name = _extractor(a.resize_min)
    thr = DEFAULT_MIN_INLIERS if a.min_inliers is None else a.min_inliers
    idx = build_index(m, a.out / name, ext, labels, progress=False)
    ref_xy = np.asarray(idx.refs.xy)
    dense = None if a.no_dense else _dense_vlad_top1(m, m.root)
    rows, summary = [], {}
    for q in m.select("query"):
        res = localize_images(
            idx, q.paths, m.root, labels=labels, progress=False, min_inliers=thr,
            fix_rule=FixRule(kind=a.fix_rule),
        )  # fmt: skip
        truth = np.asarray(q.xy)
        fixed = res.ref >= 0
        xy = ref_xy[np.maximum(res.ref, 0)]
        err = np.linalg.norm(xy - truth, axis=1)
        right = fixed & (err <= a.tol)
        wrong = fixed & (err > a.tol)
        # the count rule from the same run: the best candidate (kept without a fix) >= thr
        cbest = res.cand_ref[np.arange(n := len(truth)), np.argmax(res.cand_inliers, axis=1)]
        cerr = np.linalg.norm(ref_xy[cbest] - truth, axis=1)
        cfix = res.n_inliers >= thr
        derr = (
            np.full(len(truth), np.inf)
            if dense is None
            else np.linalg.norm(ref_xy[dense[q.name]] - truth, axis=1)
        )
        summary[q.name] = {
            "queries": n,
            "kse_right": float(right.mean()),
            "kse_wrong": float(wrong.mean()),
            "kse_no_fix": float((~fixed).mean()),
            "count_right": float((cfix & (cerr <= a.tol)).mean()),
            "count_wrong": float((cfix & (cerr > a.tol)).mean()),
            "densevlad_right": None if dense is None else float((derr <= a.tol).mean()),
        }
        s = summary[q.name]
        rows.append(
            f"| {q.name} | {n} | {s['kse_right']:.2f} | {s['kse_wrong']:.2f} | "
            f"{s['kse_no_fix']:.2f} | {s['count_right']:.2f} | {s['count_wrong']:.2f} | "
            f"{'-' if dense is None else format(s['densevlad_right'], '.2f')} |"
        )
    print(
        f"{size[0]}x{size[1]} px, world seed {a.seed}, right = within {a.tol:g} m, "
        f"--fix-rule {a.fix_rule}, --min-inliers {thr}"
    )
    print(
        "| queries | n | kse right | kse wrong | kse no fix | count rule right | count rule "
        "wrong | denseVLAD top-1 right |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    print("\n".join(rows))
    (a.out / "lowres_summary.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
