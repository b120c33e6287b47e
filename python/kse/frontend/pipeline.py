# SPDX-License-Identifier: Apache-2.0
"""Localising query images against a reference index (the paper's §III-A front end).

For each query image: local features (and keypoint classes), a global descriptor, the top-n
references by cosine, keypoint matching with each, **geometric verification** of each pair
(kse.frontend.verify: USAC/MAGSAC fundamental matrix or homography), and the closest reference
= the one with the most verified inliers (ties: the better retrieval rank), as hloc and
Patch-NetVLAD re-rank. The fix is that reference's GPS position -- or no fix (NaN) when the
best fails the fix decision (kse.frontend.verify.FixRule: at least ``min_inliers`` verified
inliers, or a distinct place -- at least 60 % of them and three times the inliers of any other
place; ``FixRule(kind="count")`` keeps only the first). The stored matches (the rows of
D_kpm) are the verified ones. The results go to the kse dataset format (kse.io.dataset), so
training, experiments and filters run on real drives unchanged. Frames are processed by a pool
of ``jobs`` threads (SIFT, BLAS and USAC release the GIL) with results in input order,
identical to a serial run. Work is checkpointed in chunks: an interrupted run resumes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from kse.frontend.features import Extractor, Features, make_extractor
from kse.frontend.index import ReferenceIndex, ReferenceTable, extract_image
from kse.frontend.manifest import ManifestTraversal
from kse.frontend.matching import Matcher, Matches, MnnRatioMatcher, match_all
from kse.frontend.parallel import ThreadExtractors, check_jobs, default_jobs, ordered_map
from kse.frontend.semantics import LabelSource, NoLabels
from kse.frontend.verify import FixRule, VerifyConfig, decide_fix, verify_matches
from kse.io.atomic import atomic_write, write_json_atomic
from kse.io.dataset import Dataset, Traversal, retrieval_dist_from_cosine

__all__ = [
    "DEFAULT_MIN_INLIERS",
    "PER_MATCH_FIELDS",
    "PER_QUERY_FIELDS",
    "QueryResults",
    "default_jobs",
    "localize_images",
    "match_pair",
    "pair_result",
    "to_traversal",
    "write_dataset",
    "index_extractor",
    "reference_traversals",
    "results_from_hloc",
    "fix_gps_sigma",
]

# The fewest verified inliers for a fix (docs/frontend.md: chosen on rendered drives).
DEFAULT_MIN_INLIERS = 25

# QueryResults' per-query arrays and per-match arrays (the shard files and concat use them)
PER_QUERY_FIELDS = (
    "fix_xy", "ref", "n_kpm", "similarity", "image_size", "n_inliers", "inlier_ratio",
    "cand_ref", "cand_inliers", "cand_sim", "other_inliers",
)  # fmt: skip
PER_MATCH_FIELDS = ("kp_q", "kp_r", "scores", "class_q", "class_r")


@dataclass
class QueryResults:
    """Per query: the fix (GPS of the closest reference; NaN = no fix), which reference (row of
    the index, -1 for none), n_kpm, the retrieval similarity of that reference, the image size;
    the verified inliers of the best candidate and their share of its raw matches (also kept
    for a query without a fix; -1 and NaN where nothing was verified); the top-n candidates'
    index rows and verified inliers in retrieval order (-1 padded) and their retrieval cosine
    similarities (NaN padded); the verified inliers of the best candidate of another place (the
    fix decision's statistic, kse.frontend.verify.decide_fix: 0 where none, -1 where not
    computed); and the matches in CSR layout (query i owns rows offsets[i]:offsets[i+1])."""

    fix_xy: np.ndarray  # (N, 2) float64, NaN = no fix
    ref: np.ndarray  # (N,) int64 index row
    n_kpm: np.ndarray  # (N,) int64
    similarity: np.ndarray  # (N,) float32
    image_size: np.ndarray  # (N, 2) int32 (W, H)
    offsets: np.ndarray  # (N+1,) int64
    kp_q: np.ndarray  # (M, 2) float32
    kp_r: np.ndarray  # (M, 2) float32
    scores: np.ndarray  # (M,) float32
    class_q: np.ndarray  # (M,) uint8
    class_r: np.ndarray  # (M,) uint8
    n_inliers: np.ndarray = None  # type: ignore[assignment]  # (N,) int64
    inlier_ratio: np.ndarray = None  # type: ignore[assignment]  # (N,) float32
    cand_ref: np.ndarray = None  # type: ignore[assignment]  # (N, n) int64
    cand_inliers: np.ndarray = None  # type: ignore[assignment]  # (N, n) int64
    cand_sim: np.ndarray = None  # type: ignore[assignment]  # (N, n) float32
    other_inliers: np.ndarray = None  # type: ignore[assignment]  # (N,) int64

    def __post_init__(self) -> None:
        n = len(self.ref)
        if self.n_inliers is None:
            self.n_inliers = np.full(n, -1, np.int64)
        if self.inlier_ratio is None:
            self.inlier_ratio = np.full(n, np.nan, np.float32)
        if self.cand_ref is None:
            self.cand_ref = np.zeros((n, 0), np.int64)
        if self.cand_inliers is None:
            self.cand_inliers = np.zeros((n, 0), np.int64)
        if self.cand_sim is None:
            self.cand_sim = np.zeros((n, 0), np.float32)
        if self.other_inliers is None:
            self.other_inliers = np.full(n, -1, np.int64)

    def __len__(self) -> int:
        return len(self.ref)

    def row(self, i: int) -> QueryResults:
        """Query i alone."""
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return QueryResults(
            **{k: getattr(self, k)[i : i + 1] for k in PER_QUERY_FIELDS},
            offsets=np.array([0, b - a], np.int64),
            **{k: getattr(self, k)[a:b] for k in PER_MATCH_FIELDS},
        )

    def without_fix(self) -> QueryResults:
        """These queries with no fix (NaN, reference -1, no matches; inliers kept)."""
        n = len(self)
        return QueryResults(
            **{
                k: getattr(self, k) for k in PER_QUERY_FIELDS if k not in ("fix_xy", "ref", "n_kpm")
            },
            fix_xy=np.full((n, 2), np.nan),
            ref=np.full(n, -1, np.int64),
            n_kpm=np.zeros(n, np.int64),
            offsets=np.zeros(n + 1, np.int64),
            **{k: getattr(self, k)[:0] for k in PER_MATCH_FIELDS},
        )

    @property
    def has_fix(self) -> np.ndarray:
        return np.all(np.isfinite(self.fix_xy), axis=1)

    @classmethod
    def concat(cls, parts: Sequence[QueryResults]) -> QueryResults:
        if not parts:
            raise ValueError("no query results")
        width = max(p.cand_ref.shape[1] for p in parts)

        def pad(a: np.ndarray, fill: float = -1) -> np.ndarray:
            return np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=fill)

        per = {k: np.concatenate([getattr(p, k) for p in parts]) for k in PER_QUERY_FIELDS[:7]}
        for k in ("cand_ref", "cand_inliers"):
            per[k] = np.concatenate([pad(getattr(p, k)) for p in parts])
        per["cand_sim"] = np.concatenate([pad(p.cand_sim, np.nan) for p in parts])
        per["other_inliers"] = np.concatenate([p.other_inliers for p in parts])
        n_kpm = per["n_kpm"]
        return cls(
            **per,  # type: ignore[arg-type]
            offsets=np.concatenate([[0], np.cumsum(n_kpm)]).astype(np.int64),
            **{k: np.concatenate([getattr(p, k) for p in parts]) for k in PER_MATCH_FIELDS},
        )

    def save(self, path: Path) -> None:
        with atomic_write(path, "wb") as fh:
            np.savez(
                fh,
                **{k: getattr(self, k) for k in (*PER_QUERY_FIELDS, "offsets", *PER_MATCH_FIELDS)},
            )

    @classmethod
    def load(cls, path: Path) -> QueryResults:
        """Files written before verification (no n_inliers, ...) load with their defaults."""
        z = np.load(path, allow_pickle=False)
        return cls(**{k: z[k] for k in (*PER_QUERY_FIELDS, "offsets", *PER_MATCH_FIELDS) if k in z})


def index_extractor(index: ReferenceIndex, extractor: Extractor | None) -> Extractor:
    """The extractor the index was built with (descriptors must be comparable)."""
    if extractor is None:
        return make_extractor(index.meta["extractor"])
    if extractor.config() != index.meta["extractor"]:
        raise ValueError(
            f"the extractor {extractor.config()} differs from the index's "
            f"{index.meta['extractor']}: query and reference descriptors must come from one"
        )
    return extractor


@dataclass
class _Job:
    """What every query of one localize_images call shares."""

    index: ReferenceIndex
    root: Path
    extractor: Extractor
    matcher: Matcher
    labels: LabelSource
    top_n: int
    verify: VerifyConfig
    min_inliers: int
    fix_rule: FixRule = field(default_factory=FixRule)
    extractors: ThreadExtractors = field(init=False)

    def __post_init__(self) -> None:
        self.extractors = ThreadExtractors(self.extractor)


def _plan(
    index: ReferenceIndex,
    paths: Sequence[str],
    job: _Job,
    global_given: bool,
) -> dict[str, Any]:
    return {
        "index": index.meta.get("count"),
        "index_global": index.meta["global"],
        "extractor": job.extractor.config(),
        "matcher": job.matcher.config(),
        "labels": job.labels.name,
        "top_n": job.top_n,
        "verify": job.verify.config(),
        "min_inliers": job.min_inliers,
        "fix_rule": job.fix_rule.config(),
        "user_global": global_given,
        "paths": hashlib.sha256("\n".join(paths).encode()).hexdigest()[:16],
    }


def _open_checkpoint(checkpoint: Path | None, plan: dict[str, Any]) -> None:
    if checkpoint is None:
        return
    checkpoint.mkdir(parents=True, exist_ok=True)
    pf = checkpoint / "plan.json"
    if pf.is_file() and json.loads(pf.read_text()) != plan:
        shutil.rmtree(checkpoint)
        checkpoint.mkdir(parents=True)
    write_json_atomic(pf, plan)


def _check_query_args(
    index: ReferenceIndex,
    paths: Sequence[str],
    top_n: int,
    min_inliers: int,
    global_descriptors: np.ndarray | None,
) -> None:
    """Check localize_images' settings against the index and the query paths."""
    if top_n < 1:
        raise ValueError(f"top_n must be >= 1, got {top_n}")
    if min_inliers < 0:
        raise ValueError(f"min_inliers must be >= 0, got {min_inliers}")
    if global_descriptors is not None and len(global_descriptors) != len(paths):
        raise ValueError(
            f"global_descriptors has {len(global_descriptors)} rows for {len(paths)} images"
        )
    if index.vlad is None and global_descriptors is None:
        raise ValueError(
            "the index holds user-supplied global descriptors: give the queries' as well"
        )


