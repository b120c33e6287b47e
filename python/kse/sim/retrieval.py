# SPDX-License-Identifier: Apache-2.0
"""What the camera sees and how retrieval picks the closest reference (paper §III-A).

1. ``observe``: per frame, the detected keypoints — landmarks inside the image and depth range,
   kept with a per-condition probability by class and depth; pixel noise; condition-dependent
   appearance changes (snow) and segmentation errors.
2. ``global_descriptors``: a NetVLAD stand-in — a tf-idf weighted bag of appearance embeddings,
   plus a condition-wide style offset and per-image noise, L2-normalised.
3. ``retrieve``: top-n by global similarity over ALL reference frames, then keypoint matching
   (equal appearance ids, mutual best by score, score threshold) on each candidate; the one with
   most matches is the closest and its GPS label is the fix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kse.sim.camera import Camera
from kse.sim.config import CLASS_ID, RetrievalConfig, SimConfig
from kse.sim.world import TraversalPlan, World


@dataclass
class Observations:
    """Detected keypoints of every frame of one traversal, CSR by frame."""

    offsets: np.ndarray  # (N+1,) int64
    landmark: np.ndarray  # (K,) int64 index into World landmarks
    appearance: np.ndarray  # (K,) int64 observed appearance (condition variant)
    uv: np.ndarray  # (K, 2) float64 noisy pixels
    cls: np.ndarray  # (K,) uint8 observed class (may be wrong / 255)
    quality: np.ndarray  # (K,) float64 descriptor quality in (0, 1]
    depth: np.ndarray  # (K,) float64

    @property
    def frame(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.offsets) - 1), np.diff(self.offsets))


def _per_class(values: dict[str, float], default: float) -> np.ndarray:
    out = np.full(256, default, np.float64)
    for name, v in values.items():
        out[CLASS_ID[name]] = v
    return out


def visible(
    world: World, camera: Camera, xy: np.ndarray, heading: np.ndarray, traversal: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Landmarks in view at each pose: (frame (K,), landmark (K,), uv (K,2), depth (K,)).

    Only static landmarks and the dynamic ones of ``traversal`` exist; rows sorted by frame."""
    tree = world.tree()
    lists = tree.query_ball_point(xy, r=camera.max_depth_m, return_sorted=False)
    counts = np.fromiter((len(v) for v in lists), np.int64, len(lists))
    if counts.sum() == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros((0, 2)), np.zeros(0)
    lm = np.concatenate([np.asarray(v, np.int64) for v in lists if len(v)])
    fr = np.repeat(np.arange(len(xy)), counts)
    tr = world.lm_traversal[lm]
    keep = (tr < 0) | (tr == traversal)
    lm, fr = lm[keep], fr[keep]
    uv, depth, vis = camera.project(world.positions[lm], xy[fr], heading[fr])
    return fr[vis], lm[vis], uv[vis], depth[vis]


