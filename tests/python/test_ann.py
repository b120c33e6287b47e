# SPDX-License-Identifier: Apache-2.0
"""The faiss IVF backend for large maps (kse.frontend.ann): recall@10 against numpy brute force
on 10,000 clustered descriptors, the memory-mapped load, the exact fallback, the errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kse.frontend.ann import ANN_FILE, IvfConfig, IvfIndex, build_ivf, open_global_index
from kse.frontend.retrieval import GlobalIndex, l2_normalize, unit_grid

faiss = pytest.importorskip("faiss")


def _clustered(rng: np.random.Generator, n: int, d: int = 256, k: int = 50) -> np.ndarray:
    """Places (cluster centres) with a low-dimensional spread around each, plus noise."""
    centres = rng.normal(size=(k, d))
    basis = rng.normal(size=(k, 8, d)) * 0.4
    lab = rng.integers(0, k, n)
    z = rng.normal(size=(n, 8))
    x = centres[lab] + np.einsum("ni,nid->nd", z, basis[lab]) + 0.05 * rng.normal(size=(n, d))
    return np.asarray(l2_normalize(x), np.float32)


def _folder(tmp_path: Path, db: np.ndarray, cfg: IvfConfig) -> tuple[Path, dict]:
    np.save(tmp_path / "global.npy", db)
    meta = {"global": {"kind": "user", "dim": db.shape[1]}}
    meta["global"]["ann"] = build_ivf(np.load(tmp_path / "global.npy", mmap_mode="r"),
                                      tmp_path / ANN_FILE, cfg)  # fmt: skip
    return tmp_path, meta


@pytest.mark.parametrize("codes", ["pq", "flat"])
def test_ivf_recall_at_10(codes: str, tmp_path: Path, rng: np.random.Generator) -> None:
    db = _clustered(rng, 10_000)
    root, meta = _folder(tmp_path, db, IvfConfig(codes=codes, nprobe=16))
    ann = meta["global"]["ann"]
    assert ann["factory"].startswith(f"IVF{ann['nlist']},") and ann["codes"] == codes
    json.dumps(meta)  # index.json-able
    idx = open_global_index(root, meta, "auto")
    assert isinstance(idx, IvfIndex) and len(idx) == 10_000 and idx.dim == 256
    assert isinstance(idx.db, np.memmap)  # global.npy is mapped, not read
    q = l2_normalize(
        db[rng.choice(10_000, 200, replace=False)] + 0.02 * rng.normal(size=(200, 256))
    )
    got_i, got_s = idx.search(q, 10)
    # brute force, the oracle: on the rows as every index rounds them (kse.frontend.exact)
    sims = unit_grid(q).astype(np.float64) @ unit_grid(db).T.astype(np.float64)
    want = np.argsort(-sims, axis=1, kind="stable")[:, :10]
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got_i, want, strict=True)])
    assert recall >= 0.9, recall
    # the similarities are exact for what is returned (re-ranked on the float rows)
    np.testing.assert_array_equal(got_s, np.take_along_axis(sims, got_i, 1))
    assert np.all(np.diff(got_s, axis=1) <= 0)


def test_ivf_small_map_and_fallback(tmp_path: Path, rng: np.random.Generator) -> None:
    db = _clustered(rng, 300, d=32, k=5)
    root, meta = _folder(tmp_path, db, IvfConfig())  # auto: few references -> IVF-Flat
    assert meta["global"]["ann"]["codes"] == "flat"
    idx = IvfIndex(root, meta["global"]["ann"], nprobe=1)
    exact = GlobalIndex(db, backend="numpy")
    q = db[:20]
    i, _ = idx.search(q, 300)  # more than one cell holds: searched exactly
    np.testing.assert_array_equal(i, exact.search(q, 300)[0])
    assert idx.search(q[0], 5)[0].shape == (1, 5)
    with pytest.raises(ValueError, match="queries must have shape"):
        idx.search(np.zeros((2, 7)), 3)


def test_backend_choice_and_errors(tmp_path: Path, rng: np.random.Generator) -> None:
    db = _clustered(rng, 200, d=16, k=3)
    np.save(tmp_path / "global.npy", db)
    meta: dict = {"global": {"kind": "user", "dim": 16}}
    assert isinstance(open_global_index(tmp_path, meta, "auto"), GlobalIndex)
    with pytest.raises(ValueError, match="kse index --backend faiss-ivf"):
        open_global_index(tmp_path, meta, "faiss-ivf")
    with pytest.raises(ValueError, match="backend: must be one of"):
        open_global_index(tmp_path, meta, "annoy")
    meta["global"]["ann"] = {"kind": "faiss-ivf", "file": "gone.faiss", "nprobe": 4, "rerank": 4}
    with pytest.raises(FileNotFoundError, match="gone.faiss"):
        open_global_index(tmp_path, meta, "faiss-ivf")
    assert isinstance(open_global_index(tmp_path, meta, "numpy"), GlobalIndex)
    with pytest.raises(ValueError, match="codes"):
        IvfConfig(codes="hnsw")
    with pytest.raises(ValueError, match="nprobe"):
        IvfConfig(nprobe=0)