def _localize_chunk(
    job: _Job,
    paths: Sequence[str],
    rows: range,
    global_descriptors: np.ndarray | None,
    pmap: Callable[..., Any],
    on_query: Callable[[str, Any, int, Any], None] | None,
    bar: Any,
    on_error: Callable[[str, Exception], Exception] | None = None,
) -> QueryResults:
    """The results of the queries paths[i] for i in rows, processed through pmap (an
    ordered_map), on_query called for each in input order; a query that raises raises
    ``on_error(path, exc)`` instead where given."""

    def one(i: int) -> tuple[QueryResults, Features, int, Matches]:
        g = None if global_descriptors is None else global_descriptors[i]
        try:
            return _one_query(job, paths[i], g)
        except Exception as exc:
            if on_error is None:
                raise
            raise on_error(paths[i], exc) from exc

    outs = pmap(one, rows)
    parts = []
    for i, (row, fq, j, m) in zip(rows, outs, strict=True):
        if on_query is not None:
            on_query(paths[i], fq, j, m)
        parts.append(row)
        bar.update(1)
    return QueryResults.concat(parts)


def localize_images(
    index: ReferenceIndex,
    paths: Sequence[str],
    root: Path,
    extractor: Extractor | None = None,
    matcher: Matcher | None = None,
    labels: LabelSource | None = None,
    top_n: int = 10,
    global_descriptors: np.ndarray | None = None,
    checkpoint: Path | None = None,
    chunk: int = 64,
    progress: bool = True,
    on_chunk: Callable[[int], None] | None = None,
    on_query: Callable[[str, Any, int, Any], None] | None = None,
    *,
    verify: VerifyConfig | None = None,
    min_inliers: int | None = None,
    jobs: int | None = None,
    on_error: Callable[[str, Exception], Exception] | None = None,
    fix_rule: FixRule | None = None,
) -> QueryResults:
    """Localise images (paths relative to ``root``) against the index. ``global_descriptors``
    (N, D): the user's own, instead of the index's VLAD. ``verify``: the geometric
    verification (default on: ``VerifyConfig()``; ``VerifyConfig(method="none")`` ranks by raw
    matches). ``min_inliers``: a query whose best candidate has fewer verified inliers (raw
    matches without verification) gets no fix (default DEFAULT_MIN_INLIERS with verification,
    0 without); ``fix_rule``: when a query below it still gets a fix (default ``FixRule()``,
    the distinctiveness test; ``FixRule(kind="count")``: never). ``jobs``: frames processed at
    once (default: the usable cores); the result does not depend on it. ``checkpoint``: a
    folder for partial results (resumed when the settings match, restarted otherwise; removed
    when done). ``on_query(path, query Features, index row of the closest reference or -1 for
    no fix, Matches)`` is called, in input order, for every query processed (not for those
    restored from a checkpoint). ``on_error(path, exc)``: the exception to raise instead of
    ``exc`` when query ``path`` fails (a shard names itself there: kse.frontend.query_shards)."""
    verify = verify if verify is not None else VerifyConfig()
    if min_inliers is None:
        min_inliers = DEFAULT_MIN_INLIERS if verify.enabled else 0
    jobs = check_jobs(jobs)
    _check_query_args(index, paths, top_n, min_inliers, global_descriptors)
    job = _Job(
        index, Path(root), index_extractor(index, extractor), matcher or MnnRatioMatcher(),
        labels or NoLabels(), top_n, verify, int(min_inliers), fix_rule or FixRule(),
    )  # fmt: skip
    _open_checkpoint(checkpoint, _plan(index, paths, job, global_descriptors is not None))
    parts: list[QueryResults] = []
    bar = tqdm(total=len(paths), desc="match", unit="img", disable=not progress)
    with ordered_map(jobs) as pmap:
        for a in range(0, len(paths), chunk):
            b = min(len(paths), a + chunk)
            cf = checkpoint / f"chunk_{a:09d}.npz" if checkpoint is not None else None
            if cf is not None and cf.is_file():
                parts.append(QueryResults.load(cf))
                bar.update(b - a)
                continue
            part = _localize_chunk(
                job, paths, range(a, b), global_descriptors, pmap, on_query, bar, on_error
            )
            if cf is not None:
                part.save(cf)
            parts.append(part)
            if on_chunk is not None:
                on_chunk(b)
    bar.close()
    if not parts:
        raise ValueError("no query images")
    res = QueryResults.concat(parts)
    if checkpoint is not None:
        shutil.rmtree(checkpoint)
    return res


