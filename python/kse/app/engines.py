# SPDX-License-Identifier: Apache-2.0
"""Engines that run the front end's shard functions (kse.frontend.shards, the query shards of
kse.frontend.query_shards, kse localize's drives) past one process: ``RayEngine`` on a Ray
cluster (``kse index|match|localize --engine ray [--address ADDR]``, the optional package ray:
``pip install 'kse[ray]'``; docs/scale-out.md).

The shard functions are plain functions of a task and a shared value; this module only ships
them. Ray retries a task whose worker died (``max_retries``) and never one that raised
(``retry_exceptions=False``: an error in an image is the image's, not the machine's). Before
any shard runs, a tiny task checks that the workers import the driver's kse version and its
compiled core; every task checks it again. Inside a task OpenCV, BLAS / OpenMP and torch (where
loaded) run one thread each, so N tasks on N cores do not oversubscribe them. At most
``max_in_flight`` tasks are submitted at once (``ray.wait``), so the driver's memory stays flat
however many shards there are; the bar shows shards done / total, images/s and an ETA.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from kse.frontend.shards import ShardError, ShardProgress, ShardTask

__all__ = ["ENGINES", "RayEngine", "WorkerEnvironmentError", "make_engine", "worker_check"]

ENGINES = ("serial", "ray")
RAY_HINT = "pip install 'kse[ray]'"


class WorkerEnvironmentError(RuntimeError):
    """A worker cannot run kse as the driver does (no kse._core, another kse version)."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError(
            f"--engine ray needs the optional package ray: {RAY_HINT} (or pip install 'ray>=2.9')"
        ) from None
    return ray


def _make_probe() -> Callable[[], dict[str, Any]]:
    """A probe pickled by value (a local function), so it runs where kse does not import."""

    def probe() -> dict[str, Any]:
        import os as _os
        import socket
        import sys as _sys

        rec: dict[str, Any] = {"host": socket.gethostname(), "pid": _os.getpid()}
        rec["python"] = _sys.executable
        try:
            import kse
            import kse._core as core

            rec["version"] = kse.__version__
            rec["core"] = str(getattr(core, "__file__", "?"))
        except Exception as exc:  # any failure to import is the answer
            rec["error"] = f"{type(exc).__name__}: {exc}"
        return rec

    return probe


def worker_check(rec: dict[str, Any], version: str) -> None:
    """Raise WorkerEnvironmentError unless a probe's record shows kse ``version`` with its
    core."""
    where = f"ray worker {rec.get('host', '?')} pid {rec.get('pid', '?')} ({rec.get('python')})"
    if "error" in rec:
        raise WorkerEnvironmentError(
            f"{where}: cannot import kse and its compiled core kse._core: {rec['error']} "
            "(install the same kse on every node, or give the workers its PYTHONPATH)"
        )
    if rec.get("version") != version:
        raise WorkerEnvironmentError(
            f"{where}: kse {rec.get('version')} (from {rec.get('core')}), the driver has kse "
            f"{version}: install the same kse version on every node"
        )


