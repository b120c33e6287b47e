# SPDX-License-Identifier: Apache-2.0
"""Right-place rate, fix error and no-fix rate of the image front end on a drive rendered from
the simulator, with and without geometric verification, and the location prior's effect
(docs/frontend.md, "Measured on rendered drives"). Runs in a few minutes on 2 cores.

The index holds ref_sunny over the first 300 m of the quick world's route (urban, then
residential); the queries are eval_sunny / eval_night / eval_snowy inside that stretch, and
the same three conditions on the highway stretch beyond it (380-490 m), which is NOT in the
index and must get no fix.

Definitions: a query is at the **right place** when the true position of the chosen reference
is within 5 m (10 m) of the query's true position; the **fix error** is |fix - true position|
(the fix is the reference's GPS label, so it carries the GPS noise); **no fix** = the best
candidate had fewer than min_inliers verified inliers (raw matches without verification).

    PYTHONPATH=python:build/python python scripts/measure_frontend.py [--out DIR] [--jobs N]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

SIZE = (480, 300)
INDEXED = (0.0, 300.0)
OUTSIDE = (380.0, 490.0)
CONDITIONS = ("sunny", "night", "snowy")
THRESHOLDS = (0, 10, 12, 15, 20, 25, 30)


def _render(out: Path) -> tuple[Any, dict[str, np.ndarray]]:
    from kse.sim import SimConfig, build_world
    from kse.sim.render import render_traversals

    world = build_world(SimConfig.load(profile="quick"))
    ref = world.traversal("ref_sunny")
    frames = {"ref_sunny": np.flatnonzero((ref.s >= INDEXED[0]) & (ref.s <= INDEXED[1]))}
    for c in CONDITIONS:
        s = world.traversal(f"eval_{c}").s
        frames[f"eval_{c}"] = np.concatenate(
            [
                np.flatnonzero((s > INDEXED[0] + 10) & (s < INDEXED[1] - 10))[::3],
                np.flatnonzero((s > OUTSIDE[0]) & (s < OUTSIDE[1]))[::5],
            ]
        )
    if not (out / "manifest.csv").is_file():
        render_traversals(world, out, list(frames), frames, SIZE)
    return world, frames


def _front_end(out: Path, jobs: int | None) -> tuple[Any, Any, dict[str, dict[str, Any]]]:
    from kse.frontend import PngLabels, SiftExtractor, VladConfig, build_index, read_manifest
    from kse.frontend.pipeline import localize_images
    from kse.frontend.verify import VerifyConfig

    m = read_manifest(out / "manifest.csv")
    labels = PngLabels(out / "labels")
    vlad = VladConfig(n_clusters=32, pca_dim=64, max_train_descriptors=50_000)
    idx = build_index(m, out / "index", SiftExtractor(), labels, vlad, jobs=jobs)
    runs: dict[str, dict[str, Any]] = {}
    for name, vc in (("verified", VerifyConfig()), ("raw", VerifyConfig(method="none"))):
        runs[name] = {
            q.name: localize_images(
                idx,
                q.paths,
                m.root,
                labels=labels,
                top_n=10,
                verify=vc,
                min_inliers=0,
                jobs=jobs,
            )  # fmt: skip
            for q in m.select("query")
        }
    return m, idx, runs


def _stats(world: Any, frames: dict[str, np.ndarray], idx: Any, res: Any, name: str) -> Any:
    """(inside mask, right-place distance of the chosen reference, fix error, best count)."""
    q = world.traversal(name)
    sel = frames[name]
    q_xy = q.xy[sel]
    inside = (q.s[sel] > INDEXED[0]) & (q.s[sel] < INDEXED[1])
    ref_true = world.traversal("ref_sunny").xy[frames["ref_sunny"]]
    chosen = ref_true[idx.refs.frame[np.clip(res.ref, 0, None)]]
    dist = np.hypot(*(chosen - q_xy).T)
    err = np.hypot(*(res.fix_xy - q_xy).T)
    return inside, dist, err, res.n_inliers


def _table(world: Any, frames: dict[str, np.ndarray], idx: Any, runs: Any, t_ver: int) -> str:
    lines = [
        "| condition | verification | min count | right place ≤5 m | ≤10 m | median fix error "
        "(m) | no fix (in index) | fix outside the index |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for c in CONDITIONS:
        for run, thr in (("raw", 0), ("verified", 0), ("verified", t_ver)):
            inside, dist, err, cnt = _stats(world, frames, idx, runs[run][f"eval_{c}"], f"eval_{c}")
            fix = cnt >= thr
            a = inside & fix
            lines.append(
                f"| {c} | {'MAGSAC' if run == 'verified' else 'none'} | {thr} | "
                f"{np.mean(((dist <= 5) & fix)[inside]):.2f} | "
                f"{np.mean(((dist <= 10) & fix)[inside]):.2f} | "
                f"{np.median(err[a]) if a.any() else float('nan'):.1f} | "
                f"{1 - np.mean(fix[inside]):.2f} | {np.mean(fix[~inside]):.2f} |"
            )
    return "\n".join(lines)


def _sweep(world: Any, frames: dict[str, np.ndarray], idx: Any, runs: Any) -> str:
    lines = [
        "| min count | run | right fixes (in index) | wrong fixes (in index) | fixes outside |",
        "|---:|---|---:|---:|---:|",
    ]
    for thr in THRESHOLDS:
        for run in ("raw", "verified"):
            r = w = o = n_in = n_out = 0
            for c in CONDITIONS:
                inside, dist, _, cnt = _stats(
                    world, frames, idx, runs[run][f"eval_{c}"], f"eval_{c}"
                )
                fix = cnt >= thr
                r += int(np.sum(inside & fix & (dist <= 10)))
                w += int(np.sum(inside & fix & (dist > 10)))
                o += int(np.sum(~inside & fix))
                n_in += int(inside.sum())
                n_out += int((~inside).sum())
            lines.append(f"| {thr} | {run} | {r / n_in:.2f} | {w / n_in:.2f} | {o / n_out:.2f} |")
    return "\n".join(lines)


def _prior_rows(world: Any, frames: dict[str, np.ndarray], idx: Any, runs: Any, thr: int) -> str:
    """The prior on the verified candidates (inside the index), with a constant 3 m fix noise
    in place of KSE-Net (the prior changes which candidate is the fix, not its noise)."""
    import kse
    from kse.frontend.prior import choose_with_prior

    lines = [
        "| condition | prior | right place ≤10 m | wrong fixes | no fix | track error median (m) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for c in CONDITIONS:
        name = f"eval_{c}"
        res = runs["verified"][name]
        q = world.traversal(name)
        sel = frames[name]
        inside = (q.s[sel] > INDEXED[0]) & (q.s[sel] < INDEXED[1])
        n = int(inside.sum())
        t, gt = q.t[sel][inside], q.xy[sel][inside]
        ref = np.where(res.n_inliers[inside] >= thr, res.ref[inside], -1)
        mix = np.tile([1.0, 3.0, 3.0, 0.0], (n, 1, 1))
        cfg = kse.TrackConfig(filter="gsf", gating="gm", reject_level=0.01)

        def same_noise(i: int, j: int, mix: np.ndarray = mix) -> np.ndarray:
            return mix[i]

        ref_true = world.traversal("ref_sunny").xy[frames["ref_sunny"]]
        for prior in (False, True):
            if prior:
                pc = choose_with_prior(
                    t, idx.refs.xy, res.cand_ref[inside], res.cand_inliers[inside], ref, mix,
                    same_noise, cfg, thr,
                )  # fmt: skip
                r, track = pc.ref, pc.track
            else:
                r = ref
                fixes = np.where((r >= 0)[:, None], idx.refs.xy[np.clip(r, 0, None)], np.nan)
                track = kse.run_track(t, fixes, mix, cfg)
            d = np.hypot(*(ref_true[idx.refs.frame[np.clip(r, 0, None)]] - gt).T)
            te = np.median(np.hypot(*(np.asarray(track.states)[:, :2] - gt).T))
            lines.append(
                f"| {c} | {'on' if prior else 'off'} | {np.mean((r >= 0) & (d <= 10)):.2f} | "
                f"{np.mean((r >= 0) & (d > 10)):.2f} | {np.mean(r < 0):.2f} | {te:.1f} |"
            )
    return "\n".join(lines)


def _recall_rows(world: Any, frames: dict[str, np.ndarray], idx: Any, runs: Any) -> str:
    """Recall@1/5/10 at 25 m and 10 m of the queries inside the index, true positions of query
    and references (kse.frontend.recall; the outside queries have no positive at all and would
    only lower every figure by their share), in retrieval order and re-ranked by inliers."""
    from kse.frontend.recall import recall_at_n, rerank_by_inliers

    ref_true = world.traversal("ref_sunny").xy[frames["ref_sunny"]][idx.refs.frame]
    lines = [
        "| condition | order | R@1 25 m | R@5 25 m | R@10 25 m | R@1 10 m | R@5 10 m | R@10 10 m |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for c in CONDITIONS:
        name = f"eval_{c}"
        q = world.traversal(name)
        sel = frames[name]
        inside = (q.s[sel] > INDEXED[0]) & (q.s[sel] < INDEXED[1])
        res = runs["verified"][name]
        cands = {
            "retrieval": res.cand_ref,
            "verified": rerank_by_inliers(res.cand_ref, res.cand_inliers),
        }
        for order, cand in cands.items():
            r = recall_at_n(cand[inside], ref_true, q.xy[sel][inside], ns=(1, 5, 10))["recall"]
            vals = [r[t][n] for t in ("25", "10") for n in ("1", "5", "10")]
            lines.append(f"| {c} | {order} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)


def main() -> int:
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="work folder (renders are reused)")
    ap.add_argument("--jobs", type=int, default=None)
    args = ap.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="kse-measure-"))
    world, frames = _render(out)
    _, idx, runs = _front_end(out, args.jobs)
    thr = DEFAULT_MIN_INLIERS
    print(f"## Front end on a rendered drive ({SIZE[0]}x{SIZE[1]}, SIFT 2000, top-10)\n")
    print(_table(world, frames, idx, runs, thr) + "\n")
    print("### min count sweep (all three conditions)\n")
    print(_sweep(world, frames, idx, runs) + "\n")
    print("### Recall@N (queries inside the index, top-10)\n")
    print(_recall_rows(world, frames, idx, runs) + "\n")
    print(f"### location prior (verified, min_inliers {thr})\n")
    print(_prior_rows(world, frames, idx, runs, thr))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
