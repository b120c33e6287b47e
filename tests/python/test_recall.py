# SPDX-License-Identifier: Apache-2.0
"""Recall@N (kse.frontend.recall) against a brute-force count over all candidate distances."""

from __future__ import annotations

import numpy as np
import pytest

from kse.frontend.recall import format_recall, recall_at_n, recall_at_n_xy, rerank_by_inliers


def _brute(cand: np.ndarray, ref: np.ndarray, q: np.ndarray, n: int, thr: float) -> float:
    hits = 0
    for i in range(len(q)):
        rows = [r for r in cand[i, :n] if r >= 0]
        d = [float(np.hypot(*(ref[r] - q[i]))) for r in rows]
        hits += any(x <= thr for x in d)
    return hits / len(q)


def test_recall_matches_brute_force(rng: np.random.Generator) -> None:
    ref = rng.uniform(0, 400, (300, 2))
    q = rng.uniform(-50, 450, (120, 2))  # some queries far from every reference
    cand = np.stack([rng.permutation(300)[:20] for _ in range(120)])
    # plant near references at random ranks so recall is neither 0 nor 1
    near = np.argsort(np.hypot(*(ref[None] - q[:, None]).transpose(2, 0, 1)), axis=1)[:, 0]
    for i in range(0, 120, 2):
        cand[i, rng.integers(0, 20)] = near[i]
    cand[::7, 15:] = -1  # fewer candidates for some queries
    rec = recall_at_n(cand, ref, q)
    assert rec["n_queries"] == 120 and rec["n_candidates"] == 20
    for thr in (25.0, 10.0):
        for n in (1, 5, 10, 20):
            want = _brute(cand, ref, q, n, thr)
            assert rec["recall"][f"{thr:g}"][str(n)] == pytest.approx(want, abs=1e-12)
        d_all = np.hypot(*(ref[None] - q[:, None]).transpose(2, 0, 1))
        assert rec["no_positive"][f"{thr:g}"] == int(np.sum(~np.any(d_all <= thr, axis=1)))
    r25 = rec["recall"]["25"]
    assert r25["1"] <= r25["5"] <= r25["10"] <= r25["20"]
    assert 0 < r25["1"] < 1


def test_recall_undefined_beyond_the_candidates_and_checks() -> None:
    ref = np.array([[0.0, 0.0], [100.0, 0.0]])
    q = np.array([[3.0, 4.0], [60.0, 0.0]])
    cand = np.array([[1, 0], [0, -1]])
    rec = recall_at_n(cand, ref, q, thresholds_m=(5.0,))
    assert rec["recall"]["5"] == {"1": 0.0, "5": None, "10": None, "20": None}
    rec2 = recall_at_n(cand, ref, q, ns=(1, 2), thresholds_m=(5.0,))
    assert rec2["recall"]["5"] == {"1": 0.0, "2": 0.5}  # (3, 4) is exactly 5 m: inside
    assert rec2["no_positive"]["5"] == 1  # the second query has nothing within 5 m
    assert "R@1/2 5 m 0.00/0.50" in format_recall(rec2)
    with pytest.raises(ValueError, match="cand_ref rows"):
        recall_at_n(np.array([[2, 0], [0, 0]]), ref, q)
    with pytest.raises(ValueError, match="query_xy"):
        recall_at_n(cand, ref, q[:1])
    with pytest.raises(ValueError, match="thresholds"):
        recall_at_n(cand, ref, q, thresholds_m=(0.0,))


def test_rerank_by_inliers_keeps_retrieval_order_on_ties() -> None:
    cand = np.array([[4, 2, 7, -1], [1, 3, 5, 6]])
    inl = np.array([[10, 30, 10, -1], [-1, -1, 12, -1]])
    out = rerank_by_inliers(cand, inl)
    np.testing.assert_array_equal(out, [[2, 4, 7, -1], [5, 1, 3, 6]])


def test_recall_from_candidate_positions_equals_recall_from_rows() -> None:
    """recall_at_n_xy (candidates given by position, as the simulator's datasets store them)
    gives what recall_at_n gives for the same candidates given as reference rows."""
    rng = np.random.default_rng(7)
    ref = rng.uniform(0, 300, (400, 2))
    q = ref[rng.integers(0, 400, 60)] + rng.normal(0, 12, (60, 2))
    rows = rng.integers(-1, 400, (60, 10))
    xy = np.where(rows[..., None] >= 0, ref[np.maximum(rows, 0)], np.nan)
    assert recall_at_n_xy(xy, ref, q) == recall_at_n(rows, ref, q)
    with pytest.raises(ValueError, match="cand_xy"):
        recall_at_n_xy(xy[..., 0], ref, q)
