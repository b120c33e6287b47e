# SPDX-License-Identifier: Apache-2.0
"""Scale-out benchmark: ``kse index`` built in shards (kse.frontend.shards) by the serial engine
in this process against Ray (kse.app.engines.RayEngine) with one and with two workers, on the
same rendered 960x600 reference images (200; 24 with --quick). Startup (ray.init, the workers'
environment check and their first imports) is reported apart from the build. Targets: at least
1.8x from one to two workers and at most 5 % overhead of one worker over serial, both without
startup. Also the per-image costs of each step and the bytes per image on disk, which
docs/scale-out.md projects to 10^6 and 10^7 references."""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SHARD = 25  # 8 shards of the 200 images (6 with --quick: 4 shards)


def _render(out: Path, n: int) -> Any:
    from kse.frontend import read_manifest
    from kse.sim import SimConfig, build_world
    from kse.sim.render import render_traversals

    world = build_world(SimConfig.load(profile="quick"))
    tr = world.traversal("ref_sunny")
    frames = {"ref_sunny": np.linspace(40, len(tr.t) - 1, n).astype(int)}
    mf = render_traversals(world, out, ["ref_sunny"], frames, (960, 600), progress=False)
    return read_manifest(mf)


def _hash(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode() + p.read_bytes())
    return h.hexdigest()


class _Timed:
    """An engine wrapper that records the seconds of each step (by its progress label)."""

    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self.threads_per_task = engine.threads_per_task
        self.executed = engine.executed
        self.steps: dict[str, float] = {}
        self.cpu = 0.0  # process CPU seconds of the shard tasks
        self.wall = 0.0  # and their wall seconds (summed over tasks running at once)

    def run(self, fn: Any, tasks: Any, shared: Any, desc: str) -> Any:
        t0, c0 = time.perf_counter(), time.process_time()
        out = self.engine.run(fn, tasks, shared, desc)
        self.steps[desc] = self.steps.get(desc, 0.0) + time.perf_counter() - t0
        if hasattr(self.engine, "seconds"):  # Ray: as the workers measured their tasks
            self.cpu += sum(r["seconds"]["cpu"] for r in out)
            self.wall += sum(r["seconds"]["wall"] for r in out)
        else:
            self.cpu += time.process_time() - c0
            self.wall += time.perf_counter() - t0
        return out


def _build(m: Any, dest: Path, engine: Any) -> tuple[float, dict[str, float], float, float]:
    from kse.frontend import PngLabels, SiftExtractor
    from kse.frontend.ann import IvfConfig
    from kse.frontend.shards import build_index_sharded

    timed = _Timed(engine)
    labels = PngLabels(Path(m.source).parent / "labels")
    t0 = time.perf_counter()
    shard = SHARD if len(m.select("reference")[0]) > 50 else 6
    idx = build_index_sharded(
        m, dest, SiftExtractor(2000), labels, None, timed, shard, IvfConfig(), jobs=1
    )
    total = time.perf_counter() - t0
    idx.close()
    return total, timed.steps, timed.cpu, timed.wall


class _OneCore:
    """The serial engine with OpenCV and BLAS at one thread inside its shard steps only, as a
    Ray worker runs them (the driver's own steps keep their threads in both)."""

    def __init__(self) -> None:
        from kse.frontend.shards import SerialEngine

        self.engine = SerialEngine(progress=False)
        self.threads_per_task = 1
        self.executed = self.engine.executed

    def run(self, fn: Any, tasks: Any, shared: Any, desc: str) -> Any:
        import cv2

        from kse.frontend.parallel import blas_threads

        before = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            with blas_threads(1):
                return self.engine.run(fn, tasks, shared, desc)
        finally:
            cv2.setNumThreads(before)


def _ray_startup() -> tuple[Any, float]:
    """ray.init of a local 2-CPU cluster and two warmed-up workers (kse imported)."""
    import ray

    from kse.app.engines import RayEngine

    t0 = time.perf_counter()
    # workers at niceness 0, as RayEngine starts a local Ray (Ray's default is 15)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        _system_config={"worker_niceness": 0},
    )
    RayEngine(progress=False)  # the workers' environment check

    @ray.remote(num_cpus=1)
    def warm() -> int:
        import kse.frontend.shards  # noqa: F401

        time.sleep(0.5)  # both at once: two worker processes
        return os.nice(0)

    assert ray.get([warm.remote() for _ in range(2)]) == [0, 0]
    return ray, time.perf_counter() - t0