def match_pair(
    index: ReferenceIndex, fq: Features, j: int, matcher: Matcher, verify: VerifyConfig
) -> tuple[Matches, Features, int]:
    """The verified matches of the query features with reference row j, the reference's
    features and the number of raw matches."""
    fr = index.features(int(j))
    m = matcher.match(fq, fr)
    return _verified(fq, fr, m, verify), fr, len(m)


def _verified(fq: Features, fr: Features, m: Matches, verify: VerifyConfig) -> Matches:
    """The matches m of the pair that pass geometric verification."""
    v = verify_matches(fq.keypoints[m.idx_q], fr.keypoints[m.idx_r], verify)
    keep = v.inliers
    return Matches(m.idx_q[keep], m.idx_r[keep], m.scores[keep])


def _one_query(
    job: _Job, rel: str, gdesc: np.ndarray | None
) -> tuple[QueryResults, Features, int, Matches]:
    """One query: (its result row, its features, the chosen index row or -1, the matches)."""
    fq, _ = extract_image(job.root / rel, rel, job.extractors.get(), job.labels)
    g = job.index.global_descriptor(fq) if gdesc is None else gdesc
    cand, sims = job.index.retrieve(np.asarray(g, np.float32)[None], job.top_n)
    refs = [job.index.features(int(j)) for j in cand[0]]
    raw = match_all(job.matcher, fq, refs)  # all candidates at once where the matcher can
    scored = [_verified(fq, fr, m, job.verify) for fr, m in zip(refs, raw, strict=True)]
    counts = np.array([len(m) for m in scored], np.int64)
    c0 = np.asarray(cand[0], np.int64)
    xy = np.where((c0 >= 0)[:, None], np.asarray(job.index.refs.xy, np.float64)[c0], np.nan)
    # the first of the most (ties go to the better retrieval rank); fix or not: verify.FixRule
    d = decide_fix(counts, xy, job.min_inliers, job.fix_rule)
    k, ok = d.k, d.ok
    m, n_raw = scored[k], len(raw[k])
    j = int(cand[0][k])
    row = pair_result(job.index, fq, j, m, float(sims[0][k]), n_raw, ok)
    row.other_inliers = np.array([d.other], np.int64)
    pad = job.top_n - len(counts)
    row.cand_ref = np.pad(cand[0].astype(np.int64), (0, pad), constant_values=-1)[None]
    row.cand_inliers = np.pad(counts, (0, pad), constant_values=-1)[None]
    row.cand_sim = np.pad(sims[0].astype(np.float32), (0, pad), constant_values=np.nan)[None]
    return row, fq, (j if ok else -1), m


