# SPDX-License-Identifier: Apache-2.0
"""Approximate retrieval for large maps: a faiss inverted-file index (``kse index --backend
faiss-ivf``; the optional package faiss-cpu, ``pip install 'kse[faiss]'``).

Built once by ``kse index`` next to ``global.npy`` as ``global.ivf.faiss``: an ``IndexIVFPQ``
(inner product on the L2-normalised descriptors; ``nlist`` coarse cells, k-means trained on a
seeded sample of at most ``train_size`` descriptors; product-quantised codes of ``pq_m`` bytes,
D / 8 by default: 32 bytes for 256-D against 1,024 for the float32 row)
or, for small maps or on request, ``IndexIVFFlat``. On load the file is memory-mapped
(``faiss.read_index(path, faiss.IO_FLAG_MMAP)``: the inverted lists stay on disk and are paged
in as queries touch them) and ``global.npy`` is opened as a numpy memory map, not read. A query
visits ``nprobe`` cells, takes the ``rerank`` x n best candidates by their compressed codes and
re-ranks them exactly by cosine on their float32 rows (on the grid of kse.frontend.exact, as
GlobalIndex: the same similarities bit for bit); a query whose visited cells hold fewer
than n candidates is searched exactly. Ties go to the lower index, as in GlobalIndex.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kse.frontend.retrieval import (
    DescriptorDatabase,
    GlobalIndex,
    check_queries,
    faiss_available,
    unit_grid,
)
from kse.io.atomic import atomic_write

__all__ = ["ANN_FILE", "BACKENDS", "IvfConfig", "IvfIndex", "build_ivf", "open_global_index"]

ANN_FILE = "global.ivf.faiss"
BACKENDS = ("auto", "numpy", "faiss", "faiss-ivf")
PQ_MIN_REFERENCES = 10_000  # codes="auto": product quantisation from this many references on
_ADD_CHUNK = 100_000


def import_faiss() -> Any:
    try:
        import faiss
    except ImportError:
        raise ImportError(
            "backend 'faiss-ivf' needs the optional package faiss-cpu: pip install 'kse[faiss]' "
            "(or pip install faiss-cpu); use backend 'numpy' for exact search"
        ) from None
    return faiss


@dataclass
class IvfConfig:
    """Settings of the IVF index; None: chosen from the map (see ``resolve``)."""

    nlist: int | None = None  # coarse cells: 4 sqrt(N), at most train_size / 39, at least 1
    codes: str = "auto"  # "pq", "flat" or "auto" (pq from PQ_MIN_REFERENCES references on)
    pq_m: int | None = None  # PQ bytes per vector: the largest divisor of D that is <= D / 8
    nprobe: int = 32
    rerank: int = 4  # exact re-ranking of rerank * n code-ranked candidates
    train_size: int = 100_000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.codes not in ("auto", "pq", "flat"):
            raise ValueError(f"codes: must be 'auto', 'pq' or 'flat', got {self.codes!r}")
        for name in ("nprobe", "rerank", "train_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.nlist is not None and self.nlist < 1:
            raise ValueError(f"nlist: must be >= 1, got {self.nlist}")

    def resolve(self, n: int, d: int) -> IvfConfig:
        """A copy with nlist, codes and pq_m fixed for n descriptors of dimension d."""
        train = min(n, self.train_size)
        nlist = self.nlist or int(max(1, min(round(4 * math.sqrt(n)), train // 39)))
        codes = self.codes
        if codes == "auto":
            codes = "pq" if n >= PQ_MIN_REFERENCES else "flat"
        pq_m = self.pq_m or max(m for m in range(1, max(1, d // 8) + 1) if d % m == 0)
        if codes == "pq" and d % pq_m:
            raise ValueError(f"pq_m: must divide the descriptor dimension {d}, got {pq_m}")
        return IvfConfig(min(nlist, n), codes, pq_m, self.nprobe, self.rerank, train, self.seed)


def train_ivf_index(db: np.ndarray, config: IvfConfig) -> tuple[Any, str, IvfConfig]:
    """The IVF index of db (N, D) (L2-normalised rows; may be a memory map), trained on a seeded
    sample of at most train_size rows and still empty; with its faiss factory string and the
    settings resolved for db. build_ivf and kse.frontend.shards.train_ivf both train this way."""
    faiss = import_faiss()
    n, d = db.shape
    cfg = config.resolve(n, d)
    # "np": no polysemous training of the PQ codes (minutes, and only for Hamming filtering)
    spec = f"IVF{cfg.nlist},{f'PQ{cfg.pq_m}np' if cfg.codes == 'pq' else 'Flat'}"
    index = faiss.index_factory(d, spec, faiss.METRIC_INNER_PRODUCT)
    rng = np.random.default_rng(cfg.seed)
    sample = np.sort(rng.choice(n, cfg.train_size, replace=False)) if cfg.train_size < n else None
    train = np.ascontiguousarray(db if sample is None else db[sample], np.float32)
    faiss.extract_index_ivf(index).cp.seed = cfg.seed  # the coarse k-means
    index.train(train)
    return index, spec, cfg


def build_ivf(db: np.ndarray, path: str | os.PathLike[str], config: IvfConfig) -> dict[str, Any]:
    """Train and fill the IVF index of db (N, D) (L2-normalised rows; may be a memory map) and
    write it to path atomically; returns its settings for index.json."""
    faiss = import_faiss()
    n = db.shape[0]
    index, spec, cfg = train_ivf_index(db, config)
    for a in range(0, n, _ADD_CHUNK):
        index.add(np.ascontiguousarray(db[a : a + _ADD_CHUNK], np.float32))
    with atomic_write(Path(path), "path") as tmp:
        faiss.write_index(index, str(tmp))
    return {"kind": "faiss-ivf", "file": Path(path).name, "factory": spec, **asdict(cfg)}


class IvfIndex(DescriptorDatabase):
    """The memory-mapped IVF index of a reference index folder (module doc); the same
    ``search`` contract as GlobalIndex."""

    backend = "faiss-ivf"

    def __init__(self, root: Path, meta: dict[str, Any], nprobe: int | None = None) -> None:
        faiss = import_faiss()
        self.meta = meta
        self.db = np.load(root / "global.npy", mmap_mode="r")
        path = root / str(meta["file"])
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the IVF index named in index.json is missing")
        self.index = faiss.read_index(str(path), faiss.IO_FLAG_MMAP)
        if self.index.ntotal != len(self.db) or self.index.d != self.db.shape[1]:
            raise ValueError(
                f"{path}: holds {self.index.ntotal} x {self.index.d}-D, global.npy "
                f"{self.db.shape[0]} x {self.db.shape[1]}-D: rebuild with kse index"
            )
        faiss.extract_index_ivf(self.index).nprobe = int(nprobe or meta["nprobe"])
        self.rerank = int(meta["rerank"])

    def search(self, queries: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-n by cosine (approximate: IVF candidates re-ranked exactly), best first."""
        q, n = check_queries(queries, n, self.dim, len(self))
        _, cand = self.index.search(q, min(len(self), self.rerank * n))
        out_i = np.empty((len(q), n), np.int64)
        out_s = np.empty((len(q), n), np.float32)
        for r in range(len(q)):
            c = np.unique(cand[r][cand[r] >= 0])  # sorted: lexsort's ties go to the lower index
            if len(c) >= n:
                s = np.asarray(unit_grid(self.db[c]) @ q[r], np.float32)  # exact
            else:  # too few in the visited cells: exact
                c, s = np.arange(len(self)), self._all(q[r])
            top = np.lexsort((c, -s))[:n]
            out_i[r], out_s[r] = c[top], s[top]
        return out_i, out_s

    def _all(self, q: np.ndarray) -> np.ndarray:
        step = 1 << 18
        return np.concatenate(
            [
                np.asarray(unit_grid(self.db[a : a + step]) @ q, np.float32)
                for a in range(0, len(self), step)
            ]
        )


def open_global_index(root: Path, meta: dict[str, Any], backend: str = "auto") -> Any:
    """The retrieval index of a reference index folder: ``faiss-ivf`` (the IVF file kse index
    built), or the exact GlobalIndex (numpy / faiss). ``auto``: the IVF index where the folder
    has one and faiss is installed, else exact (faiss IndexFlatIP where installed, numpy)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: must be one of {', '.join(BACKENDS)}, got {backend!r}")
    ann = meta.get("global", {}).get("ann")
    if backend == "faiss-ivf" and not ann:
        raise ValueError(
            f"{root}: backend 'faiss-ivf': this index has no IVF index (build it with "
            "kse index --backend faiss-ivf)"
        )
    if ann and (backend == "faiss-ivf" or (backend == "auto" and faiss_available())):
        return IvfIndex(root, ann)
    return GlobalIndex(np.load(root / "global.npy"), backend=backend)