def observe(
    world: World,
    camera: Camera,
    plan: TraversalPlan,
    rng: np.random.Generator,
    chunk: int = 1024,
    progress: object = None,
) -> Observations:
    """Detect keypoints in every frame of a traversal under its condition."""
    cfg = world.config
    cc = cfg.condition(plan.condition)
    r_cls = _per_class(cc.range_m, cc.default_range_m)
    lit_r = cc.lit_range_m
    salient = world.salient[plan.condition]
    cond_idx = sorted(cfg.conditions).index(plan.condition)
    changed = world.changed[plan.condition]
    n = len(plan.s)
    parts: list[tuple[np.ndarray, ...]] = []
    for a in range(0, n, chunk):
        fr, lm, uv, depth = visible(
            world, camera, plan.xy[a : a + chunk], plan.heading[a : a + chunk], plan.index
        )
        cls = world.classes[lm]
        rng_m = r_cls[cls].copy()
        if lit_r is not None:
            rng_m[world.lit[lm]] = lit_r
        p = salient[lm] * cc.frame_detect_prob * np.exp(-((depth / rng_m) ** 2))
        det = rng.random(len(p)) < p
        fr, lm, uv, depth, cls = fr[det] + a, lm[det], uv[det], depth[det], cls[det]
        app = world.appearance[lm] + np.where(changed[lm], (cond_idx + 1) * world.n_appearance, 0)
        uv = uv + rng.normal(0, cc.pixel_noise_px, uv.shape)
        uv[:, 0] = np.clip(uv[:, 0], 0, camera.width - 1)
        uv[:, 1] = np.clip(uv[:, 1], 0, camera.height - 1)
        q = (
            cc.quality
            * np.exp(-depth / cfg.retrieval.depth_quality_m)
            * rng.uniform(0.8, 1.0, len(depth))
        )
        ocls = cls.copy()
        bad = rng.random(len(cls)) < cc.seg_error_prob
        ocls[bad] = np.where(
            rng.random(int(bad.sum())) < 0.5, 255, rng.integers(0, 19, int(bad.sum()))
        )
        parts.append((fr, lm, app, uv, ocls.astype(np.uint8), q, depth))
        if progress is not None:
            progress.update(min(chunk, n - a))  # type: ignore[attr-defined]
    fr, lm, app, uv, ocls, q, depth = (np.concatenate(x) for x in zip(*parts, strict=True))
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(fr, minlength=n), out=offsets[1:])
    return Observations(offsets, lm, app, uv, ocls, q, depth)


class Embeddings:
    """Random unit embeddings per appearance id (incl. condition variants), seeded."""

    def __init__(self, world: World, seed: int) -> None:
        dim = world.config.retrieval.descriptor_dim
        n_var = len(world.config.conditions) + 1
        rng = np.random.default_rng(seed)
        e = rng.standard_normal((world.n_appearance * n_var, dim)).astype(np.float32)
        self.vectors = e / np.linalg.norm(e, axis=1, keepdims=True)
        counts = np.bincount(world.appearance, minlength=world.n_appearance).astype(np.float64)
        idf = np.log((1.0 + len(world.appearance)) / (1.0 + counts))
        self.idf = np.tile(idf, n_var).astype(np.float32)
        self.style = {
            c: (v / np.linalg.norm(v)).astype(np.float32)
            for c in sorted(world.config.conditions)
            for v in [rng.standard_normal(dim)]
        }


def global_descriptors(
    obs: Observations, emb: Embeddings, condition: str, cfg: SimConfig, rng: np.random.Generator
) -> np.ndarray:
    """(N, D) float32 unit global descriptors of one traversal's frames."""
    n = len(obs.offsets) - 1
    dim = emb.vectors.shape[1]
    out = np.zeros((n, dim), np.float32)
    if len(obs.appearance):
        w = (emb.idf[obs.appearance] * obs.quality).astype(np.float32)
        frame = obs.frame
        step = 200_000
        for a in range(0, len(w), step):
            sl = slice(a, a + step)
            contrib = emb.vectors[obs.appearance[sl]] * w[sl, None]
            for j in range(dim):  # bincount per dimension: fast and memory-light
                out[:, j] += np.bincount(frame[sl], weights=contrib[:, j], minlength=n).astype(
                    np.float32
                )
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norm > 0, out / np.maximum(norm, 1e-12), 0.0)
    cc = cfg.condition(condition)
    out = out + cc.global_style * emb.style[condition][None, :]
    out = out + (cc.global_noise / np.sqrt(dim)) * rng.standard_normal(out.shape).astype(np.float32)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.astype(np.float32)


@dataclass
class RefDatabase:
    """All reference frames of all reference traversals, concatenated."""

    desc: np.ndarray  # (R, D)
    traversal: np.ndarray  # (R,) index into the reference list
    frame: np.ndarray  # (R,) frame index within that traversal
    condition: np.ndarray  # (R,) condition index (sorted condition names)
    gps_xy: np.ndarray  # (R, 2)
    obs: Observations  # concatenated observations, CSR over the R frames