def pair_result(
    index: ReferenceIndex,
    fq: Features,
    j: int,
    m: Matches,
    similarity: float,
    n_raw: int,
    fix: bool = True,
) -> QueryResults:
    """One query's result row for reference row j and its (verified) matches m; ``fix=False``:
    no fix (NaN, reference -1, no matches stored; the inlier count is kept)."""
    n_inl = len(m)
    ratio = np.float32(n_inl / n_raw) if n_raw > 0 else np.float32(np.nan)
    if not fix:
        m = Matches.empty()
    fr = index.features(j)
    assert fq.classes is not None
    cr = fr.classes if fr.classes is not None else np.full(len(fr), 255, np.uint8)
    n = len(m)
    return QueryResults(
        fix_xy=(index.refs.xy[j][None] if fix else np.full((1, 2), np.nan)).astype(np.float64),
        ref=np.array([j if fix else -1], np.int64),
        n_kpm=np.array([n], np.int64),
        similarity=np.array([similarity], np.float32),
        image_size=np.array([fq.image_size], np.int32),
        offsets=np.array([0, n], np.int64),
        kp_q=fq.keypoints[m.idx_q].reshape(-1, 2).astype(np.float32),
        kp_r=fr.keypoints[m.idx_r].reshape(-1, 2).astype(np.float32),
        scores=m.scores.astype(np.float32),
        class_q=fq.classes[m.idx_q].astype(np.uint8),
        class_r=cr[m.idx_r].astype(np.uint8),
        n_inliers=np.array([n_inl], np.int64),
        inlier_ratio=np.array([ratio], np.float32),
    )


