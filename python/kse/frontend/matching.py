# SPDX-License-Identifier: Apache-2.0
"""Keypoint matching: the Matcher interface and the built-in mutual-nearest-neighbour matcher
with Lowe's ratio test.

Score of a match (documented, in [0, 1]): with d1 < d2 the Euclidean distances from the query
descriptor to its nearest and second-nearest reference descriptors and r the ratio threshold,
``score = 1 - (d1 / d2) / r``. It is 0 at the ratio-test boundary (d1 = r d2, rejected) and 1
for a match with d1 = 0 that no other descriptor comes close to. Higher is more distinctive.

Determinism: the distances are exact (kse.frontend.exact). Descriptors are taken on the grid
2^-9 (the built-in SIFT extractor writes them there; others are rounded onto it, at most 2^-10
per value), where every squared distance of rows with norm up to 4 is computed exactly by any
BLAS: the matches and scores are then the same bits on any machine, thread count and batch.
Descriptors with larger norms cannot be made exact on that grid: their products run on a BLAS
pool pinned to one thread (the same on one machine, with a one-time ExactMatchWarning).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from kse.frontend.exact import LOCAL_BITS, dists_exact_ok, max_sq_norm, on_grid, to_grid
from kse.frontend.features import Features

__all__ = [
    "Matches",
    "Matcher",
    "MnnRatioMatcher",
    "CallableMatcher",
    "ExactMatchWarning",
    "match_all",
]


class ExactMatchWarning(UserWarning):
    """Descriptors too large for exact distances on the matcher's grid: BLAS pinned instead."""


@dataclass
class Matches:
    """Index pairs into the query and reference keypoints, with scores in [0, 1]."""

    idx_q: np.ndarray  # (M,) int64
    idx_r: np.ndarray  # (M,) int64
    scores: np.ndarray  # (M,) float32

    def __len__(self) -> int:
        return len(self.idx_q)

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


@runtime_checkable
class Matcher(Protocol):
    """What the front end needs from a matcher (SuperGlue, LightGlue, ... plug in here). A
    matcher may also define ``match_many(query, references) -> list[Matches]``, equal to one
    ``match`` per reference; the front end uses it where present (``match_all``)."""

    name: str

    def config(self) -> dict[str, Any]: ...

    def match(self, query: Features, reference: Features) -> Matches:
        """Matches between two images' features; scores must lie in [0, 1]."""
        ...


def match_all(matcher: Matcher, query: Features, references: Sequence[Features]) -> list[Matches]:
    """The matches of the query with each reference, in order: the matcher's ``match_many``
    where it has one (it must equal the per-pair calls), else one ``match`` per reference."""
    many = getattr(matcher, "match_many", None)
    if many is not None:
        return list(many(query, references))
    return [matcher.match(query, r) for r in references]


