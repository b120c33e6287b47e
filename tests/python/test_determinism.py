# SPDX-License-Identifier: Apache-2.0
"""Same inputs, same bits: the front end's products are exact (kse.frontend.exact), so they do
not depend on the BLAS thread count, on batching, or on the machine.

The oracle is integer arithmetic: on the grid 2^-b every value is an integer numerator over
2^b, so a distance or a dot product is an int64 sum that no rounding touches. Each float32
result must equal it exactly, under one BLAS thread and under two (threadpoolctl), for one row
and for a block.
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from kse.frontend.exact import (
    GLOBAL_BITS,
    LOCAL_BITS,
    dists_exact_ok,
    dots_exact_ok,
    max_sq_norm,
    on_grid,
    to_grid,
)
from kse.frontend.features import Features
from kse.frontend.matching import ExactMatchWarning, MnnRatioMatcher, _sq_dists
from kse.frontend.retrieval import GlobalIndex, Vlad, VladConfig, unit_grid

THREADS = (1, 2)


def _unit_grid_rows(rng: np.random.Generator, n: int, d: int, bits: int = LOCAL_BITS) -> np.ndarray:
    """Non-negative unit rows (RootSIFT-like) rounded to the grid 2^-bits."""
    x = np.sqrt(rng.dirichlet(np.full(d, 0.3), size=n))
    return to_grid(x, bits)


def _feat(desc: np.ndarray) -> Features:
    n = len(desc)
    kp = np.stack([np.arange(n) % 640, np.arange(n) // 640], 1)
    return Features(kp, np.ones(n), desc, (640, 480))


def test_grid_rounding_is_exact_and_idempotent(rng: np.random.Generator) -> None:
    x = rng.normal(size=(50, 7)).astype(np.float32)
    g = to_grid(x, 9)
    np.testing.assert_array_equal(g * 512, np.round(x.astype(np.float64) * 512))
    assert on_grid(g, 9) and not on_grid(x, 9) and on_grid(g, 10)
    np.testing.assert_array_equal(to_grid(g, 9), g)
    assert not on_grid(np.array([np.nan, 0.5], np.float32), 9)
    assert not on_grid(np.array([np.inf], np.float32), 9)
    assert max_sq_norm(np.zeros((0, 3))) == 0.0
    np.testing.assert_allclose(max_sq_norm(x), (x.astype(np.float64) ** 2).sum(1).max())
    # the bounds: unit rows on 2^-9 are within them, rows of norm 5 are not
    assert dists_exact_ok(1.0, 1.0, 9) and dists_exact_ok(16.0, 16.0, 9)
    assert not dists_exact_ok(25.0, 25.0, 9)
    assert dots_exact_ok(1.0, 1.0, 11, 11) and not dots_exact_ok(64.0, 64.0, 11, 11)


@pytest.mark.parametrize("threads", THREADS)
def test_squared_distances_equal_integer_arithmetic(rng: np.random.Generator, threads: int) -> None:
    """1,500 x 1,200 RootSIFT-like rows: big enough that OpenBLAS splits the product over
    threads and blocks; every float32 distance equals the int64 one."""
    a, b = _unit_grid_rows(rng, 1500, 128), _unit_grid_rows(rng, 1200, 128)
    ia, ib = (np.rint(v * 512).astype(np.int64) for v in (a, b))
    want = (ia * ia).sum(1)[:, None] + (ib * ib).sum(1)[None, :] - 2 * ia @ ib.T
    with threadpool_limits(threads):
        got = _sq_dists(a, b)
        one_row = _sq_dists(a[7:8], b)  # a GEMV, not a GEMM
    np.testing.assert_array_equal(got * 2.0**18, want.astype(np.float64))
    np.testing.assert_array_equal(one_row, got[7:8])


def test_matches_do_not_depend_on_threads_or_batching(rng: np.random.Generator) -> None:
    """The matcher at one and two BLAS threads, per pair and batched (match_many), on
    RootSIFT-like descriptors with planted correspondences: the same idx_q, idx_r and scores,
    bit for bit, and the scores equal the ratio test computed from the integer distances."""
    ref = [_unit_grid_rows(rng, 1200, 128) for _ in range(3)]
    q = ref[1][rng.permutation(1200)[:900]] + rng.normal(0, 0.02, (900, 128))
    q = to_grid(np.abs(q) / np.linalg.norm(q, axis=1, keepdims=True), LOCAL_BITS)
    fq, fr = _feat(q), [_feat(r) for r in ref]
    runs = []
    for threads in THREADS:
        with threadpool_limits(threads):
            m = MnnRatioMatcher()
            runs.append([m.match(fq, r) for r in fr])
            runs.append(m.match_many(fq, fr))
    for run in runs[1:]:
        for a, b in zip(run, runs[0], strict=True):
            for k in ("idx_q", "idx_r", "scores"):
                np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    got = runs[0][1]
    assert len(got) > 300
    iq, ir = np.rint(q * 512).astype(np.int64), np.rint(ref[1] * 512).astype(np.int64)
    d2 = (iq * iq).sum(1)[:, None] + (ir * ir).sum(1)[None, :] - 2 * iq @ ir.T
    two = np.sort(d2, axis=1)[:, :2]
    ratio = np.sqrt(two[:, 0] / two[:, 1])
    np.testing.assert_array_equal(got.idx_r, np.argmin(d2, axis=1)[got.idx_q])
    want = np.clip(1 - ratio[got.idx_q] / 0.8, 0, 1)
    np.testing.assert_allclose(got.scores, want, rtol=0, atol=1e-6)  # float32 sqrt / divide


def test_off_grid_descriptors_are_rounded_and_large_ones_warn(rng: np.random.Generator) -> None:
    """A plug-in's unit descriptors are matched on the grid (the same matches as rounding them
    first); descriptors too large for it warn once and are matched as they are."""
    d = np.sqrt(rng.dirichlet(np.full(64, 0.3), size=300)).astype(np.float32)
    q = d[:200] + rng.normal(0, 0.01, (200, 64)).astype(np.float32)
    m = MnnRatioMatcher()
    a = m.match(_feat(q), _feat(d))
    b = m.match(_feat(to_grid(q, LOCAL_BITS)), _feat(to_grid(d, LOCAL_BITS)))
    for k in ("idx_q", "idx_r", "scores"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    big = _feat(d * 10)
    with pytest.warns(ExactMatchWarning, match="too large for exact distances"):
        m.match(big, big)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(m.match(big, big)) == 300  # warned once per matcher; itself: all match


def test_vlad_and_retrieval_are_exact_for_one_image_or_a_batch(rng: np.random.Generator) -> None:
    """Global descriptors of a batch equal those of each image alone, under one and two BLAS
    threads; the similarities equal the integer dot products on the grid 2^-11."""
    sets = [_unit_grid_rows(rng, 150, 32) for _ in range(40)]
    with threadpool_limits(1):
        vlad = Vlad.fit(sets, VladConfig(n_clusters=8, pca_dim=16, seed=3))
    raw = np.stack([vlad.encode_raw(s) for s in sets])
    for threads in THREADS:
        with threadpool_limits(threads):
            batch = vlad.project(raw)
            single = np.stack([vlad.project(r) for r in raw])
        np.testing.assert_array_equal(batch, single)
    assert on_grid(batch, GLOBAL_BITS)
    np.testing.assert_array_equal(unit_grid(batch), batch)  # idempotent
    index = GlobalIndex(batch, backend="numpy")
    ib = np.rint(batch * 2048).astype(np.int64)
    want = (ib @ ib.T).astype(np.float64) / 2.0**22
    for threads in THREADS:
        with threadpool_limits(threads):
            idx, sims = index.search(batch, 5)
            one = [index.search(b, 5) for b in batch]
        np.testing.assert_array_equal(sims, np.take_along_axis(want, idx, 1))
        np.testing.assert_array_equal(idx, np.concatenate([o[0] for o in one]))
    faiss = pytest.importorskip("faiss")  # in the test extra: always there under make test
    assert faiss is not None
    fidx, fs = GlobalIndex(batch, backend="faiss").search(batch, 5)
    np.testing.assert_array_equal(fs, sims)