def one_thread() -> dict[str, int]:
    """OpenCV, BLAS / OpenMP and (where loaded) torch at one thread in this process; returns
    the thread counts now in force (for the oversubscription check)."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    got = {"cv2": int(cv2.getNumThreads())}
    for pool in threadpool_info():
        key = str(pool.get("user_api"))
        got[key] = max(got.get(key, 0), int(pool.get("num_threads", 0)))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
        got["torch"] = int(torch.get_num_threads())
    return got


def _task(fn: Any, task: ShardTask, shared: Any, version: str) -> dict[str, Any]:
    """What a Ray worker runs: the environment check, one thread per library, the shard."""
    import kse

    if kse.__version__ != version:
        raise WorkerEnvironmentError(
            f"ray worker pid {os.getpid()}: kse {kse.__version__}, the driver has kse {version}"
        )
    threads = one_thread()
    wall, cpu = time.perf_counter(), time.process_time()
    out = dict(fn(task, shared))
    out["threads"] = threads  # and the task's process CPU time over its wall time: about 1
    out["seconds"] = {"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu}
    return out


def make_engine(name: str, address: str | None = None, progress: bool = True) -> Any:
    """``serial`` (kse.frontend.shards.SerialEngine) or ``ray`` (RayEngine at ``address``)."""
    from kse.frontend.shards import SerialEngine

    if name == "serial":
        if address is not None:
            raise ValueError("address: only for --engine ray")
        return SerialEngine(progress=progress)
    if name == "ray":
        return RayEngine(address=address, progress=progress)
    raise ValueError(f"engine: must be one of {', '.join(ENGINES)}, got {name!r}")


class RayEngine:
    """The shard functions as Ray tasks (module doc). ``address``: a running cluster (``auto``,
    ``ray://HOST:10001``, ``HOST:6379``; default ``RAY_ADDRESS``, else a local one on this
    machine, its workers at niceness 0); an already initialised Ray is used as it is.
    ``max_in_flight``: tasks submitted
    at once (default twice the cluster's CPUs; 1 runs one shard at a time). ``max_retries``:
    reruns of a task whose worker died."""

    name = "ray"
    threads_per_task: int | None = 1

    def __init__(
        self,
        address: str | None = None,
        max_in_flight: int | None = None,
        max_retries: int = 3,
        progress: bool = True,
        runtime_env: dict[str, Any] | None = None,
        kse_version: str | None = None,
    ) -> None:
        import kse

        if max_in_flight is not None and int(max_in_flight) < 1:
            raise ValueError(f"max_in_flight: must be >= 1, got {max_in_flight}")
        if int(max_retries) < 0:
            raise ValueError(f"max_retries: must be >= 0, got {max_retries}")
        self.ray = ray = _import_ray()
        self.owned = not ray.is_initialized()
        if self.owned:
            local = address is None and not os.environ.get("RAY_ADDRESS")
            # a local Ray's workers at the driver's priority (Ray's default niceness is 15,
            # which on a shared machine halves their share against the serial engine's)
            kw: dict[str, Any] = {}
            if local:
                kw = {"include_dashboard": False, "_system_config": {"worker_niceness": 0}}
            ray.init(address=address, log_to_driver=True, **kw)
        self.version = kse_version or kse.__version__
        self.max_retries = int(max_retries)
        self.progress = progress
        self.runtime_env = runtime_env
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.max_in_flight = int(max_in_flight or max(1, 2 * cpus))
        self.executed: dict[str, int] = {}
        self.threads: list[dict[str, int]] = []  # per task, as the worker reported
        self.seconds: list[dict[str, float]] = []  # per task: wall and process CPU time
        self._remote = ray.remote(_task)
        self.check_workers()

    def _options(self, **kw: Any) -> dict[str, Any]:
        return {**kw, **({"runtime_env": self.runtime_env} if self.runtime_env else {})}

    def check_workers(self) -> list[dict[str, Any]]:
        """Run the probe once on every alive node; raise WorkerEnvironmentError on the first
        worker that cannot import this kse. Returns the probes' records."""
        ray = self.ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = ray.remote(_make_probe())
        refs = [
            probe.options(
                **self._options(
                    num_cpus=0,
                    max_retries=0,
                    scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False),
                )
            ).remote()
            for n in ray.nodes()
            if n.get("Alive")
        ]
        recs = [ray.get(r) for r in refs]
        for rec in recs:
            worker_check(rec, self.version)
        return recs

    def run(
        self, fn: Callable[[ShardTask, Any], dict[str, Any]], tasks: Sequence[ShardTask],
        shared: Any, desc: str,
    ) -> list[dict[str, Any]]:  # fmt: skip
        """fn(task, shared) for every task on the cluster; results in task order."""
        ray = self.ray
        shared_ref = ray.put(shared)  # one copy in the object store, read zero-copy per node
        remote = self._remote.options(
            **self._options(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)
        )
        bar = ShardProgress(tasks, desc, self.progress)
        results: list[dict[str, Any]] = [{} for _ in tasks]
        queue = list(range(len(tasks)))[::-1]
        pending: dict[Any, int] = {}
        try:
            while queue or pending:
                while queue and len(pending) < self.max_in_flight:
                    k = queue.pop()
                    pending[remote.remote(fn, tasks[k], shared_ref, self.version)] = k
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    k = pending.pop(ref)
                    results[k] = self._get(ref, tasks[k])
                    self.threads.append(results[k].get("threads", {}))
                    self.seconds.append(results[k].get("seconds", {}))
                    self.executed[tasks[k].kind] = self.executed.get(tasks[k].kind, 0) + 1
                    bar.finished(tasks[k])
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            bar.close()
        return results

    def _get(self, ref: Any, task: ShardTask) -> dict[str, Any]:
        """The task's result; its own error (ShardError, WorkerEnvironmentError) raised as
        itself, a worker that died more than max_retries times as a RuntimeError naming the
        shard."""
        ray = self.ray
        try:
            return dict(ray.get(ref))
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, ShardError | WorkerEnvironmentError):
                raise type(cause)(str(cause)) from None
            raise
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as exc:
            raise RuntimeError(
                f"{task.describe()}: its worker died {self.max_retries + 1} times: {exc}"
            ) from exc

    def close(self) -> None:
        """Shut down the Ray this engine started (not one it joined)."""
        if self.owned and self.ray.is_initialized():
            self.ray.shutdown()
            self.owned = False