def reference_traversals(refs: ReferenceTable) -> list[Traversal]:
    """The reference traversals (kse dataset format) of a reference table."""
    out = []
    for k, meta in enumerate(refs.traversals):
        sel = np.flatnonzero(refs.traversal == k)
        sel = sel[np.argsort(refs.frame[sel])]
        assert refs.image_size is not None
        sizes = refs.image_size[sel]
        mixed = len(sel) > 0 and bool(np.any(sizes != sizes[0]))
        w, h = sizes[0] if len(sel) else meta["image_size"]
        out.append(
            Traversal(
                name=meta["name"],
                role="reference",
                condition=meta["condition"],
                split="db",
                t=refs.t[sel],
                gt_xy=refs.xy[sel],
                gt_heading=refs.heading[sel],
                image_size=(int(w), int(h)),
                gps_xy=refs.xy[sel],
                images=[refs.paths[i] for i in sel],
                attrs={"source": "kse index", "heading_source": meta.get("heading_source")},
                image_sizes=sizes.astype(np.int32) if mixed else None,
            )
        )
    return out


def to_traversal(
    refs: ReferenceTable,
    query: ManifestTraversal,
    res: QueryResults,
    split: str = "eval",
    attrs: dict[str, Any] | None = None,
) -> Traversal:
    """A query Traversal (kse dataset format) from a manifest traversal and its results. The
    query's own GPS stands in for ground truth (gt_xy), as in the paper's datasets."""
    if len(res) != len(query):
        raise ValueError(f"{len(res)} results for {len(query)} query images")
    sizes = np.asarray(res.image_size, np.int32).reshape(-1, 2)
    mixed = bool(np.any(sizes != sizes[0]))  # phone photos in portrait and landscape
    ok = res.ref >= 0
    rows = np.clip(res.ref, 0, None)
    w, h = sizes[0]
    return Traversal(
        name=query.name,
        role="query",
        condition=query.condition,
        split=split,
        t=query.t,
        gt_xy=query.xy,
        gt_heading=query.heading,
        image_size=(int(w), int(h)),
        fix_xy=np.where(ok[:, None], res.fix_xy, np.nan),
        ref_traversal=np.where(ok, refs.traversal[rows], -1).astype(np.int32),
        ref_index=np.where(ok, refs.frame[rows], -1).astype(np.int64),
        match_offsets=res.offsets,
        kp_q=res.kp_q,
        kp_r=res.kp_r,
        scores=res.scores,
        class_q=res.class_q,
        class_r=res.class_r,
        images=list(query.paths),
        n_inliers=res.n_inliers,
        inlier_ratio=res.inlier_ratio,
        other_inliers=res.other_inliers,
        fix_gps_sigma=fix_gps_sigma(refs, res.ref),
        **_retrieval_fields(refs, res),
        attrs={
            "source": "kse match",
            "heading_source": query.heading_source,
            **(attrs or {}),
        },
        image_sizes=sizes if mixed else None,
    )


