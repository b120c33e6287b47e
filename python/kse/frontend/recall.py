# SPDX-License-Identifier: Apache-2.0
"""Recall@N of place recognition, as VPR benchmarks report it (docs/frontend.md).

A query is **recalled at N** when any of its top-N retrieved references lies within the
threshold (25 m, and 10 m) of the query's true position. The references within the threshold
(the query's *positives*) come from a KD-tree over the reference positions
(``scipy.spatial.cKDTree.query_ball_point``, distance <= threshold), as VPR-methods-evaluation
takes them from a radius search. The denominator is **every** query: a query with no reference
within the threshold at all cannot be recalled and counts as a miss, as VPR-methods-evaluation
divides by the number of queries (MSLS's own loader instead drops such queries beforehand);
how many there are is reported beside the recall (``no_positive``), so the other convention is
one division away. Recall@N for an N larger than the candidates kept is not defined (None):
kse retrieves ``--top-n`` candidates (10 by default), so Recall@20 needs ``--top-n 20``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "RECALL_NS",
    "RECALL_THRESHOLDS_M",
    "format_recall",
    "recall_at_n",
    "recall_at_n_xy",
    "rerank_by_inliers",
]

RECALL_NS = (1, 5, 10, 20)
RECALL_THRESHOLDS_M = (25.0, 10.0)


def _check(cand_ref: Any, ref_xy: Any, query_xy: Any) -> tuple[np.ndarray, ...]:
    cand = np.asarray(cand_ref)
    ref = np.asarray(ref_xy, np.float64)
    q = np.asarray(query_xy, np.float64)
    if cand.ndim != 2 or not np.issubdtype(cand.dtype, np.integer):
        raise ValueError(f"cand_ref must be (Q, n) integer rows, got {cand.shape} {cand.dtype}")
    if ref.ndim != 2 or ref.shape[1] != 2 or not np.all(np.isfinite(ref)):
        raise ValueError(f"ref_xy must be (R, 2) finite metres, got {ref.shape}")
    if q.shape != (len(cand), 2) or not np.all(np.isfinite(q)):
        raise ValueError(f"query_xy must be ({len(cand)}, 2) finite metres, got {q.shape}")
    if cand.size and (cand.max() >= len(ref) or cand.min() < -1):
        raise ValueError(f"cand_ref rows must lie in [-1, {len(ref) - 1}] (-1: none)")
    return cand.astype(np.int64), ref, q


def rerank_by_inliers(cand_ref: Any, cand_inliers: Any) -> np.ndarray:
    """The candidates re-ranked by verified inliers (most first; ties keep the retrieval
    order), as kse picks its fix; -1 rows (no candidate) stay last."""
    cand = np.asarray(cand_ref, np.int64)
    inl = np.asarray(cand_inliers, np.int64)
    if inl.shape != cand.shape:
        raise ValueError(f"cand_inliers must be {cand.shape}, got {inl.shape}")
    key = np.where(cand >= 0, -inl, np.iinfo(np.int64).max)
    order = np.argsort(key, axis=1, kind="stable")
    return np.take_along_axis(cand, order, axis=1)


def recall_at_n(
    cand_ref: Any,
    ref_xy: Any,
    query_xy: Any,
    ns: tuple[int, ...] = RECALL_NS,
    thresholds_m: tuple[float, ...] = RECALL_THRESHOLDS_M,
) -> dict[str, Any]:
    """Recall@N (module doc) of ranked candidates ``cand_ref`` (Q, n) -- rows into ``ref_xy``
    (R, 2), -1 where there is none -- for queries at ``query_xy`` (Q, 2), in one frame (metres).

    Returns ``{"n_queries", "n_candidates", "recall": {"25": {"1": r, "5": r, ...}, ...},
    "no_positive": {"25": k, ...}}`` (threshold keys as ``f"{t:g}"``; r in [0, 1], None where N
    exceeds the candidates or there are no queries)."""
    from scipy.spatial import cKDTree

    cand, ref, q = _check(cand_ref, ref_xy, query_xy)
    n_q, n_c = cand.shape
    tree = cKDTree(ref) if len(ref) else None
    recall: dict[str, dict[str, float | None]] = {}
    no_positive: dict[str, int] = {}
    for thr in thresholds_m:
        if not thr > 0:
            raise ValueError(f"thresholds must be > 0 metres, got {thr}")
        positives = tree.query_ball_point(q, r=float(thr)) if tree is not None else [[]] * n_q
        first = np.full(n_q, n_c, np.int64)  # rank of the first positive among the candidates
        for i, pos in enumerate(positives):
            hit = np.flatnonzero(np.isin(cand[i], np.asarray(pos, np.int64)) & (cand[i] >= 0))
            if len(hit):
                first[i] = hit[0]
        key = f"{thr:g}"
        no_positive[key] = int(sum(len(p) == 0 for p in positives))
        recall[key] = {
            str(n): (float(np.mean(first < n)) if n <= n_c and n_q else None) for n in ns
        }
    return {"n_queries": n_q, "n_candidates": n_c, "recall": recall, "no_positive": no_positive}


def recall_at_n_xy(
    cand_xy: Any,
    ref_xy: Any,
    query_xy: Any,
    ns: tuple[int, ...] = RECALL_NS,
    thresholds_m: tuple[float, ...] = RECALL_THRESHOLDS_M,
) -> dict[str, Any]:
    """recall_at_n for candidates given by their positions ``cand_xy`` (Q, n, 2), NaN rows where
    there is none (the kse dataset's ``cand_xy``; each a position of ``ref_xy``): a candidate is
    a positive when it lies within the threshold, and the positives of every query come from the
    same KD-tree over the references, so ``no_positive`` is unchanged."""
    c = np.asarray(cand_xy, np.float64)
    ref = np.asarray(ref_xy, np.float64)
    if c.ndim != 3 or c.shape[2] != 2:
        raise ValueError(f"cand_xy must have shape (Q, n, 2), got {c.shape}")
    flat = c.reshape(-1, 2)
    valid = np.all(np.isfinite(flat), axis=1)
    rows = np.full(len(flat), -1, np.int64)
    rows[valid] = len(ref) + np.arange(int(valid.sum()))
    ext = np.concatenate([ref.reshape(-1, 2), flat[valid]])
    return recall_at_n(rows.reshape(c.shape[:2]), ext, query_xy, ns, thresholds_m)


def format_recall(rec: dict[str, Any]) -> str:
    """``R@1/5/10 25 m: 0.91/0.96/0.98, 10 m: ...`` (the defined N only)."""
    parts = []
    for thr, by_n in rec["recall"].items():
        ok = {n: v for n, v in by_n.items() if v is not None}
        if ok:
            parts.append(f"{thr} m {'/'.join(f'{v:.2f}' for v in ok.values())}")
    ns = next((list(k for k, v in b.items() if v is not None) for b in rec["recall"].values()), [])
    return f"R@{'/'.join(ns)} " + ", ".join(parts) if parts else "R@N -"
