# SPDX-License-Identifier: Apache-2.0
"""Why queries got no fix, in one line (``kse match``, ``kse localize``; docs/frontend.md,
"No fix: why"): the image size, the keypoints per image, the verified inliers of the best
candidates against ``--min-inliers``, why the fix decision (kse.frontend.verify.FixRule) turned
them down -- too few inliers for a distinct place, or another place matched nearly as well --
and the flag to try. The same as a dict for ``match_summary.json`` / ``summary.json``
(``no_fix_diagnosis``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kse.frontend.verify import FixRule, decide_fix

__all__ = ["MANY_NO_FIX", "REFERENCE_SAMPLE", "no_fix_diagnosis"]

# A traversal is diagnosed when at least this share of its queries got no fix (or all did).
MANY_NO_FIX = 0.5
# Reference images whose keypoints are counted (the best candidates of the no-fix queries,
# evenly spaced among them): enough for a median, few enough to read quickly from any index.
REFERENCE_SAMPLE = 64


def _median(a: Sequence[int] | np.ndarray) -> float | None:
    a = np.asarray(a, np.float64)
    return float(np.median(a)) if a.size else None


def _sizes(res: Any, sel: np.ndarray) -> tuple[list[int], str]:
    """(median [W, H], the text: one size or the range) of the selected queries' images."""
    wh = np.asarray(res.image_size, np.int64)[sel].reshape(-1, 2)
    med = [int(v) for v in np.median(wh, axis=0)]
    lo, hi = wh.min(axis=0), wh.max(axis=0)
    if (lo == hi).all():
        return med, f"images {lo[0]}x{lo[1]} px"
    return med, f"images {lo[0]}x{lo[1]} to {hi[0]}x{hi[1]} px (median {med[0]}x{med[1]})"


def _best_references(res: Any, sel: np.ndarray) -> np.ndarray:
    """Index rows of the best candidate (most inliers) of each selected query, where known."""
    cand, inl = np.asarray(res.cand_ref), np.asarray(res.cand_inliers)
    if cand.ndim != 2 or cand.shape[1] == 0:
        return np.zeros(0, np.int64)
    rows = cand[sel, np.argmax(inl[sel], axis=1)] if sel.size else np.zeros(0, np.int64)
    return np.unique(rows[rows >= 0])


def _reference_keypoints(index: Any, rows: np.ndarray) -> list[int]:
    if rows.size > REFERENCE_SAMPLE:
        rows = rows[np.linspace(0, rows.size - 1, REFERENCE_SAMPLE).round().astype(np.int64)]
    return [len(index.features(int(j)).keypoints) for j in rows]


def _decisions(index: Any, res: Any, sel: np.ndarray, min_inliers: int, rule: FixRule) -> Any:
    """The fix decisions (kse.frontend.verify.decide_fix) of the selected queries, recomputed
    from their candidates' inliers and reference positions (as the run made them: the same
    ``other_inliers``); [] where the results keep no candidates (hloc's) or the index no
    reference positions."""
    cand, inl = np.asarray(res.cand_ref), np.asarray(res.cand_inliers)
    refs = getattr(index, "refs", None)
    if cand.ndim != 2 or cand.shape[1] == 0 or not sel.size or refs is None:
        return []
    ref_xy = np.asarray(refs.xy, np.float64)
    out = []
    for i in sel:
        xy = np.where((cand[i] >= 0)[:, None], ref_xy[np.clip(cand[i], 0, None)], np.nan)
        out.append(decide_fix(np.maximum(inl[i], 0), xy, min_inliers, rule))
    return out


def _rule_part(ds: Any, min_inliers: int, rule: FixRule) -> tuple[dict[str, Any], str | None]:
    """The decision's statistics of the no-fix queries (dict entries, text or None)."""
    few = sum(d.why == "few" for d in ds)
    amb = sum(d.why == "ambiguous" for d in ds)
    other = [d.other for d in ds]
    entry = {
        "fix_rule": rule.config(),
        "distinct_floor": rule.floor(min_inliers) if rule.kind == "distinct" else None,
        "other_place_inliers_median": _median(other),
        "below_floor": few if ds else None,
        "ambiguous": amb if ds else None,
    }
    if not ds or rule.kind != "distinct":
        return entry, None
    text = (
        f"a distinct place needs >= {rule.floor(min_inliers)} and {rule.ratio:g}x the best "
        f"other place's (> {rule.separation_m:g} m away; median {_median(other):g}): {few} "
        f"below that, {amb} rivalled by another place"
    )
    if len(ds) > few + amb:  # e.g. turned down later by kse localize's location prior
        text += f", {len(ds) - few - amb} passing it"
    return entry, text