def concat_observations(parts: list[Observations]) -> Observations:
    offs = [np.zeros(1, np.int64)]
    base = 0
    for o in parts:
        offs.append(o.offsets[1:] + base)
        base += int(o.offsets[-1])
    return Observations(
        np.concatenate(offs),
        np.concatenate([o.landmark for o in parts]),
        np.concatenate([o.appearance for o in parts]),
        np.concatenate([o.uv for o in parts]),
        np.concatenate([o.cls for o in parts]),
        np.concatenate([o.quality for o in parts]),
        np.concatenate([o.depth for o in parts]),
    )


@dataclass
class Retrieval:
    """Per query: the chosen reference and its matches (CSR)."""

    ref_row: np.ndarray  # (N,) row in RefDatabase
    n_candidates_matches: np.ndarray  # (N, n) matches of each top-n candidate
    cand_row: np.ndarray  # (N, n) RefDatabase rows of the top-n candidates, by global similarity
    cand_sim: np.ndarray  # (N, n) float32 their cosine similarities, descending
    offsets: np.ndarray  # (N+1,)
    kp_q: np.ndarray
    kp_r: np.ndarray
    scores: np.ndarray
    class_q: np.ndarray
    class_r: np.ndarray
    landmark_q: np.ndarray  # (M,) landmark behind the query keypoint (-1 for outliers)
    landmark_r: np.ndarray  # (M,)


