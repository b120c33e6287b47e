# SPDX-License-Identifier: Apache-2.0
"""Where the experiment's tasks run (``kse experiment --engine serial|ray [--address ADDR]``).

A task is a plain function ``fn(job, shared)`` of kse.experiment.tasks (KSE-Net's training of
one K and seed, a Table I row); an engine maps it over jobs and hands each result to
``on_result(index, result)`` as it comes, so the driver checkpoints it at once. ``SerialMap``
calls the functions in this process, in job order; ``RayMap`` runs them as Ray tasks of one CPU
each (ray is imported only here, and only when asked for). Both run the same functions with
the same inputs: the results do not depend on the engine or the number of workers
(kse.experiment.tasks.task_numerics pins each task's CPU kernels and torch threads to the
driver's).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["ENGINES", "RAY_HINT", "RayMap", "SerialMap", "import_ray", "make_map"]

ENGINES = ("serial", "ray")
RAY_HINT = "pip install 'kse[ray]'"

Task = Callable[[Any, Any], Any]
OnResult = Callable[[int, Any], None]


def import_ray() -> Any:
    """The ray module, or an ImportError that names the extra to install."""
    try:
        import ray
    except ImportError:
        raise ImportError(f"--engine ray needs the optional package ray: {RAY_HINT}") from None
    return ray


class SerialMap:
    """fn(job, shared) for every job in this process, in job order."""

    name = "serial"

    def map(
        self, fn: Task, jobs: Sequence[Any], shared: Any, on_result: OnResult | None = None
    ) -> list[Any]:
        out = []
        for i, job in enumerate(jobs):
            res = fn(job, shared)
            if on_result is not None:
                on_result(i, res)
            out.append(res)
        return out

    def close(self) -> None:
        pass


def _ray_task(fn: Task, job: Any, shared: Any, version: str) -> Any:
    """What a Ray worker runs: the kse version check, then the task."""
    import kse

    if kse.__version__ != version:
        raise RuntimeError(
            f"ray worker pid {os.getpid()}: kse {kse.__version__}, the driver has kse {version}: "
            "install the same kse version on every node"
        )
    return fn(job, shared)


class RayMap:
    """The tasks on a Ray cluster: ``address`` (``auto``, ``HOST:6379``, ``ray://HOST:10001``;
    default RAY_ADDRESS, else a local cluster of this machine's cores); a Ray already
    initialised in this process is used as it is. One CPU per task; a task whose worker died is
    retried (``max_retries``), one that raised is not. The shared value goes to the object store
    once. The experiment's folder and dataset must be on a filesystem that every node sees at
    the same path (the tasks write the checkpoints there)."""

    name = "ray"

    def __init__(self, address: str | None = None, max_retries: int = 2) -> None:
        import kse

        self.ray = ray = import_ray()
        self.owned = not ray.is_initialized()
        if self.owned:
            kw: dict[str, Any] = {}
            if address is None and not os.environ.get("RAY_ADDRESS"):
                kw = {"include_dashboard": False}
            ray.init(address=address, **kw)
        self.version = kse.__version__
        self.remote = ray.remote(_ray_task).options(
            num_cpus=1, max_retries=int(max_retries), retry_exceptions=False
        )

    def map(
        self, fn: Task, jobs: Sequence[Any], shared: Any, on_result: OnResult | None = None
    ) -> list[Any]:
        ray = self.ray
        if not jobs:
            return []
        ref = ray.put(shared)
        pending = {self.remote.remote(fn, job, ref, self.version): i for i, job in enumerate(jobs)}
        out: list[Any] = [None] * len(jobs)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for r in ready:
                    i = pending.pop(r)
                    out[i] = ray.get(r)
                    if on_result is not None:
                        on_result(i, out[i])
        finally:
            for r in pending:
                ray.cancel(r, force=True)
        return out

    def close(self) -> None:
        """Shut down the Ray this map started (not one it joined)."""
        if self.owned and self.ray.is_initialized():
            self.ray.shutdown()
            self.owned = False


def make_map(engine: str = "serial", address: str | None = None) -> SerialMap | RayMap:
    """The engine by name: ``serial`` or ``ray`` (at ``address``)."""
    if engine == "serial":
        if address is not None:
            raise ValueError("--address: only with --engine ray")
        return SerialMap()
    if engine == "ray":
        return RayMap(address)
    raise ValueError(f"engine: must be one of {', '.join(ENGINES)}, got {engine!r}")
