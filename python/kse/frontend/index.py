# SPDX-License-Identifier: Apache-2.0
"""The reference index: what ``kse index`` builds from the reference traversals and ``kse match``
queries. A folder::

    index.json     format, extractor and global-descriptor settings, geodetic origin, traversals
    refs.npz       per reference image: traversal id, frame index, time, GPS x/y, heading,
                   path, image size (W, H)
    global.npy     (N, D) float32 global descriptors (VLAD or the user's), L2-normalised
    global.ivf.faiss  optional (kse index --backend faiss-ivf): their IVF index (kse.frontend.ann)
    vlad.npz       the VLAD codebook and PCA (absent with user-supplied global descriptors)
    features.h5    local features of every reference image, in hloc's layout (+ semantic_class);
                   descriptors float32, or float16 with ``descriptors="float16"`` (recorded
                   in index.json; lossless for descriptors on the 2^-9 grid, as SIFT's)

Building is resumable: features are extracted in chunks written atomically under
``.partial/`` and merged at the end, so an interrupted ``kse index`` picks up where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from kse.frontend.ann import ANN_FILE, IvfConfig, IvfIndex, build_ivf, open_global_index
from kse.frontend.features import Extractor, Features, read_image
from kse.frontend.geodesy import LocalFrame
from kse.frontend.hloc import read_global_descriptors, write_features
from kse.frontend.manifest import Manifest, ManifestTraversal
from kse.frontend.parallel import ThreadExtractors, check_jobs, ordered_map
from kse.frontend.retrieval import GlobalIndex, Vlad, VladConfig, unit_grid
from kse.frontend.semantics import LabelSource, NoLabels, keypoint_classes
from kse.io.atomic import atomic_write, write_json_atomic

__all__ = [
    "ReferenceIndex",
    "ReferenceTable",
    "build_index",
    "check_descriptors",
    "extract_image",
    "savez_stable",
    "write_index_files",
]

INDEX_FORMAT = "kse-index"
INDEX_VERSION = 2  # 2: aeqd frame (geodesy.PROJECTION), per-image image_size in refs.npz
# Reference features kept in memory (least recently used dropped first): consecutive frames of
# a drive retrieve mostly the same references, so most are read from features.h5 once.
DEFAULT_CACHE_MB = 256.0
# How the local descriptors of features.h5 (and of its chunks and shards) are stored.
DESCRIPTOR_DTYPES = ("float32", "float16")


def check_descriptors(value: str, option: str = "descriptors") -> str:
    """The descriptor storage setting: "float32" (the default) or "float16" (half the bytes;
    exact for descriptors on the grid 2^-9 in [0, 1], as SIFT's: kse.frontend.exact)."""
    if value not in DESCRIPTOR_DTYPES:
        raise ValueError(f"{option}: must be float32 or float16, got {value!r}")
    return value


def write_feature_file(path: Path, feats: dict[str, Features], descriptors: str) -> None:
    """A chunk or shard features file (hloc layout, keypoints and scores float32) with the
    descriptors as ``descriptors``. float16 is written only where it holds every value exactly:
    descriptors off that grid (a learned extractor's) are a ValueError naming the image."""
    if descriptors == "float16":
        for name, f in feats.items():
            d = np.asarray(f.descriptors, np.float32)
            if not np.array_equal(d.astype(np.float16).astype(np.float32), d):
                raise ValueError(
                    f"descriptors float16: image {name}: its descriptors are not exact in "
                    "float16 (only descriptors on the 2^-9 grid, as SIFT's, are); use float32"
                )
    write_features(path, feats, float16=False, mode="w", descriptor_dtype=descriptors)


def extract_image(
    path: Path, rel: str, extractor: Extractor, labels: LabelSource
) -> tuple[Features, np.ndarray]:
    """Read one image, extract its features and its keypoints' classes. Returns (features with
    classes, the BGR image)."""
    img = read_image(path)
    feat = extractor.extract(img)
    lab = labels.labels(img, rel)
    feat.classes = keypoint_classes(lab, feat.keypoints, feat.image_size)
    return feat, img


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def _stated_sigma(travs: list[ManifestTraversal]) -> np.ndarray | None:
    """The traversals' gps_sigma in table order (NaN where unknown); None where none states one."""
    if all(tr.gps_sigma is None for tr in travs):
        return None
    return np.concatenate(
        [np.full(len(tr), np.nan) if tr.gps_sigma is None else tr.gps_sigma for tr in travs]
    ).astype(np.float64)


@dataclass
class ReferenceTable:
    """Every reference image: its traversal (row of ``traversals``), frame index in it, time,
    GPS x/y, heading, path and image size; ``traversals`` holds name, condition, count,
    image_size (of its first image: the images of a traversal may differ in size)."""

    traversal: np.ndarray  # (N,) int32 into traversals
    frame: np.ndarray  # (N,) int64
    t: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    paths: list[str]
    traversals: list[dict[str, Any]]
    image_size: np.ndarray | None = None  # (N, 2) int32 (W, H); None: the traversals' sizes
    # (N,) float64 metres: each image's stated GPS accuracy (the manifest's gps_sigma), NaN where
    # unknown; None where no reference states one (and in indexes built before it)
    gps_sigma: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.image_size is None:  # index version 1 stored one size per traversal
            table = np.array([t["image_size"] for t in self.traversals], np.int32).reshape(-1, 2)
            self.image_size = table[np.asarray(self.traversal, np.int64)]
        self.image_size = np.asarray(self.image_size, np.int32).reshape(-1, 2)
        if len(self.image_size) != len(self.paths):
            raise ValueError(
                f"image_size has {len(self.image_size)} rows for {len(self.paths)} references"
            )
        if self.gps_sigma is not None:
            sig = np.asarray(self.gps_sigma, np.float64).reshape(-1)
            if len(sig) != len(self.paths) or not np.all(np.isnan(sig) | (sig > 0)):
                raise ValueError(
                    f"gps_sigma: must hold one value per reference ({len(self.paths)}), each "
                    "metres > 0 or NaN (unknown)"
                )
            self.gps_sigma = sig

    @classmethod
    def from_manifest(
        cls,
        travs: list[ManifestTraversal],
        sizes: dict[str, tuple[int, int]] | np.ndarray,
    ) -> ReferenceTable:
        """From reference traversals and their image sizes: (N, 2) (W, H) per image in
        traversal order, or one (W, H) per traversal name."""
        if isinstance(sizes, dict):
            for tr in travs:
                if tr.name not in sizes:
                    raise ValueError(f"no image size for reference traversal {tr.name!r}")
            per = np.array([sizes[tr.name] for tr in travs for _ in tr.paths], np.int32)
        else:
            per = np.asarray(sizes, np.int32).reshape(-1, 2)
        n = sum(len(tr) for tr in travs)
        if len(per) != n:
            raise ValueError(f"sizes has {len(per)} rows for {n} reference images")
        starts = np.cumsum([0] + [len(tr) for tr in travs])
        return cls(
            traversal=np.concatenate([np.full(len(tr), k, np.int32) for k, tr in enumerate(travs)]),
            frame=np.concatenate([np.arange(len(tr), dtype=np.int64) for tr in travs]),
            t=np.concatenate([tr.t for tr in travs]),
            xy=np.concatenate([tr.xy for tr in travs]),
            heading=np.concatenate([tr.heading for tr in travs]),
            paths=[p for tr in travs for p in tr.paths],
            traversals=[
                {
                    "name": tr.name,
                    "condition": tr.condition,
                    "count": len(tr),
                    "image_size": [int(v) for v in per[starts[k]]],
                    "heading_source": tr.heading_source,
                }
                for k, tr in enumerate(travs)
            ],
            image_size=per,
            gps_sigma=_stated_sigma(travs),
        )

    def row_of(self) -> dict[str, int]:
        return {p: i for i, p in enumerate(self.paths)}


class ReferenceIndex:
    """A loaded reference index (see the module docstring). ``retrieve`` gives the top-n
    references of query global descriptors; ``features(i)`` the local features of reference i,
    from a cache of up to ``cache_mb`` MiB (0: none) whose arrays are read-only."""

    def __init__(
        self,
        root: Path,
        meta: dict[str, Any],
        backend: str = "auto",
        cache_mb: float = DEFAULT_CACHE_MB,
    ) -> None:
        self.root = Path(root)
        self.meta = meta
        z = np.load(self.root / "refs.npz", allow_pickle=False)
        self.refs = ReferenceTable(
            z["traversal"],
            z["frame"],
            z["t"],
            z["xy"],
            z["heading"],
            [str(p) for p in z["paths"]],
            list(meta["traversals"]),
            z["image_size"] if "image_size" in z else None,
            z["gps_sigma"] if "gps_sigma" in z else None,
        )
        self.frame = LocalFrame.from_json(meta.get("frame"), f"{self.root / 'index.json'}: frame")
        self.global_index: GlobalIndex | IvfIndex = open_global_index(self.root, meta, backend)
        self.vlad: Vlad | None = None
        if meta["global"]["kind"] == "vlad":
            self.vlad = Vlad.from_arrays(
                np.load(self.root / "vlad.npz"), meta["global"].get("config")
            )
        self._h5: h5py.File | None = None
        self._h5_lock = threading.Lock()  # features() is called from the front end's threads
        if not cache_mb >= 0:
            raise ValueError(f"cache_mb must be >= 0, got {cache_mb}")
        self._cache: OrderedDict[int, Features] = OrderedDict()
        self._cache_max, self._cache_size = int(cache_mb * 2**20), 0

    @classmethod
    def load(
        cls, root: str | os.PathLike[str], backend: str = "auto", cache_mb: float = DEFAULT_CACHE_MB
    ) -> ReferenceIndex:
        root = Path(root)
        mf = root / "index.json"
        if not mf.is_file():
            raise FileNotFoundError(f"no reference index at {root} (index.json missing)")
        meta = json.loads(mf.read_text())
        if meta.get("format") != INDEX_FORMAT:
            raise ValueError(f"{mf}: not a {INDEX_FORMAT} file")
        if int(meta.get("version", 0)) > INDEX_VERSION:
            raise ValueError(f"{mf}: index version {meta['version']} is newer than {INDEX_VERSION}")
        return cls(root, meta, backend, cache_mb)

    def __len__(self) -> int:
        return len(self.refs.paths)

    @property
    def traversals(self) -> list[dict[str, Any]]:
        return list(self.meta["traversals"])

    @property
    def image_root(self) -> Path:
        return Path(self.meta["image_root"])

    def features(self, i: int) -> Features:
        """The local features of reference i (a new Features object on read-only arrays that
        may be shared with other calls)."""
        from kse.frontend.hloc import features_of

        i = int(i)
        with self._h5_lock:
            hit = self._cache.get(i)
            if hit is not None:
                self._cache.move_to_end(i)
                return replace(hit)
            if self._h5 is None:
                self._h5 = h5py.File(self.root / "features.h5", "r")
            h5 = self._h5
        name = self.refs.paths[i]
        feat = features_of(h5[name], name, str(self.root / "features.h5"))
        for a in (feat.keypoints, feat.scores, feat.descriptors, feat.classes):
            if a is not None:
                a.flags.writeable = False
        self._remember(i, feat)
        return replace(feat)

    def _remember(self, i: int, feat: Features) -> None:
        size = _nbytes(feat)
        with self._h5_lock:
            if i in self._cache or size > self._cache_max:
                return
            while self._cache_size + size > self._cache_max:
                _, old = self._cache.popitem(last=False)
                self._cache_size -= _nbytes(old)
            self._cache[i] = feat
            self._cache_size += size

    def close(self) -> None:
        with self._h5_lock:
            self._cache.clear()
            self._cache_size = 0
            if self._h5 is not None:
                self._h5.close()
                self._h5 = None

    def global_descriptor(self, feat: Features) -> np.ndarray:
        if self.vlad is None:
            raise ValueError(
                "this index uses user-supplied global descriptors: give the queries' "
                "descriptors too (--global-descriptors)"
            )
        return self.vlad.encode(feat.descriptors)

    def retrieve(self, q: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        return self.global_index.search(q, n)


def _nbytes(feat: Features) -> int:
    arrays = (feat.keypoints, feat.scores, feat.descriptors, feat.classes)
    return sum(a.nbytes for a in arrays if a is not None)


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def _extract_chunks(
    manifest: Manifest,
    paths: list[str],
    chunks: list[tuple[int, int]],
    partial: Path,
    extractor: Extractor,
    labels: LabelSource,
    progress: bool,
    on_chunk: Callable[[int], None] | None,
    pmap: Callable[..., Iterator[Features]] = map,
    descriptors: str = "float32",
) -> np.ndarray:
    """Features of every reference image into partial/features_<first>.h5 per chunk (chunks
    already there are kept), extracted through ``pmap`` (kse.frontend.parallel.ordered_map);
    returns the (N, 2) image size (W, H) of each image (the images of a traversal may differ in
    size: phone photos in portrait and landscape)."""
    per_thread = ThreadExtractors(extractor)
    sizes = np.zeros((len(paths), 2), np.int32)
    bar = tqdm(total=len(paths), desc="index: features", unit="img", disable=not progress)
    for a, b in chunks:
        cf = partial / f"features_{a:09d}.h5"
        if cf.is_file():
            with h5py.File(cf, "r") as f:
                for i in range(a, b):
                    sizes[i] = np.asarray(f[paths[i]]["image_size"][()]).reshape(-1)[:2]
            bar.update(b - a)
            continue
        feats = {}

        def one(i: int) -> Features:
            return extract_image(manifest.resolve(paths[i]), paths[i], per_thread.get(), labels)[0]

        for i, feat in zip(range(a, b), pmap(one, range(a, b)), strict=True):
            sizes[i] = feat.image_size
            feats[paths[i]] = feat
            bar.update(1)
        with atomic_write(cf, "path") as tmp:
            tmp.unlink()
            write_feature_file(tmp, feats, descriptors)
        if on_chunk is not None:
            on_chunk(b)
    bar.close()
    return sizes


def _chunk_descriptors(
    partial: Path, chunks: list[tuple[int, int]], paths: list[str]
) -> Iterator[tuple[int, np.ndarray]]:
    """(image number, descriptors (N, D)) of every reference image, from the chunk files."""
    for a, _b in chunks:
        with h5py.File(partial / f"features_{a:09d}.h5", "r") as f:
            for i in range(a, _b):
                yield i, np.asarray(f[paths[i]]["descriptors"][()], np.float32).T


def _learn_vlad(
    each_descriptors: Callable[[], Iterator[tuple[int, np.ndarray]]],
    n: int,
    vlad_config: VladConfig,
    progress: bool,
) -> tuple[Vlad, np.ndarray]:
    """The VLAD codebook (and PCA) learnt on the n reference images; their (n, D) descriptors."""
    rng = np.random.default_rng(vlad_config.seed)
    per = max(1, -(-vlad_config.max_train_descriptors // n))
    sample = []
    for _, d in tqdm(each_descriptors(), total=n, desc="index: codebook", disable=not progress):
        if len(d) > per:
            d = d[rng.choice(len(d), per, replace=False)]
        sample.append(d)
    vlad = Vlad(Vlad.fit_codebook(sample, vlad_config), config=vlad_config)
    del sample
    raw_dim = vlad.centers.size
    if vlad_config.pca_dim is not None and vlad_config.pca_dim < raw_dim:
        pick = np.arange(n)
        if len(pick) > vlad_config.max_pca_images:
            pick = np.sort(rng.choice(pick, vlad_config.max_pca_images, replace=False))
        chosen = set(pick.tolist())
        raw = [vlad.encode_raw(d) for i, d in each_descriptors() if i in chosen]
        vlad.fit_pca(np.stack(raw))
        del raw
    rows = [
        vlad.encode(d)
        for _, d in tqdm(each_descriptors(), total=n, desc="index: VLAD", disable=not progress)
    ]
    g = np.stack(rows).astype(np.float32)
    return vlad, g


def merge_chunks(
    path: Path, partial: Path, chunks: list[tuple[int, int]], paths: list[str]
) -> None:
    """The chunk files merged into one hloc features.h5 (written atomically)."""
    with atomic_write(path, "path") as tmp, h5py.File(tmp, "w") as dst:
        for a, b in chunks:
            with h5py.File(partial / f"features_{a:09d}.h5", "r") as src:
                for i in range(a, b):
                    parent = os.path.dirname(paths[i])
                    grp = dst.require_group(parent) if parent else dst
                    src.copy(src[paths[i]], grp, name=os.path.basename(paths[i]))


def _write_ann(out: Path, g: np.ndarray, ivf: IvfConfig | None) -> dict[str, Any]:
    """The IVF index of the global descriptors when asked ({"ann": settings}), else {}."""
    if ivf is None:
        if (out / ANN_FILE).exists():
            (out / ANN_FILE).unlink()  # from an earlier build: not this index's
        return {}
    return {"ann": build_ivf(np.asarray(g, np.float32), out / ANN_FILE, ivf)}


def _partial_for(out: Path, plan: dict[str, Any]) -> Path:
    """out/.partial holding this build's plan; emptied when it held another build's chunks."""
    partial = out / ".partial"
    partial.mkdir(exist_ok=True)
    plan_file = partial / "plan.json"
    if plan_file.is_file() and json.loads(plan_file.read_text()) != plan:
        shutil.rmtree(partial)  # a different build: start over
        partial.mkdir()
    write_json_atomic(plan_file, plan)
    return partial


def build_index(
    manifest: Manifest,
    out_dir: str | os.PathLike[str],
    extractor: Extractor,
    labels: LabelSource | None = None,
    vlad_config: VladConfig | None = None,
    global_descriptors: str | os.PathLike[str] | None = None,
    chunk: int = 256,
    progress: bool = True,
    on_chunk: Callable[[int], None] | None = None,
    jobs: int | None = None,
    ivf: IvfConfig | None = None,
    descriptors: str = "float32",
) -> ReferenceIndex:
    """Build the index of the manifest's reference traversals into ``out_dir`` (resumable).

    ``global_descriptors``: an hloc global-descriptor h5 keyed by the manifest paths; without
    it, VLAD is learnt on the references (``vlad_config``). ``on_chunk`` is called after each
    extracted chunk (used by tests to interrupt a build). ``jobs``: images extracted at once
    (default: the usable cores; the index does not depend on it). ``ivf``: also build the
    faiss IVF index of the global descriptors (kse.frontend.ann; needs faiss-cpu).
    ``descriptors``: "float32" or "float16" storage of the local descriptors (module doc)."""
    check_descriptors(descriptors)
    labels = labels or NoLabels()
    vlad_config = vlad_config or VladConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    travs: list[ManifestTraversal] = manifest.select("reference")
    if not travs:
        raise ValueError(f"{manifest.source}: no reference traversals")
    paths: list[str] = [p for tr in travs for p in tr.paths]
    if len(set(paths)) != len(paths):
        raise ValueError(f"{manifest.source}: an image path is listed twice")
    plan = {
        "extractor": extractor.config(),
        "labels": labels.name,
        "paths": _digest(paths),
        "root": str(manifest.root),
        **({} if descriptors == "float32" else {"descriptors": descriptors}),
    }
    partial = _partial_for(out, plan)
    chunks = _chunks(len(paths), chunk)
    with ordered_map(check_jobs(jobs)) as pmap:
        sizes = _extract_chunks(
            manifest,
            paths,
            chunks,
            partial,
            extractor,
            labels,
            progress,
            on_chunk,
            pmap,
            descriptors,
        )

    def each_descriptors() -> Iterator[tuple[int, np.ndarray]]:
        return _chunk_descriptors(partial, chunks, paths)

    meta_global: dict[str, Any]
    if global_descriptors is not None:
        _, g = read_global_descriptors(global_descriptors, paths)
        g = unit_grid(g)
        meta_global = {"kind": "user", "source": str(global_descriptors), "dim": int(g.shape[1])}
        vlad = None
    else:
        vlad, g = _learn_vlad(each_descriptors, len(paths), vlad_config, progress)
        meta_global = {"kind": "vlad", "config": vlad.config_json(), "dim": int(g.shape[1])}

    merge_chunks(out / "features.h5", partial, chunks, paths)
    meta_global.update(_write_ann(out, g, ivf))
    meta = write_index_files(
        out, manifest, travs, sizes, extractor, labels, g, vlad, meta_global, descriptors
    )
    shutil.rmtree(partial)
    return ReferenceIndex(out, meta)


def savez_stable(fh: Any, **arrays: np.ndarray) -> None:
    """``np.savez`` with fixed member times (1980-01-01), so the same arrays give the same
    bytes (numpy stamps each member with the time of writing); ``np.load`` reads it."""
    import zipfile

    with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)


def write_index_files(
    out: Path,
    manifest: Manifest,
    travs: list[ManifestTraversal],
    sizes: np.ndarray,
    extractor: Extractor,
    labels: LabelSource,
    g: np.ndarray,
    vlad: Vlad | None,
    meta_global: dict[str, Any],
    descriptors: str = "float32",
) -> dict[str, Any]:
    """global.npy, vlad.npz, refs.npz and index.json of a built index (features.h5 and the IVF
    file are the caller's); returns index.json's content. The same inputs give the same bytes.
    ``descriptors`` other than float32 is recorded as index.json's "descriptors"."""
    with atomic_write(out / "global.npy", "wb") as fh:
        np.save(fh, g)
    if vlad is not None:
        with atomic_write(out / "vlad.npz", "wb") as fh:
            savez_stable(fh, **vlad.to_arrays())
    table = ReferenceTable.from_manifest(travs, sizes)
    assert table.image_size is not None
    with atomic_write(out / "refs.npz", "wb") as fh:
        savez_stable(
            fh,
            traversal=table.traversal,
            frame=table.frame,
            t=table.t,
            xy=table.xy,
            heading=table.heading,
            paths=np.array(table.paths, dtype=str),
            image_size=table.image_size,
            # only where a reference states its accuracy: other indexes keep their bytes
            **({} if table.gps_sigma is None else {"gps_sigma": table.gps_sigma}),
        )
    meta = {
        "format": INDEX_FORMAT,
        "version": INDEX_VERSION,
        "count": len(table.paths),
        "extractor": extractor.config(),
        "labels": labels.name,
        **({} if descriptors == "float32" else {"descriptors": descriptors}),
        "global": meta_global,
        "frame": manifest.frame.to_json() if manifest.frame is not None else None,
        "image_root": str(manifest.root.resolve()),
        "manifest": manifest.source,
        "traversals": table.traversals,
    }
    write_json_atomic(out / "index.json", meta)
    return meta
