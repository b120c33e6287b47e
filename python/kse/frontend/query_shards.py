# SPDX-License-Identifier: Apache-2.0
"""The query images of ``kse match`` in shards (``kse match --engine serial|ray``;
docs/scale-out.md), the counterpart of kse.frontend.shards for the queries.

A shard is a run of ``shard_size`` consecutive query images of one traversal. ``match_shard`` is
a plain function of a shard and the run's settings (no engine in it): it localises the shard's
images against the index (kse.frontend.pipeline.localize_images) and writes their results and
the keypoints detected per image to ``shards/<traversal>/queries_<first>.npz`` atomically, then
the shard's manifest (kse.frontend.shards). Its key hashes the settings, the index's files
(``os.stat``), the image root, every image's (and label map's) size and modification time and
the shard's rows of user global descriptors, so a rerun runs no task and a killed run resumes
from its finished shards. The driver concatenates the shards in order: the results are those of
one ``localize_images`` call over the traversal, whatever the engine, its workers or the shard
size (each query's result depends on that query alone).
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kse.frontend.ann import ANN_FILE
from kse.frontend.index import ReferenceIndex, savez_stable
from kse.frontend.manifest import ManifestTraversal
from kse.frontend.pipeline import PER_MATCH_FIELDS, PER_QUERY_FIELDS, QueryResults, localize_images
from kse.frontend.semantics import LabelSource, NoLabels
from kse.frontend.shards import (
    SHARD_DIR,
    SHARD_VERSION,
    Engine,
    SerialEngine,
    ShardError,
    ShardTask,
    digest,
    finish_shard,
    input_record,
    shard_done,
)
from kse.frontend.verify import FixRule, VerifyConfig

__all__ = [
    "DEFAULT_QUERY_SHARD_SIZE",
    "DriveTask",
    "QUERY_KIND",
    "QueryJob",
    "QueryShardTask",
    "finish_shard",
    "index_identity",
    "match_shard",
    "match_sharded",
    "query_tasks",
]

QUERY_KIND = "queries"
DEFAULT_QUERY_SHARD_SIZE = 64
INDEX_FILES = ("index.json", "refs.npz", "global.npy", "vlad.npz", "features.h5", ANN_FILE)


@dataclass(frozen=True)
class QueryShardTask(ShardTask):
    """A ShardTask of one query traversal (``traversal``: its name; image numbers count within
    it)."""

    traversal: str = ""

    def describe(self) -> str:
        last = self.first + len(self.paths) - 1
        return f"shard {self.traversal}/{self.name} (images {self.first}..{last})"


@dataclass(frozen=True)
class DriveTask(ShardTask):
    """One drive of ``kse localize --engine`` (one task per drive; ``drive``: its name,
    ``paths``: its images, ``file``: the listing of its outputs)."""

    drive: str = ""

    def describe(self) -> str:
        return f"drive {self.drive} (images 0..{len(self.paths) - 1})"


def index_identity(root: str | os.PathLike[str]) -> list[list[Any]]:
    """[name, size, mtime_ns] of the index folder's files: what a query shard's key holds of the
    index (a rebuilt index is another input)."""
    out = []
    for name in INDEX_FILES:
        f = Path(root) / name
        if f.is_file():
            st = f.stat()
            out.append([name, st.st_size, st.st_mtime_ns])
    return out


@dataclass(frozen=True)
class QueryJob:
    """What every query shard of a run needs (picklable): the index folder and its search
    backend, the image root, the matcher, the label source, the settings of localize_images,
    threads per shard, and the user's global descriptors per traversal (or None)."""

    index: str
    backend: str
    root: str
    matcher: Any
    labels: Any
    top_n: int
    verify: VerifyConfig
    min_inliers: int
    jobs: int = 1
    global_descriptors: dict[str, np.ndarray] | None = None
    fix_rule: FixRule = field(default_factory=FixRule)


_INDEXES: dict[str, ReferenceIndex] = {}


def _cached_index(job: QueryJob) -> ReferenceIndex:
    """One loaded index per folder, backend and file state in this process (a worker runs many
    shards)."""
    key = digest([str(Path(job.index).resolve()), job.backend, index_identity(job.index)])
    if key not in _INDEXES:
        _INDEXES[key] = ReferenceIndex.load(job.index, backend=job.backend)
    return _INDEXES[key]


def match_shard(task: QueryShardTask, job: QueryJob) -> dict[str, Any]:
    """Localise the shard's query images into its .npz (their QueryResults and ``keypoints``,
    the keypoints detected per image); returns its manifest. A failing image raises ShardError
    naming the shard and the image."""
    index = _cached_index(job)
    g = None
    if job.global_descriptors is not None:
        g = job.global_descriptors[task.traversal][task.first : task.first + len(task.paths)]
    keypoints: list[int] = []

    def on_query(rel: str, fq: Any, row: int, m: Any) -> None:
        keypoints.append(len(fq))

    def on_error(rel: str, exc: Exception) -> Exception:
        return ShardError(f"{task.describe()}: image {rel}: {exc}")

    res = localize_images(
        index, task.paths, Path(job.root), matcher=job.matcher, labels=job.labels,
        top_n=job.top_n, global_descriptors=g, progress=False, on_query=on_query,
        verify=job.verify, min_inliers=job.min_inliers, jobs=job.jobs, on_error=on_error,
        fix_rule=job.fix_rule,
    )  # fmt: skip
    arrays = {k: getattr(res, k) for k in (*PER_QUERY_FIELDS, "offsets", *PER_MATCH_FIELDS)}
    from kse.io.atomic import atomic_write

    with atomic_write(Path(task.file), "wb") as fh:
        savez_stable(fh, **arrays, keypoints=np.asarray(keypoints, np.int64))
    return finish_shard(task)


