# SPDX-License-Identifier: Apache-2.0
"""Large-map retrieval: kse's faiss-ivf backend (kse.frontend.ann: IVF-PQ, memory-mapped,
exact re-ranking) against exact search (peers: faiss IndexFlatIP, and kse's numpy GlobalIndex)
over 1,000,000 synthetic 256-D float32 descriptors (200,000 with --quick), in one run.

Descriptors: 2,000 "places" (seeded Gaussian centres), each with its own 8-D spread plus
isotropic noise, L2-normalised, generated in chunks of 100,000 straight into a .npy memory map
(1 GB at 1M). Queries: 200 database rows perturbed by noise, renormalised. recall@10: the share
of the exact top-10 (IndexFlatIP over the whole database) found. Time per query: queries one at
a time, as kse match retrieves. Optional (slow: a few minutes): ``bench/run.py --only largemap``.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

OPTIONAL = True  # run only when named: bench/run.py --only largemap

D = 256
PLACES = 2000
CHUNK = 100_000
N_QUERIES = 200


def _generate(path: Path, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(PLACES, D)).astype(np.float32)
    basis = (0.4 * rng.normal(size=(PLACES, 8, D))).astype(np.float32)
    db = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(n, D))
    for a in range(0, n, CHUNK):
        r = np.random.default_rng([seed, a])
        m = min(CHUNK, n - a)
        lab = r.integers(0, PLACES, m)
        z = r.normal(size=(m, 8)).astype(np.float32)
        x = centres[lab] + np.einsum("ni,nid->nd", z, basis[lab])
        x += 0.05 * r.normal(size=(m, D)).astype(np.float32)
        db[a : a + m] = x / np.linalg.norm(x, axis=1, keepdims=True)
    db.flush()
    return np.load(path, mmap_mode="r")


def _per_query(search, q: np.ndarray) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
    out = []
    t0 = time.perf_counter()
    for r in q:
        out.append(search(r[None])[0])
    return np.stack(out), 1e3 * (time.perf_counter() - t0) / len(q)


def _recall(got: np.ndarray, want: np.ndarray) -> float:
    return float(
        np.mean([len(set(a) & set(b)) / want.shape[1] for a, b in zip(got, want, strict=True)])
    )


def _exact_rows(db: np.ndarray, q: np.ndarray, rows: list) -> np.ndarray:  # type: ignore[type-arg]
    """The peers: faiss IndexFlatIP (the recall oracle) and kse's numpy GlobalIndex."""
    import faiss

    from kse.frontend.retrieval import GlobalIndex

    n = len(db)
    t0 = time.perf_counter()
    flat = faiss.IndexFlatIP(D)
    for a in range(0, n, CHUNK):
        flat.add(np.ascontiguousarray(db[a : a + CHUNK]))
    t_flat = time.perf_counter() - t0
    want, ms_flat = _per_query(lambda r: flat.search(r, 10)[1], q)
    rows.append(("peer: faiss IndexFlatIP (exact)", 1.0, ms_flat, t_flat, n * D * 4))
    t0 = time.perf_counter()
    exact = GlobalIndex(np.asarray(db), backend="numpy")
    t_np = time.perf_counter() - t0
    got, ms_np = _per_query(lambda r: exact.search(r, 10)[0], q[:50])
    rec = _recall(got, want[:50])
    rows.append(("kse numpy GlobalIndex (exact)", rec, ms_np, t_np, n * D * 4))
    return want


def run(quick: bool) -> str:
    from kse.frontend.ann import ANN_FILE, IvfConfig, IvfIndex, build_ivf

    n = 200_000 if quick else 1_000_000
    rows = []
    with tempfile.TemporaryDirectory(prefix="kse-largemap-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        db = _generate(root / "global.npy", n)
        t_gen = time.perf_counter() - t0
        rng = np.random.default_rng(1)
        q = np.asarray(db[rng.choice(n, N_QUERIES, replace=False)]) + 0.02 * rng.normal(
            size=(N_QUERIES, D)
        ).astype(np.float32)
        q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)

        want = _exact_rows(db, q, rows)

        t0 = time.perf_counter()
        meta = build_ivf(db, root / ANN_FILE, IvfConfig())
        t_ivf = time.perf_counter() - t0
        size = os.path.getsize(root / ANN_FILE)
        for nprobe in (8, 32, 64):
            idx = IvfIndex(root, meta, nprobe=nprobe)
            got, ms = _per_query(lambda r, idx=idx: idx.search(r, 10)[0], q)
            name = f"kse faiss-ivf {meta['factory']}, nprobe {nprobe}, re-rank 4x"
            rows.append((name, _recall(got, want), ms, t_ivf, size))
    return _table(n, t_gen, rows)


def _table(n: int, t_gen: float, rows: list[tuple[str, float, float, float, int]]) -> str:
    lines = [
        f"## largemap\n\n{n:,} x {D}-D float32 descriptors ({PLACES} places, generated in "
        f"{t_gen:.0f} s), {N_QUERIES} queries one at a time (numpy: the first 50); faiss "
        f"threads {__import__('faiss').omp_get_max_threads()}\n",
        "| search | recall@10 | ms/query | build s | index size MB |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, rec, ms, build, size in rows:
        lines.append(f"| {name} | {rec:.3f} | {ms:.2f} | {build:.1f} | {size / 1e6:.0f} |")
    lines.append(
        "\nbuild: IVF = k-means on a 100,000 sample + PQ training + adding all; exact = loading "
        "the rows. Index size: the faiss-ivf file (the float rows stay in global.npy on disk, "
        "memory-mapped; only re-ranked rows are read)."
    )
    return "\n".join(lines) + "\n"