def fix_gps_sigma(refs: ReferenceTable, ref: np.ndarray) -> np.ndarray | None:
    """(N,) the stated GPS accuracy (metres) of the reference image that gave each fix: the
    noise of the fix's position label (docs/dataset-format.md); NaN where there is no fix or
    the image states none; None where the index holds no accuracies."""
    if refs.gps_sigma is None:
        return None
    ref = np.asarray(ref, np.int64)
    return np.where(ref >= 0, refs.gps_sigma[np.clip(ref, 0, None)], np.nan)


def _retrieval_fields(refs: ReferenceTable, res: QueryResults) -> dict[str, np.ndarray]:
    """cand_xy and retrieval_dist (docs/dataset-format.md) of the top-n candidates, NaN where
    fewer; none where the results keep no candidates (hloc's)."""
    cand = np.asarray(res.cand_ref, np.int64)
    if cand.shape[1] == 0 or res.cand_sim.shape != cand.shape:
        return {}
    ok = cand >= 0
    xy = np.where(ok[..., None], refs.xy[np.clip(cand, 0, None)], np.nan)
    sim = np.where(ok, res.cand_sim, np.nan)
    return {"cand_xy": xy.astype(np.float64), "retrieval_dist": retrieval_dist_from_cosine(sim)}


def write_dataset(
    out_dir: str | os.PathLike[str],
    refs: ReferenceTable,
    queries: Sequence[Traversal],
    meta: dict[str, Any] | None = None,
) -> Dataset:
    """Write (or extend) a kse dataset: the reference traversals, then the queries. An
    existing dataset keeps its queries; its references must be these."""
    out = Path(out_dir)
    ref_trs = reference_traversals(refs)
    if (out / "manifest.json").is_file():
        ds = Dataset.open(out)
        if ds.references() != [r.name for r in ref_trs]:
            raise ValueError(
                f"{out} holds references {ds.references()}, not "
                f"{[r.name for r in ref_trs]}: write to a new folder"
            )
    else:
        ds = Dataset.create(out, meta={"source": "kse match", **(meta or {})})
        for r in ref_trs:
            ds.add(r)
    for q in queries:
        ds.add(q)
    return ds


def _hloc_candidates(
    query_paths: Sequence[str], row: dict[str, int], pairs: Sequence[tuple[str, str]]
) -> dict[str, list[str]]:
    """Per query, the reference images it is paired with, in the order of the pairs (either
    order of a pair's names; pairs of two queries or two references are left out)."""
    cands: dict[str, list[str]] = {q: [] for q in query_paths}
    for a, b in pairs:
        if a in cands and b in row:
            cands[a].append(b)
        elif b in cands and a in row:
            cands[b].append(a)
    return cands