def grid_descriptors(f: Features) -> tuple[np.ndarray, float]:
    """f's descriptors on the grid 2^-LOCAL_BITS (the same array when they are on it already,
    as the built-in SIFT extractor writes them) and their largest squared row norm; descriptors
    too large for exact distances on that grid are returned as they are. Kept on f
    while f.descriptors is the same array, so that a reference matched against many queries
    is checked once."""
    d = f.descriptors
    cached = getattr(f, "_kse_grid", None)
    if cached is not None and cached[0] is d:
        return cached[1], cached[2]
    g = d if on_grid(d, LOCAL_BITS) else to_grid(d, LOCAL_BITS)
    n = max_sq_norm(g)
    if g is not d and not dists_exact_ok(n, n, LOCAL_BITS):
        g = d  # too large to be exact on the grid: rounding would only perturb them
    f._kse_grid = (d, g, n)  # type: ignore[attr-defined]
    return g, n


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances |a_i|^2 + |b_j|^2 - 2 a_i.b_j, clamped at 0. The product is
    taken as (-2a) b^T: scaling by a power of two is exact (no overflow here; in the subnormal
    range at most one unit in the last place), and it spares a pass over the block."""
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] + (-2.0 * a) @ b.T
    return np.maximum(d, 0.0)


def _sq_dists_into(
    a_m2: np.ndarray, na: np.ndarray, b: np.ndarray, gram: np.ndarray, out: np.ndarray
) -> np.ndarray:
    """``_sq_dists(a, b)`` before its clamp at 0, from ``a_m2`` = -2 a and the squared norms
    ``na`` of a, written into the buffers gram and out (C-contiguous, shape (len(a), len(b))):
    the same float32 operations on the same operands in the same order (one BLAS product
    (-2a) b^T, na + nb, plus the product), so the same values bit for bit. The clamp is left to
    the few values selected (it is monotone: it commutes with minima)."""
    np.matmul(a_m2, b.T, out=gram)
    np.add(na[:, None], (b * b).sum(1)[None, :], out=out)
    return np.add(out, gram, out=out)


def _fast_select_ok(d: np.ndarray) -> bool:
    """Whether no squared distance of these descriptors can be NaN or overflow float32 (finite
    and |x| small enough: every term of _sq_dists stays below 4 D max|x|^2 < 1e38), the case
    where _select_fast is exact."""
    if d.size == 0:
        return True
    m = max(float(d.max()), -float(d.min()))  # max |x| without a copy; NaN propagates
    return bool(np.isfinite(m)) and 4.0 * d.shape[1] * m * m < 1e38


def _mutual(
    d2: np.ndarray, nn: np.ndarray, best: np.ndarray, other: np.ndarray, keep: np.ndarray
) -> np.ndarray:
    """keep & (argmin(max(d2, 0), axis=0)[nn] == rows) without the column argmin. ``best`` =
    max(d2[i, nn[i]], 0) and ``other`` = the clamped column minima over the rows whose nearest
    is another column. The first row holding column c's minimum is then the first of the rows
    with nn = c and the least ``best`` when that least ``best`` is below other[c], and one of
    the other rows when it is above; on equality (a tie across the two sets, rare) the
    column's argmin decides."""
    n = len(d2)
    order = np.lexsort((np.arange(n), best, nn))  # by column, then distance, then row
    head = np.ones(n, bool)
    head[1:] = nn[order[1:]] != nn[order[:-1]]
    first = np.full(d2.shape[1], -1, np.int64)  # the first row holding each column's minimum
    first[nn[order[head]]] = order[head]
    cols = nn[order[head]]
    gap = other[cols] - best[order[head]]
    first[cols[gap < 0]] = -1
    for c in cols[gap == 0]:
        first[c] = int(np.argmin(np.maximum(d2[:, c], 0.0)))
    return keep & (first[nn] == np.arange(n))