def read_query_shard(task: ShardTask) -> tuple[QueryResults, list[int]]:
    """A finished query shard: its results and the keypoints detected per image."""
    with np.load(task.file, allow_pickle=False) as z:
        kp = [int(v) for v in z["keypoints"]]
    return QueryResults.load(Path(task.file)), kp


def _rows_sha(g: np.ndarray | None) -> str | None:
    if g is None:
        return None
    a = np.ascontiguousarray(g, np.float32)
    return hashlib.sha256(a.tobytes() + str(a.shape).encode()).hexdigest()


def query_tasks(
    out_dir: Path, q: ManifestTraversal, size: int, settings: dict[str, Any],
    records: list[list[Any]], g: np.ndarray | None,
) -> list[QueryShardTask]:  # fmt: skip
    """The shards of query traversal q: images [a, a + size) each, under
    ``out_dir/shards/<traversal>``; ``records``: input_record of each image."""
    folder = out_dir / SHARD_DIR / q.name
    tasks = []
    for a in range(0, len(q.paths), size):
        b = min(len(q.paths), a + size)
        rows = None if g is None else g[a:b]
        key = digest(
            {"step": QUERY_KIND, "v": SHARD_VERSION, **settings, "inputs": records[a:b],
             "global": _rows_sha(rows)}
        )  # fmt: skip
        file = str(folder / f"{QUERY_KIND}_{a:09d}.npz")
        tasks.append(QueryShardTask(QUERY_KIND, a, tuple(q.paths[a:b]), key, file, q.name))
    return tasks


def _prune(folder: Path, tasks: Sequence[ShardTask]) -> None:
    """Remove what this run does not use from a traversal's shard folder (another layout, a
    killed task's temporary file)."""
    keep = {Path(t.file).name for t in tasks}
    keep |= {Path(t.file).with_suffix(".json").name for t in tasks}
    for f in folder.iterdir():
        if f.is_file() and f.name not in keep:
            f.unlink()


def match_sharded(
    index: ReferenceIndex,
    traversals: Sequence[ManifestTraversal],
    root: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    engine: Engine | None = None,
    shard_size: int = DEFAULT_QUERY_SHARD_SIZE,
    *,
    matcher: Any = None,
    labels: LabelSource | None = None,
    top_n: int = 10,
    verify: VerifyConfig | None = None,
    min_inliers: int | None = None,
    global_descriptors: dict[str, np.ndarray] | None = None,
    backend: str = "auto",
    jobs: int | None = None,
    restart: bool = False,
    fix_rule: FixRule | None = None,
) -> dict[str, tuple[QueryResults, list[int]]]:
    """Per query traversal (by name): the results of localize_images over its images (and the
    keypoints detected per image), computed in shards of ``shard_size`` images by ``engine``
    (default: serial, in this process) and kept under ``out_dir/shards/<traversal>`` (module
    doc). ``restart``: ignore finished shards. The other settings: as localize_images."""
    from kse.frontend.matching import MnnRatioMatcher
    from kse.frontend.parallel import check_jobs
    from kse.frontend.pipeline import DEFAULT_MIN_INLIERS

    if int(shard_size) < 1:
        raise ValueError(f"shard_size: must be >= 1, got {shard_size}")
    verify = verify if verify is not None else VerifyConfig()
    if min_inliers is None:
        min_inliers = DEFAULT_MIN_INLIERS if verify.enabled else 0
    if int(min_inliers) < 0:
        raise ValueError(f"min_inliers: must be >= 0, got {min_inliers}")
    if int(top_n) < 1:
        raise ValueError(f"top_n: must be >= 1, got {top_n}")
    engine = engine or SerialEngine()
    fix_rule = fix_rule or FixRule()
    matcher = matcher or MnnRatioMatcher()
    labels = labels or NoLabels()
    out = Path(out_dir)
    settings = {
        "index": index_identity(index.root), "backend": backend,
        "search": type(index.global_index).__name__, "extractor": index.meta["extractor"],
        "matcher": matcher.config(), "labels": labels.name, "top_n": int(top_n),
        "verify": verify.config(), "min_inliers": int(min_inliers), "root": str(root),
        "fix_rule": fix_rule.config(),
    }  # fmt: skip
    tasks: dict[str, list[QueryShardTask]] = {}
    for q in traversals:
        g = None if global_descriptors is None else global_descriptors[q.name]
        records = [input_record(Path(root), p, labels) for p in q.paths]
        tasks[q.name] = query_tasks(out, q, int(shard_size), settings, records, g)
        folder = out / SHARD_DIR / q.name
        if restart and folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True, exist_ok=True)
        _prune(folder, tasks[q.name])
    job = QueryJob(
        str(index.root), backend, str(root), matcher, labels, int(top_n), verify,
        int(min_inliers), engine.threads_per_task or check_jobs(jobs), global_descriptors,
        fix_rule,
    )  # fmt: skip
    todo = [t for ts in tasks.values() for t in ts if not shard_done(t)]
    if todo:
        engine.run(match_shard, todo, job, "match: queries")  # type: ignore[arg-type]
    out_res = {}
    for name, ts in tasks.items():
        if not ts:
            raise ValueError(f"query traversal {name}: no query images")
        parts = [read_query_shard(t) for t in ts]
        keypoints = [k for _, kp in parts for k in kp]
        out_res[name] = (QueryResults.concat([res for res, _ in parts]), keypoints)
    return out_res