def _hloc_classes(feat: Any, name: str, maps: dict[str, np.ndarray] | None) -> np.ndarray:
    """The keypoint classes of one image: its ``semantic_class`` dataset, else looked up in its
    label map (maps[name]), else 255."""
    from kse.frontend.semantics import keypoint_classes

    if feat.classes is not None:
        return np.asarray(feat.classes, np.uint8)
    lab = maps.get(name) if maps is not None else None
    return keypoint_classes(lab, feat.keypoints, feat.image_size)


def _hloc_best(
    matches: str | os.PathLike[str], q: str, cands: list[str], n0: int
) -> tuple[str, Any] | None:
    """(reference, Matches) of the candidate with the most matches with query q (ties: the
    first listed), None without candidates; every pair must have its matches."""
    from kse.frontend.hloc import read_matches

    best: tuple[str, Any] | None = None
    for r in cands:
        m = read_matches(matches, q, r, n0=n0)
        if m is None:
            raise ValueError(f"{matches}: no matches for the pair {q} {r}")
        if best is None or len(m) > len(best[1]):
            best = (r, m)
    return best


def _no_fix(image_size: Any) -> QueryResults:
    """The results row of a query without a fix (and without matches)."""
    return QueryResults(
        fix_xy=np.full((1, 2), np.nan),
        ref=np.array([-1], np.int64),
        n_kpm=np.zeros(1, np.int64),
        similarity=np.zeros(1, np.float32),
        image_size=np.array([image_size], np.int32),
        offsets=np.zeros(2, np.int64),
        kp_q=np.zeros((0, 2), np.float32),
        kp_r=np.zeros((0, 2), np.float32),
        scores=np.zeros(0, np.float32),
        class_q=np.zeros(0, np.uint8),
        class_r=np.zeros(0, np.uint8),
    )


def results_from_hloc(
    query_paths: Sequence[str],
    refs: ReferenceTable,
    pairs: Sequence[tuple[str, str]],
    features_q: str | os.PathLike[str],
    matches: str | os.PathLike[str],
    features_r: str | os.PathLike[str] | None = None,
    labels_q: dict[str, np.ndarray] | None = None,
    labels_r: dict[str, np.ndarray] | None = None,
) -> QueryResults:
    """Turn hloc outputs into query results: for each query, among its pairs (whose second
    name is a reference image), the reference with the most matches is the closest (ties: the
    first listed). Classes come from the ``semantic_class`` datasets where present, else from
    the label maps given per image name, else 255. A query without pairs gets no fix."""
    from kse.frontend.hloc import read_features

    features_r = features_r if features_r is not None else features_q
    row = refs.row_of()
    cands = _hloc_candidates(query_paths, row, pairs)
    fq_all = read_features(features_q, list(query_paths))
    needed = sorted({r for v in cands.values() for r in v})
    fr_all = read_features(features_r, needed)
    rows = []
    for q in query_paths:
        fq = fq_all[q]
        best = _hloc_best(matches, q, cands[q], len(fq))
        if best is None:
            rows.append(_no_fix(fq.image_size))
            continue
        r, m = best
        fr = fr_all[r]
        if len(m) and int(m.idx_r.max()) >= len(fr):
            raise ValueError(f"{matches}: pair {q} {r} indexes past {r}'s {len(fr)} keypoints")
        cq, cr = _hloc_classes(fq, q, labels_q), _hloc_classes(fr, r, labels_r)
        j = row[r]
        n = len(m)
        rows.append(
            QueryResults(
                fix_xy=refs.xy[j][None].astype(np.float64),
                ref=np.array([j], np.int64),
                n_kpm=np.array([n], np.int64),
                similarity=np.full(1, np.nan, np.float32),
                image_size=np.array([fq.image_size], np.int32),
                offsets=np.array([0, n], np.int64),
                kp_q=fq.keypoints[m.idx_q].reshape(-1, 2),
                kp_r=fr.keypoints[m.idx_r].reshape(-1, 2),
                scores=m.scores.astype(np.float32),
                class_q=cq[m.idx_q],
                class_r=cr[m.idx_r],
            )
        )
    return QueryResults.concat(rows)
