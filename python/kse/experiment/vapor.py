# SPDX-License-Identifier: Apache-2.0
"""The VAPOR baseline of Table I's row 1 in the experiment (kse.net.vapor, docs/experiment.md).

Three resumable steps, each recorded in state.json: ``vapor_render`` renders the reference
traversals (every ``ref_stride``-th frame) and every evaluation query at low resolution with
kse.sim.render (one ``vapor/renders/<traversal>.npz`` per traversal, written atomically, so an
interrupted render resumes at the traversal it stopped in); ``vapor_train`` trains the regressor
on the reference images labelled with the references' GPS labels and headings (never a query
image) into ``vapor/model.pt``; ``vapor_predict`` samples each evaluation image's hypotheses,
fits the K-component mixture and writes ``vapor/predictions.npz``.

VAPOR's fix is its own regressed position, not the retrieval's: ``fixes(q)`` gives it to the
filters, ``params(q)`` the mixture rows about it (car frame of VAPOR's own heading) and
``errors(q)`` its car-frame errors (ground-truth heading, as every other model's).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from kse.experiment.config import ExperimentConfig
from kse.experiment.steps import Query, State, log, save_npz
from kse.io.dataset import Dataset, Traversal, car_from_inertial

__all__ = ["VaporModel", "simulated_world"]

# added to the experiment's seed for VAPOR's own generators (training, sampling, the EM seeds):
# VAPOR draws from no stream another step uses
SEED_OFFSET = 7_000


def _sim_config(ds: Dataset) -> dict[str, Any] | None:
    """The kse.sim config in a simulated dataset's manifest, or None for a dataset that kse.sim
    did not write."""
    meta = ds.manifest.get("meta", {})
    if meta.get("generator") != "kse.sim" or "config" not in meta:
        return None
    return dict(meta["config"])


def simulated_world(ds: Dataset) -> Any:
    """The kse.sim World a simulated dataset was generated from (rebuilt from the config in its
    manifest), or None for a dataset that kse.sim did not write."""
    config = _sim_config(ds)
    if config is None:
        return None
    from kse.sim import SimConfig, build_world

    return build_world(SimConfig.from_dict(config))


# frames per render task: small enough for a steady progress bar and an even split over the
# worker processes, large enough that a task's pickling is noise next to its rendering
RENDER_CHUNK = 1000

_WORKER_WORLD: Any = None  # the World of a render worker process (built once per process)


def _init_render_worker(config: dict[str, Any]) -> None:
    global _WORKER_WORLD
    from kse.sim import SimConfig, build_world

    _WORKER_WORLD = build_world(SimConfig.from_dict(config))


def _render_frames(
    world: Any, name: str, frames: np.ndarray, size: list[int], n: int, gt_xy: np.ndarray
) -> np.ndarray:
    """(len(frames), H, W, 3) uint8 renders of a traversal's frames, as
    kse.sim.render_traversals seeds them (same noise per frame), so a frame's image does not
    depend on who renders it. ``n`` and ``gt_xy`` (the frames' positions) are the dataset's: a
    drive that the World does not build is refused."""
    from kse.sim.render import Renderer

    plan = world.traversal(name)
    if len(plan.t) != n or not np.allclose(plan.xy[frames], gt_xy):
        raise ValueError(
            f"{name}: the dataset's drive is not the one its simulator config builds "
            "(re-simulate, or set vapor=false)"
        )
    renderer = Renderer(world, image_size=(size[0], size[1]))
    out = np.empty((len(frames), size[1], size[0], 3), np.uint8)
    for j, i in enumerate(frames):
        i = int(i)
        out[j], _ = renderer.render(
            plan.xy[i], plan.heading[i], plan.condition, plan.index, seed=plan.index * 100003 + i
        )
    return out


def _render_task(task: tuple[str, np.ndarray, list[int], int, np.ndarray]) -> np.ndarray:
    return _render_frames(_WORKER_WORLD, *task)


class VaporModel:
    """VAPOR in the experiment: ``run`` does its three steps (resumed when done), then
    ``fixes``, ``params`` and ``errors`` serve the evaluation queries."""

    key = "vapor"

    def __init__(self, cfg: ExperimentConfig, out: Path, state: State, progress: bool) -> None:
        from kse.net.vapor import VaporConfig

        self.cfg, self.state, self.progress = cfg, state, progress
        self.vcfg = VaporConfig.from_dict(cfg.vapor_config.to_dict(), where="vapor_config")
        self.dir = out / "vapor"
        self.seed = cfg.seed + SEED_OFFSET
        self.pred: dict[str, np.ndarray] = {}
        # render worker processes (the renders are the same for any number; see _render_missing)
        self.jobs = max(1, os.cpu_count() or 1)

    def _frames(self, tr: Traversal) -> np.ndarray:
        step = self.vcfg.ref_stride if tr.role == "reference" else 1
        return np.arange(0, len(tr), step)

    def _renders(self, ds: Dataset, trs: list[Traversal]) -> dict[str, np.ndarray]:
        """Step vapor_render: the cached renders of every traversal (rendering the missing ones
        from the World that ds was simulated from, in ``jobs`` worker processes)."""
        from tqdm import tqdm

        rdir = self.dir / "renders"
        rdir.mkdir(parents=True, exist_ok=True)
        done = self.state.done("vapor_render")
        t0 = time.time()
        todo = [tr for tr in trs if not (rdir / f"{tr.name}.npz").is_file()]
        if todo:
            self._render_missing(ds, todo, rdir, tqdm)
        out = {}
        for tr in trs:
            with np.load(rdir / f"{tr.name}.npz") as z:
                if not np.array_equal(z["frames"], self._frames(tr)):
                    raise ValueError(f"{rdir / tr.name}.npz: frames differ from this config's")
                out[tr.name] = z["images"]
        if not done:
            sizes = {tr.name: len(out[tr.name]) for tr in trs}
            self.state.mark("vapor_render", time.time() - t0, {"frames": sizes})
        return out

    def _render_missing(self, ds: Dataset, todo: list[Traversal], rdir: Path, tqdm: Any) -> None:
        """Renders the traversals in ``todo`` in chunks of RENDER_CHUNK frames, each written to
        its npz (atomically) once all its chunks are in: an interrupted render resumes at the
        first traversal it had not finished. The chunks are rendered in order and the images do
        not depend on the process that renders them, so any ``jobs`` gives the same files."""
        config = _sim_config(ds)
        if config is None:
            raise ValueError(f"{ds.root}: VAPOR renders its images, and kse.sim did not write it")
        size = self.vcfg.image_size
        tasks, owner = [], []
        for tr in todo:
            frames = self._frames(tr)
            for c0 in range(0, len(frames), RENDER_CHUNK):
                f = frames[c0 : c0 + RENDER_CHUNK]
                tasks.append((tr.name, f, size, len(tr), tr.gt_xy[f]))
                owner.append(tr)
        n = sum(len(t[1]) for t in tasks)
        jobs = max(1, min(self.jobs, len(tasks)))
        log(
            f"VAPOR: rendering {n} frames at {size[0]}x{size[1]} ({len(todo)} traversals, "
            f"{jobs} process{'es' if jobs > 1 else ''})"
        )
        bar = tqdm(total=n, desc="VAPOR: render", unit="img", disable=not self.progress)
        pool = None
        if jobs > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn, not fork: the parent has torch's and OpenCV's thread pools running
            pool = ProcessPoolExecutor(
                jobs, multiprocessing.get_context("spawn"), _init_render_worker, (config,)
            )
            results = pool.map(_render_task, tasks)
        else:
            world = simulated_world(ds)
            results = (_render_frames(world, *t) for t in tasks)
        try:
            parts: list[np.ndarray] = []
            for k, imgs in enumerate(results):
                parts.append(imgs)
                bar.update(len(imgs))
                tr = owner[k]
                if k + 1 == len(tasks) or owner[k + 1] is not tr:
                    imgs_tr = np.concatenate(parts)
                    save_npz(rdir / f"{tr.name}.npz", images=imgs_tr, frames=self._frames(tr))
                    parts = []
        finally:
            bar.close()
            if pool is not None:
                pool.shutdown(cancel_futures=True)

    def _train(self, refs: list[Traversal], renders: dict[str, np.ndarray]) -> Any:
        """Step vapor_train: on the references' images, GPS labels and headings only."""
        from kse.net.vapor import load_vapor, train_vapor

        path = self.dir / "model.pt"
        if self.state.done("vapor_train") and path.is_file():
            return load_vapor(path)
        t0 = time.time()
        imgs = np.concatenate([renders[r.name] for r in refs])
        pos = np.concatenate(
            [(r.gps_xy if r.gps_xy is not None else r.gt_xy)[self._frames(r)] for r in refs]
        )
        head = np.concatenate([r.gt_heading[self._frames(r)] for r in refs])
        log(f"VAPOR: training on {len(imgs)} reference images, {self.vcfg.epochs} epochs")
        reg, hist = train_vapor(imgs, pos, head, self.vcfg, seed=self.seed, progress=self.progress)
        reg.save(path, {"n_train": len(imgs), "loss": hist})
        self.state.mark(
            "vapor_train", time.time() - t0, {"n_train": len(imgs), "final_loss": hist[-1]}
        )
        return reg

    def run(self, ds: Dataset, refs: list[Traversal], eval_q: list[Query]) -> None:
        """The three steps (each skipped when state.json has it and its file is there)."""
        pred_path = self.dir / "predictions.npz"
        if not (self.state.done("vapor_predict") and pred_path.is_file()):
            renders = self._renders(ds, [*refs, *(q.tr for q in eval_q)])
            reg = self._train(refs, renders)
            t0 = time.time()
            arrays: dict[str, np.ndarray] = {}
            for i, q in enumerate(eval_q):
                p = reg.predict(renders[q.tr.name], seed=self.seed + 101 + i)
                arrays |= {
                    f"{q.tr.name}/fix_xy": p.fix_xy,
                    f"{q.tr.name}/heading": p.heading,
                    f"{q.tr.name}/params": p.params,
                    f"{q.tr.name}/weights": p.gmm.weights,
                    f"{q.tr.name}/means": p.gmm.means,
                    f"{q.tr.name}/covs": p.gmm.covs,
                    f"{q.tr.name}/samples": p.samples.astype(np.float32),
                }
            save_npz(pred_path, **arrays)
            self.state.mark("vapor_predict", time.time() - t0)
        with np.load(pred_path) as z:
            self.pred = {k: z[k] for k in z.files}
        for cond, v in self.fix_error_summary(eval_q).items():
            log(f"VAPOR {cond}: fix error mean {v['mean']:.1f} m, median {v['median']:.1f} m")

    def fixes(self, q: Query) -> np.ndarray:
        return self.pred[f"{q.tr.name}/fix_xy"].astype(np.float64)

    def params(self, q: Query) -> np.ndarray:
        return self.pred[f"{q.tr.name}/params"].astype(np.float64)

    def errors(self, q: Query) -> np.ndarray:
        """(N, 2) e = r_gt - fix in the query's car frame (ground-truth heading)."""
        return car_from_inertial(q.tr.gt_xy - self.fixes(q), q.tr.gt_heading)

    def fix_error_summary(self, eval_q: list[Query]) -> dict[str, dict[str, float]]:
        """Mean / median |e| (m) of VAPOR's fixes per condition."""
        out = {}
        for q in eval_q:
            e = np.linalg.norm(q.tr.gt_xy - self.fixes(q), axis=1)
            out[q.tr.condition] = {"mean": float(e.mean()), "median": float(np.median(e))}
        return out
