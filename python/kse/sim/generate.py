# SPDX-License-Identifier: Apache-2.0
"""End to end: world -> observations -> retrieval -> a kse dataset folder, plus the raw-fix
error summary and histograms."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from kse.io.dataset import Dataset, Traversal, retrieval_dist_from_cosine
from kse.sim.camera import Camera
from kse.sim.config import SimConfig
from kse.sim.retrieval import (
    Embeddings,
    Observations,
    RefDatabase,
    Retrieval,
    concat_observations,
    global_descriptors,
    observe,
    retrieve,
)
from kse.sim.world import TraversalPlan, World, build_world


def simulate(
    config: SimConfig | str | os.PathLike[str] | None,
    out_dir: str | os.PathLike[str],
    progress: bool = True,
    world: World | None = None,
) -> Dataset:
    """Generate the simulated dataset into out_dir and return it (prints a calibration summary
    when progress is on). config: a SimConfig, a JSON path, or None for the default (demo)."""
    cfg = config if isinstance(config, SimConfig) else SimConfig.load(config)
    world = world if world is not None else build_world(cfg)
    camera = Camera.from_config(cfg.camera)
    seeds = np.random.SeedSequence([cfg.seed, 7]).spawn(2 + 2 * len(world.traversals))
    emb = Embeddings(world, int(seeds[0].generate_state(1)[0]))
    refs = [p for p in world.traversals if p.role == "reference"]
    queries = [p for p in world.traversals if p.role == "query"]
    obs, desc = _observe_all(world, camera, emb, cfg, seeds, progress)
    db = _reference_database(refs, obs, desc, sorted(cfg.conditions))
    out = Path(out_dir)
    ds = Dataset.create(out, meta={"generator": "kse.sim", "config": cfg.to_dict()})
    w, h = (int(v) for v in cfg.camera.image_size)
    for p in refs:
        ds.add(_reference_traversal(p, (w, h)))
    nq = sum(len(p.s) for p in queries)
    bar = tqdm(total=nq, desc="simulate: retrieve", unit="query", disable=not progress)
    for p in queries:
        rng = np.random.default_rng(seeds[3 + 2 * p.index])
        r = retrieve(
            obs[p.name], desc[p.name], p.condition, db, cfg, rng, bar if progress else None
        )
        ds.add(_query_traversal(p, r, db, (w, h)))
    bar.close()
    summary = error_summary(ds)
    ds.manifest["meta"]["summary"] = summary
    ds._save()
    if progress:
        print(format_summary(summary))
    return ds


def _observe_all(
    world: World,
    camera: Camera,
    emb: Embeddings,
    cfg: SimConfig,
    seeds: list[np.random.SeedSequence],
    progress: bool,
) -> tuple[dict[str, Observations], dict[str, np.ndarray]]:
    """Observations and global descriptors of every traversal, by name; traversal p draws
    from its own stream seeds[2 + 2 * p.index]."""
    total = sum(len(p.s) for p in world.traversals)
    bar = tqdm(total=total, desc="simulate: observe", unit="frame", disable=not progress)
    obs: dict[str, Observations] = {}
    desc: dict[str, np.ndarray] = {}
    for p in world.traversals:
        rng = np.random.default_rng(seeds[2 + 2 * p.index])
        obs[p.name] = observe(world, camera, p, rng, progress=bar if progress else None)
        desc[p.name] = global_descriptors(obs[p.name], emb, p.condition, cfg, rng)
    bar.close()
    return obs, desc


def _reference_database(
    refs: list[TraversalPlan],
    obs: dict[str, Observations],
    desc: dict[str, np.ndarray],
    conds: list[str],
) -> RefDatabase:
    """The reference traversals' frames concatenated into one retrieval database (conds: the
    sorted condition names)."""
    return RefDatabase(
        desc=np.concatenate([desc[p.name] for p in refs]),
        traversal=np.concatenate([np.full(len(p.s), i, np.int32) for i, p in enumerate(refs)]),
        frame=np.concatenate([np.arange(len(p.s)) for p in refs]),
        condition=np.concatenate([np.full(len(p.s), conds.index(p.condition)) for p in refs]),
        gps_xy=np.concatenate([p.gps_xy for p in refs if p.gps_xy is not None]),
        obs=concat_observations([obs[p.name] for p in refs]),
    )


def _reference_traversal(p: TraversalPlan, image_size: tuple[int, int]) -> Traversal:
    """The dataset traversal of reference plan p (ground truth and its GPS labels)."""
    return Traversal(
        name=p.name,
        role="reference",
        condition=p.condition,
        split=p.split,
        t=p.t,
        gt_xy=p.xy,
        gt_heading=p.heading,
        image_size=image_size,
        gps_xy=p.gps_xy,
        attrs={"simulated": True, "speed_mean": float(p.speed.mean())},
    )


def _query_traversal(
    p: TraversalPlan, r: Retrieval, db: RefDatabase, image_size: tuple[int, int]
) -> Traversal:
    """The dataset traversal of query plan p: its retrieval r against db as fixes, matches and
    candidates."""
    return Traversal(
        name=p.name,
        role="query",
        condition=p.condition,
        split=p.split,
        t=p.t,
        gt_xy=p.xy,
        gt_heading=p.heading,
        image_size=image_size,
        fix_xy=db.gps_xy[r.ref_row],
        ref_traversal=db.traversal[r.ref_row].astype(np.int32),
        ref_index=db.frame[r.ref_row].astype(np.int64),
        match_offsets=r.offsets,
        kp_q=r.kp_q.astype(np.float32),
        kp_r=r.kp_r.astype(np.float32),
        scores=r.scores.astype(np.float32),
        class_q=r.class_q.astype(np.uint8),
        class_r=r.class_r.astype(np.uint8),
        cand_xy=db.gps_xy[r.cand_row],
        retrieval_dist=retrieval_dist_from_cosine(r.cand_sim),
        attrs={"simulated": True},
    )


def error_summary(ds: Dataset) -> dict[str, Any]:
    """Raw-fix error statistics per query traversal: mean/median/p95 |e|, along-track and
    lateral shares (mean |e_y| and |e_x| over mean |e_x| + |e_y|), mean n_kpm."""
    out: dict[str, Any] = {}
    for tr in ds.queries():
        e = tr.error_car()
        d = np.hypot(e[:, 0], e[:, 1])
        ax, ay = np.abs(e[:, 0]).mean(), np.abs(e[:, 1]).mean()
        out[tr.name] = {
            "condition": tr.condition,
            "split": tr.split,
            "n": len(tr),
            "mean_m": float(d.mean()),
            "median_m": float(np.median(d)),
            "p95_m": float(np.percentile(d, 95)),
            "max_m": float(d.max()),
            "along_share": float(ay / max(ax + ay, 1e-12)),
            "lateral_share": float(ax / max(ax + ay, 1e-12)),
            "mean_n_kpm": float(tr.n_kpm.mean()),
        }
    return out


def format_summary(summary: dict[str, Any]) -> str:
    """A Markdown table of error_summary."""
    lines = [
        "| traversal | n | mean (m) | median (m) | p95 (m) | max (m) | along | lateral | n_kpm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in summary.items():
        lines.append(
            f"| {name} | {s['n']} | {s['mean_m']:.2f} | {s['median_m']:.2f} | {s['p95_m']:.2f} "
            f"| {s['max_m']:.1f} | {s['along_share']:.2f} | {s['lateral_share']:.2f} "
            f"| {s['mean_n_kpm']:.1f} |"
        )
    return "\n".join(lines)


def plot_error_histograms(ds: Dataset, path: str | os.PathLike[str], max_m: float = 80.0) -> None:
    """Histograms of the raw-fix error per query traversal (|e|, and along-track e_y), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kse.io.atomic import atomic_write

    trs = list(ds.queries())
    fig, axes = plt.subplots(2, len(trs), figsize=(3.2 * len(trs), 5.5), squeeze=False)
    for j, tr in enumerate(trs):
        e = tr.error_car()
        d = np.hypot(e[:, 0], e[:, 1])
        ax = axes[0, j]
        ax.hist(np.minimum(d, max_m), bins=60, range=(0, max_m), color="C0")
        ax.set_yscale("log")
        ax.set_title(
            f"{tr.name}\nmean {d.mean():.1f} m, p95 {np.percentile(d, 95):.1f} m", fontsize=8
        )
        ax.set_xlabel(f"|e| (m), last bin >= {max_m:g} m", fontsize=8)
        ax = axes[1, j]
        ax.hist(np.clip(e[:, 1], -max_m, max_m), bins=80, range=(-max_m, max_m), color="C1",
                label="along (e_y)", alpha=0.7)  # fmt: skip
        ax.hist(np.clip(e[:, 0], -max_m, max_m), bins=80, range=(-max_m, max_m), color="C2",
                label="lateral (e_x)", alpha=0.7)  # fmt: skip
        ax.set_yscale("log")
        ax.set_xlabel("car-frame error (m)", fontsize=8)
        ax.legend(fontsize=6)
    fig.tight_layout()
    with atomic_write(path, "path") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)
        os.chmod(tmp, 0o644)