def _ranges(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flattened [lo_i, hi_i) ranges: (owner index, value)."""
    cnt = hi - lo
    owner = np.repeat(np.arange(len(lo)), cnt)
    start = np.repeat(np.cumsum(cnt) - cnt, cnt)
    return owner, np.arange(int(cnt.sum())) - start + np.repeat(lo, cnt)


def _shared_appearance(
    q_obs: Observations, q_frames: np.ndarray, r_obs: Observations, r_frames: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Candidate correspondences: every (query, reference) keypoint pair of an image pair that
    shares an appearance id. Returns (pair, cq, cr, gq, gr): the image pair, the rows in the
    query and reference keypoint expansions, and the keypoints' rows in q_obs and r_obs."""
    qo, qi = _ranges(q_obs.offsets[q_frames], q_obs.offsets[q_frames + 1])
    ro, ri = _ranges(r_obs.offsets[r_frames], r_obs.offsets[r_frames + 1])
    A = np.int64(
        max(int(q_obs.appearance.max(initial=0)), int(r_obs.appearance.max(initial=0))) + 1
    )
    kq = qo.astype(np.int64) * A + q_obs.appearance[qi]
    kr = ro.astype(np.int64) * A + r_obs.appearance[ri]
    order = np.argsort(kr, kind="stable")
    kr_s = kr[order]
    lo = np.searchsorted(kr_s, kq, "left")
    hi = np.searchsorted(kr_s, kq, "right")
    cq, pos = _ranges(lo, hi)  # cq: row in the q expansion; pos: position in sorted r
    cr = order[pos]  # row in the r expansion
    return qo[cq], cq, cr, qi[cq], ri[cr]


def _scored(
    cand: tuple[np.ndarray, ...],
    q_obs: Observations,
    r_obs: Observations,
    cross: np.ndarray,
    rc: RetrievalConfig,
    score_noise: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, ...]:
    """The candidates (pair, cq, cr, gq, gr) whose noisy score reaches the match threshold,
    with that score appended (one normal draw per candidate that could reach it)."""
    pair, cq, cr, gq, gr = cand
    # deterministic part of the score; rows that cannot reach the threshold even with +6 sd
    # of noise are dropped first (a dropped row can never be a kept mutual best: the best of a
    # keypoint scores at least as much as any kept row containing it)
    du = q_obs.uv[:, 0][gq] - r_obs.uv[:, 0][gr]
    dv = q_obs.uv[:, 1][gq] - r_obs.uv[:, 1][gr]
    dl = np.log(q_obs.depth)[gq] - np.log(r_obs.depth)[gr]
    expo = (du * du + dv * dv) / (2 * rc.geometric_sigma_px**2) + dl * dl / (2 * rc.scale_sigma**2)
    det = np.sqrt(q_obs.quality)[gq] * np.sqrt(r_obs.quality)[gr] * cross[pair] * np.exp(-expo)
    live = det >= rc.match_threshold - 6.0 * score_noise
    pair, cq, cr, gq, gr = pair[live], cq[live], cr[live], gq[live], gr[live]
    score = np.clip(det[live] + rng.normal(0, score_noise, int(live.sum())), 0.0, 1.0)
    ok = score >= rc.match_threshold
    return pair[ok], cq[ok], cr[ok], gq[ok], gr[ok], score[ok]


def _mutual_best(cq: np.ndarray, cr: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Mask of the mutual best rows: the best r for its q keypoint (cq) and the best q for its
    r keypoint (cr); ties go to the first row."""
    keep = np.zeros(len(score), bool)
    if len(score):
        o1 = np.argsort(cq + 0.5 * (1.0 - score), kind="stable")
        first_q = np.ones(len(o1), bool)
        first_q[1:] = cq[o1][1:] != cq[o1][:-1]
        best_q = np.zeros(len(score), bool)
        best_q[o1[first_q]] = True
        o2 = np.argsort(cr + 0.5 * (1.0 - score), kind="stable")
        first_r = np.ones(len(o2), bool)
        first_r[1:] = cr[o2][1:] != cr[o2][:-1]
        best_r = np.zeros(len(score), bool)
        best_r[o2[first_r]] = True
        keep = best_q & best_r
    return keep


def _outliers(
    q_obs: Observations,
    q_frames: np.ndarray,
    r_obs: Observations,
    r_frames: np.ndarray,
    outlier_rate: float,
    threshold: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, ...]:
    """Random wrong matches: Poisson(outlier_rate) per image pair with keypoints on both sides,
    between uniformly drawn keypoints of the pair, scored uniformly in [threshold,
    min(1, threshold + 0.35)). Returns (pair, gq, gr, score)."""
    npair = len(q_frames)
    nq = q_obs.offsets[q_frames + 1] - q_obs.offsets[q_frames]
    nr = r_obs.offsets[r_frames + 1] - r_obs.offsets[r_frames]
    n_out = rng.poisson(outlier_rate, npair) * ((nq > 0) & (nr > 0))
    op = np.repeat(np.arange(npair), n_out)
    oq = q_obs.offsets[q_frames][op] + (rng.random(len(op)) * nq[op]).astype(np.int64)
    orr = r_obs.offsets[r_frames][op] + (rng.random(len(op)) * nr[op]).astype(np.int64)
    osc = rng.uniform(threshold, min(1.0, threshold + 0.35), len(op))
    return op, oq, orr, osc


def match_pairs(
    q_obs: Observations,
    q_frames: np.ndarray,
    r_obs: Observations,
    r_frames: np.ndarray,
    cross: np.ndarray,
    cfg: SimConfig,
    outlier_rate: float,
    score_noise: float,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """Keypoint matching for P image pairs (q_frames[p], r_frames[p]), vectorised.

    Candidate correspondences share an appearance id; score = sqrt(quality_q quality_r) ·
    cross[p] · exp(−|Δuv|²/2σ²) · exp(−ln²(z_q/z_r)/2σ_s²)
    + noise; mutual best per keypoint; kept if score ≥ threshold;
    plus Poisson(outlier_rate) random wrong matches per pair. Returns rows sorted by pair."""
    rc = cfg.retrieval
    npair = len(q_frames)
    cand = _shared_appearance(q_obs, q_frames, r_obs, r_frames)
    pair, cq, cr, gq, gr, score = _scored(cand, q_obs, r_obs, cross, rc, score_noise, rng)
    keep = _mutual_best(cq, cr, score)
    pair, gq, gr, score = pair[keep], gq[keep], gr[keep], score[keep]
    lmq, lmr = q_obs.landmark[gq], r_obs.landmark[gr]
    op, oq, orr, osc = _outliers(
        q_obs, q_frames, r_obs, r_frames, outlier_rate, rc.match_threshold, rng
    )
    pair = np.concatenate([pair, op])
    gq = np.concatenate([gq, oq])
    gr = np.concatenate([gr, orr])
    score = np.concatenate([score, osc])
    lmq = np.concatenate([lmq, np.full(len(op), -1)])
    lmr = np.concatenate([lmr, np.full(len(op), -1)])
    srt = np.lexsort((-score, pair))
    pair, gq, gr, score, lmq, lmr = (x[srt] for x in (pair, gq, gr, score, lmq, lmr))
    return {
        "pair": pair,
        "kp_q": q_obs.uv[gq],
        "kp_r": r_obs.uv[gr],
        "scores": score,
        "class_q": q_obs.cls[gq],
        "class_r": r_obs.cls[gr],
        "landmark_q": lmq,
        "landmark_r": lmr,
        "count": np.bincount(pair, minlength=npair),
    }


def retrieve(
    q_obs: Observations,
    q_desc: np.ndarray,
    q_condition: str,
    db: RefDatabase,
    cfg: SimConfig,
    rng: np.random.Generator,
    progress: object = None,
) -> Retrieval:
    """Top-n global retrieval over all references, then most keypoint matches wins."""
    rc = cfg.retrieval
    conds = sorted(cfg.conditions)
    ci = conds.index(q_condition)
    cc = cfg.condition(q_condition)
    n = len(q_desc)
    top = min(rc.top_n, len(db.desc))
    ref_row = np.zeros(n, np.int64)
    ncm = np.zeros((n, top), np.int64)
    cand_row = np.zeros((n, top), np.int64)
    cand_sim = np.zeros((n, top), np.float32)
    out: dict[str, list[np.ndarray]] = {
        k: [] for k in ("kp_q", "kp_r", "scores", "class_q", "class_r", "landmark_q", "landmark_r")
    }
    counts = np.zeros(n, np.int64)
    for a in range(0, n, rc.batch):
        b = min(n, a + rc.batch)
        sim = q_desc[a:b] @ db.desc.T
        cand = np.argpartition(-sim, top - 1, axis=1)[:, :top]
        csim = np.take_along_axis(sim, cand, 1)
        o = np.argsort(-csim, axis=1)
        cand, csim = np.take_along_axis(cand, o, 1), np.take_along_axis(csim, o, 1)
        qf = np.repeat(np.arange(a, b), top)
        rf = cand.ravel()
        cross = np.where(db.condition[rf] == ci, 1.0, rc.cross_condition_factor)
        m = match_pairs(q_obs, qf, db.obs, rf, cross, cfg, cc.outlier_rate, cc.score_noise, rng)
        cnt = m["count"].reshape(b - a, top)
        ncm[a:b] = cnt
        cand_row[a:b] = cand
        cand_sim[a:b] = csim
        # most matches; ties -> higher global similarity (candidates sorted by it)
        best = np.argmax(cnt, axis=1)
        ref_row[a:b] = cand[np.arange(b - a), best]
        chosen = np.zeros(len(qf), bool)
        chosen[np.arange(b - a) * top + best] = True
        sel = chosen[m["pair"]]
        for k in out:
            out[k].append(m[k][sel])
        counts[a:b] = cnt[np.arange(b - a), best]
        if progress is not None:
            progress.update(b - a)  # type: ignore[attr-defined]
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    return Retrieval(
        ref_row=ref_row,
        n_candidates_matches=ncm,
        cand_row=cand_row,
        cand_sim=cand_sim,
        offsets=offsets,
        kp_q=cat["kp_q"].reshape(-1, 2),
        kp_r=cat["kp_r"].reshape(-1, 2),
        scores=cat["scores"],
        class_q=cat["class_q"],
        class_r=cat["class_r"],
        landmark_q=cat["landmark_q"],
        landmark_r=cat["landmark_r"],
    )
