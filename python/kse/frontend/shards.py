# SPDX-License-Identifier: Apache-2.0
"""The reference index built in shards (``kse index --engine serial|ray``; docs/scale-out.md).

A shard is a run of ``shard_size`` consecutive reference images. Each step of the build is a
plain function from a shard to a shard file, with no engine in it, so the serial engine (this
module) and a cluster (``kse.app.engines``) run the same code:

1. ``extract_shard``: local features and classes -> ``shards/features_<first>.h5`` (hloc layout;
   descriptors float32, or float16 with ``descriptors="float16"``, a setting in the key);
2. the VLAD codebook and PCA, fitted once on the driver (``fit_vlad``) on a sample that depends
   only on the image numbers and the seed, never on the shard layout or the engine;
3. ``global_shard``: the VLAD of each image -> ``shards/global_<first>.npy``;
4. ``ivf_shard`` (``--backend faiss-ivf``): the IVF index, trained once on the driver, filled
   with one shard's descriptors under their global ids -> ``shards/ivf_<first>.faiss``; the
   driver merges them in shard order (faiss ``IndexIVF.merge_from``), which gives the bytes of
   ``kse.frontend.ann.build_ivf``.

Every shard file is written atomically, then its manifest ``<shard>.json`` (also atomically):
the shard's key, a hash of the step's settings and of its inputs, and the file's size and
SHA-256. A shard counts as done when its manifest holds the key the driver expects and its file
has the recorded size, so a rerun executes no task, a killed run resumes from its finished
shards, and a changed setting or input re-runs exactly the shards whose key it changes. Inputs
are identified by the image's (and label map's) file name, size and modification time in
nanoseconds (``os.stat``), not by a hash of their content.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import h5py
import numpy as np
from tqdm import tqdm

from kse.frontend.ann import ANN_FILE, IvfConfig, build_ivf, import_faiss, train_ivf_index
from kse.frontend.features import Extractor, Features, make_extractor
from kse.frontend.hloc import read_global_descriptors
from kse.frontend.index import (
    ReferenceIndex,
    check_descriptors,
    extract_image,
    merge_chunks,
    write_feature_file,
    write_index_files,
)
from kse.frontend.manifest import Manifest, ManifestTraversal
from kse.frontend.parallel import ThreadExtractors, check_jobs, ordered_map
from kse.frontend.retrieval import Vlad, VladConfig, unit_grid
from kse.frontend.semantics import LabelSource, NoLabels
from kse.io.atomic import atomic_write, write_json_atomic

__all__ = [
    "SHARD_DIR",
    "Engine",
    "FeatureJob",
    "SerialEngine",
    "ShardError",
    "ShardTask",
    "build_index_sharded",
    "extract_shard",
    "fit_vlad",
    "global_shard",
    "ivf_shard",
    "finish_shard",
    "shard_done",
]

SHARD_DIR = "shards"
SHARD_FORMAT = "kse-shard"
SHARD_VERSION = 1
DEFAULT_SHARD_SIZE = 256


class ShardError(ValueError):
    """A shard failed on an input: the message names the shard and the image."""


def digest(obj: Any) -> str:
    """SHA-256 (hex) of the canonical JSON of obj."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class ShardTask:
    """One shard of one step: ``kind`` (features, global, ivf), its first image number, its
    image paths, the key its manifest must hold and the shard file to write."""

    kind: str
    first: int
    paths: tuple[str, ...]
    key: str
    file: str

    @property
    def name(self) -> str:
        return Path(self.file).stem

    def describe(self) -> str:
        last = self.first + len(self.paths) - 1
        return f"shard {self.name} (images {self.first}..{last})"


def shard_done(task: ShardTask) -> bool:
    """Whether the shard's file and manifest are there and hold the expected key."""
    f = Path(task.file)
    mf = f.with_suffix(".json")
    if not (f.is_file() and mf.is_file()):
        return False
    try:
        m = json.loads(mf.read_text())
    except (OSError, ValueError):
        return False
    return bool(m.get("key") == task.key and m.get("bytes") == f.stat().st_size)