Run = tuple[float, dict[str, float], float, float, str]  # build, steps, task CPU, task wall, hash


def _rows(n: int, runs: dict[str, Run], startup: float) -> str:
    lines = [
        "| engine | startup s | shard steps s | tasks at once | task CPU s | driver steps s | "
        "build s (no startup) | images/s (shard steps) | identical to serial |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    par = {k: sum(v[1].values()) for k, v in runs.items()}
    for name, (t, _, cpu, wall, h) in runs.items():
        st = "0" if name.startswith("serial") else f"{startup:.1f}"
        same = "yes" if h == runs["serial"][4] else "NO"
        lines.append(
            f"| {name} | {st} | {par[name]:.1f} | {wall / par[name]:.2f} | {cpu:.1f} | "
            f"{t - par[name]:.1f} | {t:.1f} | {n / par[name]:.2f} | {same} |"
        )
    p_s, p_1, p_2 = (par[k] for k in ("serial", "ray 1 worker", "ray 2 workers"))
    t_s, t_1, t_2 = (runs[k][0] for k in ("serial", "ray 1 worker", "ray 2 workers"))
    lines += [
        "",
        f"Shard steps (features, VLAD, IVF), without startup: 1 -> 2 workers **{p_1 / p_2:.2f}x** "
        f"(target >= 1.8x), 1 worker over serial **{100 * (p_1 / p_s - 1):+.1f} %** (target <= "
        f"5 %). Whole build: {t_1 / t_2:.2f}x and {100 * (t_1 / t_s - 1):+.1f} %.",
        "",
        "| step (serial, one core per shard) | ms per image |",
        "|---|---:|",
    ]
    steps = dict(runs["serial"][1])
    steps["driver: codebook + PCA fit, IVF training, merge, tables"] = t_s - sum(steps.values())
    lines += [f"| {k} | {1e3 * v / n:.1f} |" for k, v in steps.items()]
    return "\n".join(lines)


def _disk(folder: Path, n: int) -> str:
    sizes = {
        "local features (shards, float32)": sum(
            p.stat().st_size for p in (folder / "shards").glob("features_*.h5")
        ),
        "features.h5 (merged)": (folder / "features.h5").stat().st_size,
        "global.npy": (folder / "global.npy").stat().st_size,
    }
    rows = ["| file | KB per image |", "|---|---:|"]
    return "\n".join(rows + [f"| {k} | {v / n / 1024:.1f} |" for k, v in sizes.items()])


def run(quick: bool) -> str:
    from kse.app.engines import RayEngine

    n = 24 if quick else 200
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        m = _render(root / "drive", n)
        t_render = time.perf_counter() - t0
        load0 = os.getloadavg()
        runs: dict[str, Run] = {}
        runs["serial"] = (*_build(m, root / "serial", _OneCore()), _hash(root / "serial"))
        ray, startup = _ray_startup()
        try:
            for k, name in ((1, "ray 1 worker"), (2, "ray 2 workers")):
                engine = RayEngine(max_in_flight=k, progress=False)
                runs[name] = (*_build(m, root / name, engine), _hash(root / name))
        finally:
            ray.shutdown()
        again = "serial, again after Ray (load drift)"
        runs[again] = (*_build(m, root / "serial2", _OneCore()), _hash(root / "serial2"))
        load1 = os.getloadavg()
        disk = _disk(root / "serial", n)
    return (
        f"## scale-out (kse index in shards: serial vs Ray)\n\n{n} rendered 960x600 references "
        f"(rendered in {t_render:.0f} s), SIFT 2000 keypoints, PNG labels, VLAD 64 x PCA, "
        f"IVF; shards of {SHARD if n > 50 else 6}; {cores} cores; load average "
        f"{load0[0]:.1f} before, {load1[0]:.1f} after (1 min)\n\n"
        f"{_rows(n, runs, startup)}\n\n{disk}\n"
    )