class MnnRatioMatcher:
    """Mutual nearest neighbours in descriptor space plus Lowe's ratio test d1 < ratio * d2
    (query side). A reference with fewer than two descriptors yields no matches (the ratio is
    undefined). Score: see the module docstring."""

    name = "mnn-ratio"

    def __init__(self, ratio: float = 0.8, mutual: bool = True) -> None:
        if not 0.0 < ratio <= 1.0:
            raise ValueError(f"ratio must lie in (0, 1], got {ratio}")
        self.ratio = float(ratio)
        self.mutual = bool(mutual)
        self._warned = False

    def config(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "ratio": self.ratio,
            "mutual": self.mutual,
            "grid_bits": LOCAL_BITS,
        }

    def __repr__(self) -> str:
        return f"MnnRatioMatcher(ratio={self.ratio}, mutual={self.mutual})"

    def _pool(self, nq: float, nr: float) -> AbstractContextManager[Any]:
        """No limit where the distances are exact; else the BLAS pool pinned to one thread."""
        if dists_exact_ok(nq, nr, LOCAL_BITS):
            return nullcontext()
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"matching: descriptor rows of squared norm up to {max(nq, nr):.3g} are too "
                f"large for exact distances on the grid 2^-{LOCAL_BITS} (at most "
                f"{2.0 ** (22 - 2 * LOCAL_BITS):g}); normalise them to unit rows for results "
                "that do not depend on the machine. Their products now run on one BLAS thread.",
                ExactMatchWarning,
                stacklevel=3,
            )
        from threadpoolctl import threadpool_limits

        return threadpool_limits(1)

    def match(self, query: Features, reference: Features) -> Matches:
        if query.descriptors.shape[1] != reference.descriptors.shape[1]:
            raise ValueError(
                f"descriptor sizes differ: query {query.descriptors.shape[1]}, "
                f"reference {reference.descriptors.shape[1]}"
            )
        if len(query) == 0 or len(reference) < 2:
            return Matches.empty()
        (dq, nq), (dr, nr) = grid_descriptors(query), grid_descriptors(reference)
        with self._pool(nq, nr):
            d2 = _sq_dists(dq, dr)
        two = np.argpartition(d2, 1, axis=1)[:, :2]
        rows = np.arange(len(dq))
        a, b = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
        nn = np.where(a <= b, two[:, 0], two[:, 1])
        d1 = np.sqrt(np.minimum(a, b))
        d2nd = np.sqrt(np.maximum(a, b))
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(d2nd > 0, d1 / d2nd, 1.0)
        keep = q < self.ratio
        if self.mutual:
            back = np.argmin(d2, axis=0)
            keep &= back[nn] == rows
        iq = rows[keep]
        score = np.clip(1.0 - q[keep] / self.ratio, 0.0, 1.0).astype(np.float32)
        return Matches(iq.astype(np.int64), nn[keep].astype(np.int64), score)

    def match_many(self, query: Features, references: Sequence[Features]) -> list[Matches]:
        """``[self.match(query, r) for r in references]`` (the same idx_q, idx_r and scores),
        faster: the query's squared norms and -2 q once, the distance block in buffers reused
        across references, and the two best distances and the mutual check from row and
        column minima instead of a partition and a column argmin (see _select_fast).
        Descriptors that could make a distance NaN or overflow go through ``match``."""
        dq, nq = grid_descriptors(query)
        na = (dq * dq).sum(1)
        dq_m2 = -2.0 * dq
        fast_q = _fast_select_ok(dq)
        width = max((len(r.descriptors) for r in references), default=0)
        gram = np.empty(len(dq) * width, np.float32)
        buf = np.empty(len(dq) * width, np.float32)
        out = []
        for ref in references:
            plain = dq.shape[1] != ref.descriptors.shape[1] or len(dq) == 0 or len(ref) < 2
            if plain:  # error / empty
                out.append(self.match(query, ref))
                continue
            dr, nr = grid_descriptors(ref)
            if not (fast_q and _fast_select_ok(dr)):
                out.append(self.match(query, ref))
                continue
            shape = (len(dq), len(dr))
            with self._pool(nq, nr):
                d2 = _sq_dists_into(
                    dq_m2, na, dr, gram[: dq.shape[0] * shape[1]].reshape(shape),
                    buf[: dq.shape[0] * shape[1]].reshape(shape),
                )  # fmt: skip
            out.append(self._select_fast(d2))
        return out

    def _select_fast(self, d2: np.ndarray) -> Matches:
        """``match``'s selection on a finite distance block d2 not yet clamped at 0 (changed in
        place and restored). The nearest is the row argmin and the second distance the row
        minimum with that entry masked, both clamped: the same two smallest values as
        argpartition's on the clamped block; the nearest's index may differ only on a tie for
        the minimum, where d1 = d2nd and the ratio 1 fails the test (ratio <= 1), so the kept
        matches are the same."""
        rows = np.arange(len(d2))
        nn = np.argmin(d2, axis=1)
        a = d2[rows, nn]
        d2[rows, nn] = np.inf
        b = np.maximum(d2.min(axis=1), 0.0)
        other = np.maximum(d2.min(axis=0), 0.0) if self.mutual else b
        d2[rows, nn] = a
        a = np.maximum(a, 0.0)
        d1, d2nd = np.sqrt(a), np.sqrt(b)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(d2nd > 0, d1 / d2nd, 1.0)
        keep = q < self.ratio
        if self.mutual:
            keep = _mutual(d2, nn, a, other, keep)
        score = np.clip(1.0 - q[keep] / self.ratio, 0.0, 1.0).astype(np.float32)
        return Matches(rows[keep].astype(np.int64), nn[keep].astype(np.int64), score)


class CallableMatcher:
    """Helper for hloc-style matchers that return ``matches0`` (index or -1) and
    ``matching_scores0``: wraps a function (query, reference) -> (matches0, scores0)."""

    name = "callable"

    def __init__(self, fn: Any, name: str = "callable") -> None:
        self._fn = fn
        self.name = name

    def config(self) -> dict[str, Any]:
        return {"name": self.name}

    def match(self, query: Features, reference: Features) -> Matches:
        m0, s0 = self._fn(query, reference)
        m0 = np.asarray(m0, np.int64).reshape(-1)
        s0 = np.asarray(s0, np.float32).reshape(-1)
        if m0.shape != (len(query),) or s0.shape != (len(query),):
            raise ValueError(
                f"matcher must return matches0 and scores0 of shape ({len(query)},), "
                f"got {m0.shape} and {s0.shape}"
            )
        ok = m0 >= 0
        if np.any(m0[ok] >= len(reference)):
            raise ValueError("matches0 indexes past the reference keypoints")
        return Matches(np.flatnonzero(ok), m0[ok], np.clip(s0[ok], 0.0, 1.0))