def _try(best: np.ndarray, min_inliers: int, verified: bool) -> str:
    """The flag to try, from the best candidates' inlier counts."""
    if best.size == 0 or int(best.max()) == 0:
        if verified:
            return (
                "no candidate has a single verified match: are the queries inside the mapped "
                "area? (--verify none shows the raw matches; --top-n 50 looks further)"
            )
        return "no candidate has a single match: are the queries inside the mapped area?"
    k = max(1, int(np.median(best)))
    if int(best.max()) < min_inliers and k < min_inliers:
        return (
            f"try --min-inliers {k} (about half of them would get a fix; weaker fixes are "
            "more often wrong: check them against GPS)"
        )
    return "try --top-n 50 (more candidates per query)"


def no_fix_diagnosis(
    index: Any,
    res: Any,
    min_inliers: int,
    verified: bool = True,
    query_keypoints: Sequence[int] | None = None,
    many: float = MANY_NO_FIX,
    fix_rule: FixRule | None = None,
) -> dict[str, Any] | None:
    """The diagnosis of a traversal's no-fix queries (kse.frontend.QueryResults ``res``
    against ``index``, a kse.frontend.ReferenceIndex), or None when fewer than ``many`` of its
    queries got no fix. ``min_inliers``: the threshold the run used; ``verified``: whether the
    counts are verified inliers (else raw matches, ``--verify none``); ``query_keypoints``:
    the keypoints detected per query image where known; ``fix_rule``: the decision the run used
    (default ``FixRule()``, as kse.frontend.localize_images). ``line`` holds the one-line
    text."""
    if not 0.0 < many <= 1.0:
        raise ValueError(f"many: must be in (0, 1], got {many}")
    if min_inliers < 0:
        raise ValueError(f"min_inliers: must be >= 0, got {min_inliers}")
    ref = np.asarray(res.ref)
    n, sel = len(ref), np.flatnonzero(ref < 0)
    if n == 0 or sel.size == 0 or sel.size < many * n:
        return None
    size, size_text = _sizes(res, sel)
    kq = _median(list(query_keypoints or []))
    kr = _median(_reference_keypoints(index, _best_references(res, sel)))
    inl = np.asarray(res.n_inliers, np.int64)[sel]
    best = inl[inl >= 0]
    unit = "verified inliers" if verified else "raw matches"
    head = f"no fix for any of the {n} queries" if sel.size == n else (
        f"no fix for {sel.size} of the {n} queries"
    )  # fmt: skip
    kp = [f"{v:.0f} ({who})" for v, who in ((kq, "queries"), (kr, "their best references"))
          if v is not None]  # fmt: skip
    parts = [size_text]
    if kp:
        parts.append("keypoints per image median " + ", ".join(kp))
    rule = fix_rule if fix_rule is not None else FixRule()
    why, why_text = _rule_part(_decisions(index, res, sel, min_inliers, rule), min_inliers, rule)
    if why_text is not None:
        parts.append(why_text)
    if best.size:
        parts.append(
            f"{unit} of the best candidate median {float(np.median(best)):g}, max "
            f"{int(best.max())} against --min-inliers {min_inliers}"
        )
    else:
        parts.append(f"no candidate was matched (--min-inliers {min_inliers})")
    hint = _try(best, min_inliers, verified)
    return {
        "n_queries": n,
        "no_fix": int(sel.size),
        "image_size_median": size,
        "keypoints_query_median": kq,
        "keypoints_reference_median": kr,
        "best_inliers_median": float(np.median(best)) if best.size else None,
        "best_inliers_max": int(best.max()) if best.size else None,
        "inliers_kind": "verified" if verified else "raw",
        "min_inliers": int(min_inliers),
        **why,
        "try": hint,
        "line": f"{head}: {'; '.join(parts)}: {hint}",
    }