def finish_shard(task: ShardTask, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write the manifest of a shard whose file is written; returns it."""
    f = Path(task.file)
    m = {
        "format": SHARD_FORMAT,
        "version": SHARD_VERSION,
        "kind": task.kind,
        "first": task.first,
        "count": len(task.paths),
        "key": task.key,
        "bytes": f.stat().st_size,
        "sha256": _sha256(f),
        **(extra or {}),
    }
    write_json_atomic(f.with_suffix(".json"), m)
    return m


# -- step 1: local features ---------------------------------------------------------------------


@dataclass(frozen=True)
class FeatureJob:
    """What every feature shard needs (picklable): the image root, the extractor (its config;
    an extractor that is not built in travels as the object), the label source, threads per
    shard, the descriptors' storage (float32 or float16)."""

    root: str
    extractor_config: dict[str, Any]
    labels: Any = field(default_factory=NoLabels)
    custom: Any = None
    jobs: int = 1
    descriptors: str = "float32"

    def make(self) -> Extractor:
        return self.custom if self.custom is not None else _cached_extractor(self.extractor_config)


_EXTRACTORS: dict[str, Extractor] = {}


def _cached_extractor(config: dict[str, Any]) -> Extractor:
    """One extractor per config and process (a worker runs many shards)."""
    key = digest(config)
    if key not in _EXTRACTORS:
        _EXTRACTORS[key] = make_extractor(config)
    return _EXTRACTORS[key]


def input_record(root: Path, rel: str, labels: LabelSource) -> list[Any]:
    """[path, size, mtime_ns] of an image (and of its label map for PNG labels)."""
    rec: list[Any] = [rel]
    files = [root / rel]
    path_for = getattr(labels, "path_for", None)
    if callable(path_for):
        files.append(Path(path_for(rel)))
    for f in files:
        try:
            st = f.stat()
            rec += [st.st_size, st.st_mtime_ns]
        except OSError:
            rec += [None, None]  # a missing file: the shard names it when it runs
    return rec


def extract_shard(task: ShardTask, job: FeatureJob) -> dict[str, Any]:
    """Extract the shard's images into its hloc features file; returns its manifest. A failing
    image raises ShardError naming the shard and the image."""
    root = Path(job.root)
    ex = job.make()
    one_ex = ThreadExtractors(ex) if job.jobs > 1 else None

    def one(rel: str) -> Features:
        try:
            e = one_ex.get() if one_ex is not None else ex
            return extract_image(root / rel, rel, e, job.labels)[0]
        except Exception as exc:
            raise ShardError(f"{task.describe()}: image {rel}: {exc}") from exc

    with ordered_map(check_jobs(job.jobs)) as pmap:
        feats = dict(zip(task.paths, pmap(one, task.paths), strict=True))
    with atomic_write(Path(task.file), "path") as tmp:
        tmp.unlink()
        write_feature_file(tmp, feats, job.descriptors)
    return finish_shard(task)


def _shard_features(file: str, paths: Sequence[str]) -> Iterator[tuple[str, np.ndarray]]:
    with h5py.File(file, "r") as f:
        for p in paths:
            yield p, np.asarray(f[p]["descriptors"][()], np.float32).T


def _shard_sizes(file: str, paths: Sequence[str]) -> np.ndarray:
    with h5py.File(file, "r") as f:
        return np.array(
            [np.asarray(f[p]["image_size"][()]).reshape(-1)[:2] for p in paths], np.int32
        ).reshape(-1, 2)


# -- step 2: the VLAD codebook and PCA, once -----------------------------------------------------


def codebook_sample(n: int, config: VladConfig) -> tuple[np.ndarray, int]:
    """The images the codebook and PCA are fitted on (sorted numbers: all, or a seeded choice of
    ``max_pca_images``) and the descriptors taken from each for k-means."""
    pick = np.arange(n)
    if n > config.max_pca_images:
        rng = np.random.default_rng(config.seed)
        pick = np.sort(rng.choice(n, config.max_pca_images, replace=False))
    per = max(1, -(-config.max_train_descriptors // len(pick)))
    return pick, per


def _subsample(d: np.ndarray, i: int, per: int, seed: int) -> np.ndarray:
    """Image i's k-means sample: a choice seeded by (seed, i) alone."""
    if len(d) <= per:
        return d
    return d[np.random.default_rng([seed, i]).choice(len(d), per, replace=False)]


def fit_vlad(
    each: Callable[[np.ndarray], Iterator[tuple[int, np.ndarray]]], n: int, config: VladConfig
) -> Vlad:
    """The VLAD codebook (and PCA) of n images; ``each(numbers)`` gives (number, descriptors)
    of the given images in order."""
    pick, per = codebook_sample(n, config)
    sample = [_subsample(d, i, per, config.seed) for i, d in each(pick)]
    vlad = Vlad(Vlad.fit_codebook(sample, config), config=config)
    del sample
    if config.pca_dim is not None and config.pca_dim < vlad.centers.size:
        vlad.fit_pca(np.stack([vlad.encode_raw(d) for _, d in each(pick)]))
    return vlad


# -- step 3: global descriptors; step 4: IVF shards -----------------------------------------------


def global_shard(task: ShardTask, vlad: tuple[dict[str, np.ndarray], dict[str, Any]]) -> dict:
    """The VLADs of a shard's images, (n, D) float32 -> its .npy; returns its manifest."""
    enc = Vlad.from_arrays(*vlad)
    src = str(Path(task.file).with_name(task.name.replace("global_", "features_") + ".h5"))
    rows = [enc.encode(d) for _, d in _shard_features(src, task.paths)]
    with atomic_write(Path(task.file), "wb") as fh:
        np.save(fh, np.stack(rows).astype(np.float32))
    return finish_shard(task)


def ivf_shard(task: ShardTask, trained: np.ndarray) -> dict[str, Any]:
    """The trained (empty) IVF index filled with a shard's descriptors under their global ids
    (first, first + 1, ...) -> its .faiss file; returns its manifest."""
    faiss = import_faiss()
    index = faiss.deserialize_index(np.asarray(trained, np.uint8))
    src = Path(task.file).with_name(task.name.replace("ivf_", "global_") + ".npy")
    g = np.ascontiguousarray(np.load(src), np.float32)
    index.add_with_ids(g, np.arange(task.first, task.first + len(g), dtype=np.int64))
    with atomic_write(Path(task.file), "path") as tmp:
        faiss.write_index(index, str(tmp))
    return finish_shard(task)


# -- engines -----------------------------------------------------------------------------------


class Engine(Protocol):
    """Runs shard functions: ``run(fn, tasks, shared, desc)`` calls ``fn(task, shared)`` for every
    task (in any order, anywhere) and returns their results in task order. ``threads_per_task``:
    threads a feature shard may use (None: the caller's ``jobs``). ``executed`` counts the tasks
    it ran, per kind."""

    threads_per_task: int | None
    executed: dict[str, int]

    def run(
        self, fn: Callable[[ShardTask, Any], dict[str, Any]], tasks: Sequence[ShardTask],
        shared: Any, desc: str,
    ) -> list[dict[str, Any]]: ...  # fmt: skip


class ShardProgress:
    """The driver's bar: images done with images/s and ETA, shards done/total as postfix;
    updated as shards finish, in whatever order."""

    def __init__(self, tasks: Sequence[ShardTask], desc: str, enabled: bool) -> None:
        self.total = len(tasks)
        self.done = 0
        self.bar = tqdm(
            total=sum(len(t.paths) for t in tasks), desc=desc, unit="img", disable=not enabled
        )
        self.bar.set_postfix_str(f"shards 0/{self.total}")

    def finished(self, task: ShardTask) -> None:
        self.done += 1
        self.bar.update(len(task.paths))
        self.bar.set_postfix_str(f"shards {self.done}/{self.total}")

    def close(self) -> None:
        self.bar.close()


class SerialEngine:
    """The shard functions one after the other in this process."""

    name = "serial"
    threads_per_task: int | None = None

    def __init__(self, progress: bool = True) -> None:
        self.progress = progress
        self.executed: dict[str, int] = {}

    def run(
        self, fn: Callable[[ShardTask, Any], dict[str, Any]], tasks: Sequence[ShardTask],
        shared: Any, desc: str,
    ) -> list[dict[str, Any]]:  # fmt: skip
        bar = ShardProgress(tasks, desc, self.progress)
        out = []
        try:
            for t in tasks:
                out.append(fn(t, shared))
                self.executed[t.kind] = self.executed.get(t.kind, 0) + 1
                bar.finished(t)
        finally:
            bar.close()
        return out


def run_missing(
    engine: Engine, fn: Callable[[ShardTask, Any], dict[str, Any]], tasks: list[ShardTask],
    shared: Any, desc: str,
) -> int:  # fmt: skip
    """Run the tasks whose shard is not done; returns how many ran."""
    todo = [t for t in tasks if not shard_done(t)]
    if todo:
        engine.run(fn, todo, shared, desc)
    return len(todo)


# -- the driver ---------------------------------------------------------------------------------


def _tasks(
    kind: str, shard_dir: Path, paths: list[str], size: int, keys: Callable[[int, int], str],
    suffix: str,
) -> list[ShardTask]:  # fmt: skip
    """The shards of one step: images [a, a + size) each, keyed by keys(a, b)."""
    return [
        ShardTask(
            kind,
            a,
            tuple(paths[a : a + size]),
            keys(a, min(len(paths), a + size)),
            str(shard_dir / f"{kind}_{a:09d}{suffix}"),
        )
        for a in range(0, len(paths), size)
    ]


def _feature_tasks(
    shard_dir: Path, manifest: Manifest, paths: list[str], size: int, extractor: Extractor,
    labels: LabelSource, descriptors: str = "float32",
) -> list[ShardTask]:  # fmt: skip
    settings = {"extractor": extractor.config(), "labels": labels.name, "root": str(manifest.root)}
    if descriptors != "float32":  # float32 keys stay those of the shards written before
        settings["descriptors"] = descriptors
    records = [input_record(Path(manifest.root), p, labels) for p in paths]

    def key(a: int, b: int) -> str:
        return digest({"step": "features", "v": SHARD_VERSION, **settings, "inputs": records[a:b]})

    return _tasks("features", shard_dir, paths, size, key, ".h5")


def _descriptors_of(
    feature_tasks: list[ShardTask], size: int
) -> Callable[[np.ndarray], Iterator[tuple[int, np.ndarray]]]:
    """each(numbers): (number, descriptors) of those images, read from their shard files."""

    def each(numbers: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        by_shard: dict[int, list[int]] = {}
        for i in sorted(int(i) for i in numbers):
            by_shard.setdefault(i // size, []).append(i)
        for k, mine in by_shard.items():
            t = feature_tasks[k]
            rel = [t.paths[i - t.first] for i in mine]
            for i, (_, d) in zip(mine, _shard_features(t.file, rel), strict=True):
                yield i, d

    return each


def _vlad_step(
    engine: Engine, feature_tasks: list[ShardTask], n: int, size: int, config: VladConfig,
) -> tuple[Vlad, np.ndarray, list[ShardTask]]:  # fmt: skip
    """Fit the VLAD once, then the global-descriptor shards; returns (vlad, g, their tasks)."""
    vlad = fit_vlad(_descriptors_of(feature_tasks, size), n, config)
    arrays = vlad.to_arrays()
    vkey = digest({"config": vlad.config_json(), **{k: _array_sha(v) for k, v in arrays.items()}})
    shard_dir = Path(feature_tasks[0].file).parent
    paths = [p for t in feature_tasks for p in t.paths]

    def key(a: int, _b: int) -> str:
        return digest({"step": "global", "vlad": vkey, "features": feature_tasks[a // size].key})

    tasks = _tasks("global", shard_dir, paths, size, key, ".npy")
    run_missing(engine, global_shard, tasks, (arrays, vlad.config_json()), "index: VLAD")
    g = np.concatenate([np.load(t.file) for t in tasks]).astype(np.float32)
    return vlad, g, tasks


def _array_sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def train_ivf(g: np.ndarray, config: IvfConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """The IVF index trained once on a seeded sample of g, empty, serialised; and its
    settings (kse.frontend.ann.train_ivf_index, as build_ivf trains it)."""
    faiss = import_faiss()
    index, spec, cfg = train_ivf_index(g, config)
    from dataclasses import asdict

    meta = {"kind": "faiss-ivf", "file": ANN_FILE, "factory": spec, **asdict(cfg)}
    return faiss.serialize_index(index), meta


def _ivf_step(
    engine: Engine, out: Path, g: np.ndarray, global_tasks: list[ShardTask], config: IvfConfig
) -> tuple[dict[str, Any], list[ShardTask]]:
    """Train once, fill one IVF shard per global shard (ids offset by the shard's first image),
    merge them in shard order into global.ivf.faiss; returns its settings and the shards."""
    faiss = import_faiss()
    trained, meta = train_ivf(g, config)
    tkey = _array_sha(trained)
    by_first = {t.first: t for t in global_tasks}
    shard_dir = Path(global_tasks[0].file).parent
    paths = [p for t in global_tasks for p in t.paths]
    size = len(global_tasks[0].paths)

    def key(a: int, _b: int) -> str:
        return digest({"step": "ivf", "trained": tkey, "global": by_first[a].key})

    tasks = _tasks("ivf", shard_dir, paths, size, key, ".faiss")
    run_missing(engine, ivf_shard, tasks, trained, "index: IVF")
    index = faiss.deserialize_index(trained)
    for t in tasks:
        index.merge_from(faiss.read_index(t.file), 0)  # ids kept: they are global already
    with atomic_write(out / ANN_FILE, "path") as tmp:
        faiss.write_index(index, str(tmp))
    return meta, tasks


def _reference_paths(manifest: Manifest) -> tuple[list[ManifestTraversal], list[str]]:
    travs: list[ManifestTraversal] = manifest.select("reference")
    if not travs:
        raise ValueError(f"{manifest.source}: no reference traversals")
    paths = [p for tr in travs for p in tr.paths]
    if len(set(paths)) != len(paths):
        raise ValueError(f"{manifest.source}: an image path is listed twice")
    return travs, paths


def build_index_sharded(
    manifest: Manifest,
    out_dir: str | os.PathLike[str],
    extractor: Extractor,
    labels: LabelSource | None = None,
    vlad_config: VladConfig | None = None,
    engine: Engine | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    ivf: IvfConfig | None = None,
    global_descriptors: str | os.PathLike[str] | None = None,
    jobs: int | None = None,
    descriptors: str = "float32",
) -> ReferenceIndex:
    """The index of the manifest's references built in shards by ``engine`` (default: serial,
    in this process; the index files do not depend on the engine, its workers or ``jobs``).
    The shards stay under ``out_dir/shards`` so a rerun or a resumed run redoes only what
    changed (module doc). ``descriptors``: "float32" or "float16" local descriptors."""
    check_descriptors(descriptors)
    if int(shard_size) < 1:
        raise ValueError(f"shard_size: must be >= 1, got {shard_size}")
    size = int(shard_size)
    labels = labels or NoLabels()
    vlad_config = vlad_config or VladConfig()
    engine = engine or SerialEngine()
    travs, paths = _reference_paths(manifest)
    out = Path(out_dir)
    shard_dir = out / SHARD_DIR
    shard_dir.mkdir(parents=True, exist_ok=True)
    builtin = _is_builtin(extractor)
    threads = engine.threads_per_task or check_jobs(jobs)
    job = FeatureJob(
        str(manifest.root), extractor.config(), labels, None if builtin else extractor, threads,
        descriptors,
    )  # fmt: skip
    ftasks = _feature_tasks(shard_dir, manifest, paths, size, extractor, labels, descriptors)
    run_missing(engine, extract_shard, ftasks, job, "index: features")
    vlad: Vlad | None = None
    if global_descriptors is not None:
        g = unit_grid(read_global_descriptors(global_descriptors, paths)[1])
        meta_global: dict[str, Any] = {"kind": "user", "source": str(global_descriptors)}
        gtasks: list[ShardTask] = []
    else:
        vlad, g, gtasks = _vlad_step(engine, ftasks, len(paths), size, vlad_config)
        meta_global = {"kind": "vlad", "config": vlad.config_json(), "sample": "per-image-seed"}
    meta_global["dim"] = int(g.shape[1])
    itasks: list[ShardTask] = []
    if ivf is not None and gtasks:
        meta_global["ann"], itasks = _ivf_step(engine, out, g, gtasks, ivf)
    elif ivf is not None:  # user descriptors: no shards of them
        meta_global["ann"] = build_ivf(np.asarray(g, np.float32), out / ANN_FILE, ivf)
    elif (out / ANN_FILE).exists():
        (out / ANN_FILE).unlink()  # from an earlier build: not this index's
    spans = [(t.first, t.first + len(t.paths)) for t in ftasks]
    merge_chunks(out / "features.h5", shard_dir, spans, paths)
    sizes = np.concatenate([_shard_sizes(t.file, t.paths) for t in ftasks])
    _prune(shard_dir, [*ftasks, *gtasks, *itasks])
    meta = write_index_files(
        out, manifest, travs, sizes, extractor, labels, g, vlad, meta_global, descriptors
    )
    return ReferenceIndex(out, meta)


def _prune(shard_dir: Path, tasks: list[ShardTask]) -> None:
    """Remove what this build does not use from the shard folder: shards of another layout or
    of images no longer listed, and temporary files of killed tasks."""
    keep = {Path(t.file).name for t in tasks} | {
        Path(t.file).with_suffix(".json").name for t in tasks
    }
    for f in shard_dir.iterdir():
        if f.is_file() and f.name not in keep:
            f.unlink()


def _is_builtin(extractor: Extractor) -> bool:
    """Whether make_extractor rebuilds this extractor from its config (then workers do so)."""
    from kse.frontend.features import EXTRACTORS

    cls = EXTRACTORS.get(str(extractor.config().get("name")))
    return cls is not None and type(extractor) is cls
