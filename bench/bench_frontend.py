# SPDX-License-Identifier: Apache-2.0
"""Front-end benchmark: SIFT extraction + matching at 960x600 on images rendered from the
simulator (peer: OpenCV's BFMatcher knnMatch + ratio test), and retrieval latency over 100,000
synthetic references (peers: brute-force numpy cosine with a full sort; faiss IndexFlatIP where
installed)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np


def _world_seed() -> int:
    """The seed of the simulated world the renders come from: the quick profile's 0, or
    ``KSE_BENCH_WORLD_SEED`` (docs/frontend.md reports seeds 0 and 3)."""
    return int(os.environ.get("KSE_BENCH_WORLD_SEED", "0"))


def _best(fn, reps: int) -> float:  # type: ignore[no-untyped-def]
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _images(n: int) -> list[np.ndarray]:
    from kse.sim import SimConfig, build_world
    from kse.sim.render import Renderer

    world = build_world(SimConfig.load(profile="quick", seed=_world_seed()))
    tr = world.traversal("ref_sunny")
    r = Renderer(world, image_size=(960, 600))
    idx = np.linspace(60, min(len(tr.t) - 1, 260), n).astype(int)
    return [r.render(tr.xy[i], tr.heading[i], "sunny", tr.index)[0] for i in idx]


def _bf_ratio(q: np.ndarray, r: np.ndarray, ratio: float) -> int:
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(q, r, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(r, q)}
    keep = [
        a for a, b in (p for p in fwd if len(p) == 2)
        if a.distance < ratio * b.distance and back.get(a.trainIdx) == a.queryIdx
    ]  # fmt: skip
    return len(keep)


def _features_section(quick: bool) -> str:
    """SIFT and the matchers on one core (OpenCV and numpy's BLAS at one thread): per pair on
    consecutive images, and each image against 10 others at once (match_many) beside the
    same pairs one by one."""
    from kse.frontend import MnnRatioMatcher, SiftExtractor
    from kse.frontend.parallel import blas_threads

    n = 4 if quick else 12
    imgs = _images(n)
    ext = SiftExtractor(max_keypoints=2000)
    mt = MnnRatioMatcher(ratio=0.8)
    prev = cv2.getNumThreads()
    cv2.setNumThreads(1)
    with blas_threads(1):
        t0 = time.perf_counter()
        feats = [ext.extract(im) for im in imgs]
        t_ext = (time.perf_counter() - t0) / n
        pairs = [(feats[i], feats[i + 1]) for i in range(n - 1)]
        reps = 1 if quick else 3
        t_kse = _best(lambda: [mt.match(a, b) for a, b in pairs], reps) / len(pairs)
        t_cv = _best(
            lambda: [_bf_ratio(a.descriptors, b.descriptors, 0.8) for a, b in pairs], reps
        ) / len(pairs)
        tops = [(f, [g for g in feats if g is not f][:10]) for f in feats]
        n_top = sum(len(r) for _, r in tops)
        t_one = _best(lambda: [[mt.match(f, g) for g in r] for f, r in tops], reps) / n_top
        t_many = _best(lambda: [mt.match_many(f, r) for f, r in tops], reps) / n_top
        q2k, r2k = _full_2000()
        t2k_one = _best(lambda: [mt.match(q2k, r) for r in r2k], reps)
        t2k_many = _best(lambda: mt.match_many(q2k, r2k), reps)
        t2k_old = _best(lambda: _many_v02(mt, q2k, r2k), reps)
    cv2.setNumThreads(prev)
    for f, r in tops:  # the same matches
        for a, b in zip(mt.match_many(f, r), [mt.match(f, g) for g in r], strict=True):
            assert np.array_equal(a.idx_r, b.idx_r) and np.array_equal(a.scores, b.scores)
    n_kse = np.mean([len(mt.match(a, b)) for a, b in pairs])
    n_cv = np.mean([_bf_ratio(a.descriptors, b.descriptors, 0.8) for a, b in pairs])
    kp = np.mean([len(f) for f in feats])
    rows = [
        "| step (960x600, SIFT 2000 kp), one core | kse | peer: cv2.BFMatcher knnMatch + "
        "ratio + MNN |",
        "|---|---:|---:|",
        f"| SIFT extraction (ms/image, {kp:.0f} kp avg) | {1e3 * t_ext:.1f} | (same) |",
        f"| MNN + ratio matching, match per pair (ms/pair) | {1e3 * t_kse:.1f} | "
        f"{1e3 * t_cv:.1f} |",
        f"| each image against 10 others: match one by one (ms/pair) | {1e3 * t_one:.1f} | |",
        f"| each image against 10 others: match_many (ms/pair) | {1e3 * t_many:.1f} | |",
        f"| 2000 x 2000 synthetic RootSIFT-like, 10 candidates, match one by one (ms/query) | "
        f"{1e3 * t2k_one:.0f} | |",
        f"| the same with match_many (ms/query) | {1e3 * t2k_many:.0f} | |",
        f"| the same with 0.2's match_many (float32 BLAS off the grid, ms/query) | "
        f"{1e3 * t2k_old:.0f} | |",
        f"| matches per consecutive pair | {n_kse:.0f} | {n_cv:.0f} |",
        f"| images/s, extract + top-10 matches (match_many) | {1 / (t_ext + 10 * t_many):.2f} | "
        f"{1 / (t_ext + 10 * t_cv):.2f} |",
    ]
    return "\n".join(rows)


def _many_v02(mt, query, refs):  # type: ignore[no-untyped-def]
    """match_many as release 0.2 ran it: the same kernels on the descriptors as given, with no
    grid (kse.frontend.exact) and so no check of it: the peer of today's exact match_many."""
    from kse.frontend.matching import _sq_dists_into

    dq = query.descriptors
    na, dq_m2 = (dq * dq).sum(1), -2.0 * dq
    width = max(len(r.descriptors) for r in refs)
    gram = np.empty(len(dq) * width, np.float32)
    buf = np.empty(len(dq) * width, np.float32)
    out = []
    for r in refs:
        shape = (len(dq), len(r.descriptors))
        size = shape[0] * shape[1]
        d2 = _sq_dists_into(
            dq_m2, na, r.descriptors, gram[:size].reshape(shape), buf[:size].reshape(shape)
        )
        out.append(mt._select_fast(d2))
    return out


def _full_2000():  # type: ignore[no-untyped-def]
    """A query and 10 references of 2000 RootSIFT-like descriptors (what a textured photo
    gives SIFT 2000; the renders give fewer), the references as read from features.h5 (float16
    values, (D, N) transposed)."""
    from kse.frontend import Features

    rng = np.random.default_rng(0)

    def desc(n: int) -> np.ndarray:
        d = rng.random((n, 128), dtype=np.float32) ** 4
        return np.sqrt(d / d.sum(1, keepdims=True))

    def feat(d: np.ndarray) -> Features:
        return Features(np.zeros((len(d), 2)), np.ones(len(d)), d, (960, 600))

    stored = [np.ascontiguousarray(desc(2000).astype(np.float16).T) for _ in range(10)]
    refs = [s.astype(np.float32).T for s in stored]
    return feat(desc(2000)), [feat(r) for r in refs]


def _drive(tmp: str, n_q: int):  # type: ignore[no-untyped-def]
    """The bench drive at 960x600 (references every 2nd frame around the queries), stored as a
    camera stores photos (JPEG, quality 95; label maps PNG), and its index (SIFT 2000, VLAD).
    The queries once more as lossless PNG renders under ``png/`` (same frames, same labels)."""
    from kse.frontend import PngLabels, SiftExtractor, VladConfig, build_index, read_manifest
    from kse.sim import SimConfig, build_world
    from kse.sim.render import render_traversals

    world = build_world(SimConfig.load(profile="quick", seed=_world_seed()))
    ref = world.traversal("ref_sunny")
    q = world.traversal("eval_sunny")
    frames = {
        "ref_sunny": np.flatnonzero((ref.s > 60) & (ref.s < 60 + 2 * n_q + 20))[::2],
        "eval_sunny": np.flatnonzero((q.s > 66) & (q.s < 66 + 2 * n_q))[:n_q],
    }
    out = Path(tmp)
    mf = render_traversals(
        world, out, list(frames), frames, (960, 600), progress=False, image_format="jpg"
    )
    render_traversals(world, out / "png", ["eval_sunny"], frames, (960, 600), progress=False)
    m = read_manifest(mf)
    labels = PngLabels(out / "labels")
    vlad = VladConfig(n_clusters=16, pca_dim=32, max_train_descriptors=20_000)
    build_index(m, out / "index", SiftExtractor(2000), labels, vlad, progress=False).close()
    return m, labels, out / "index"


def _pipeline_section(quick: bool) -> str:
    """kse match's per-image path (SIFT 2000, VLAD, top-10 MNN matching, USAC verification of
    every pair) at 960x600: the path before this change (one match per pair, features read
    from h5 per use) on one core and with the pool (its BLAS then at the default threads); the
    current path on one core and with the pool over all usable cores; the peer (cv2.BFMatcher
    knnMatch + ratio + MNN, then the same verification) on one core. One core: OpenCV and
    numpy's BLAS at one thread. Results checked equal; then the one-core stage profile."""
    import tempfile
    import warnings

    from kse.frontend import ReferenceIndex
    from kse.frontend.pipeline import default_jobs

    n_q = 6 if quick else 32  # the pool's tail (a core idle on the last frame) half that of 16
    jobs = default_jobs()
    runs = (
        ("old1", "before (one match per pair, h5 per use), 1 job, one core", 1, True),
        ("oldn", f"before, {jobs} jobs (pool; BLAS at its default threads)", jobs, True),
        ("new1", "kse, 1 job, one core", 1, False),
        ("newn", f"kse, {jobs} jobs (thread pool over frames)", jobs, False),
    )
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the VLAD PCA cap on this short index
        m, labels, root = _drive(tmp, n_q)
        qs = m.select("query")[0]
        times: dict[str, float] = {}
        load = [os.getloadavg()[0]]
        for _ in range(1 if quick else 3):  # rounds, the paths interleaved: best of each
            for key, _, j, old in runs:
                t, res = _timed_run(root, m, labels, qs.paths, key, j, old)
                times[key] = min(times.get(key, np.inf), t)
                if key == "old1":
                    want = res
                for f in ("kp_q", "kp_r", "scores", "cand_inliers", "ref"):
                    assert np.array_equal(getattr(res, f), getattr(want, f))
            times["peer"] = min(times.get("peer", np.inf), _peer(root, m, qs.paths))
            times["png"] = min(times.get("png", np.inf), _png_run(root, Path(tmp), qs.paths, jobs))
        load.append(os.getloadavg()[0])
        prof = _stage_profile(ReferenceIndex.load(root), m, labels, qs.paths)
    rows = [
        f"| kse match path (960x600, SIFT 2000, top-10, verified), {len(qs)} queries | "
        "ms/image | images/s |",
        "|---|---:|---:|",
        *(f"| {name} | {1e3 * times[k]:.0f} | {1 / times[k]:.2f} |" for k, name, _, _ in runs),
        f"| peer: cv2.BFMatcher knnMatch + ratio + MNN, same verification, one core | "
        f"{1e3 * times['peer']:.0f} | {1 / times['peer']:.2f} |",
        f"| kse, {jobs} jobs, the same queries as lossless PNG renders (decoding ~3x slower) | "
        f"{1e3 * times['png']:.0f} | {1 / times['png']:.2f} |",
        "| target (issue 10): >= 12 images/s on 2 cores | | 12 |",
        "",
        f"(best of the rounds; 1-minute load average {load[0]:.2f} before, {load[1]:.2f} after)",
        "",
        prof,
    ]
    return "\n".join(rows)


def _timed_run(root, m, labels, paths, key, j, old):  # type: ignore[no-untyped-def]
    """One localize_images run over the queries: (seconds per image, results)."""
    from contextlib import nullcontext

    from kse.frontend import ReferenceIndex
    from kse.frontend.parallel import blas_threads
    from kse.frontend.pipeline import localize_images

    idx = ReferenceIndex.load(root, cache_mb=0 if old else 256)
    kw = {"labels": labels, "top_n": 10, "progress": False, "jobs": j}
    if old:
        kw["matcher"] = _per_pair()
    prev = cv2.getNumThreads()
    if j == 1:
        cv2.setNumThreads(1)
    with blas_threads(1) if j == 1 else nullcontext():
        t0 = time.perf_counter()
        if key == "oldn":
            res = _old_pool(idx, paths, m.root, kw)
        else:
            res = localize_images(idx, paths, m.root, **kw)  # type: ignore[arg-type]
        t = (time.perf_counter() - t0) / len(paths)
    cv2.setNumThreads(prev)
    idx.close()
    return t, res


def _png_run(root, tmp, paths, jobs) -> float:  # type: ignore[no-untyped-def]
    """Seconds per image of the current path over the PNG copies of the queries."""
    from kse.frontend import PngLabels, ReferenceIndex
    from kse.frontend.pipeline import localize_images

    idx = ReferenceIndex.load(root, cache_mb=256)
    png = [str(Path(p).with_suffix(".png")) for p in paths]
    labels = PngLabels(tmp / "png" / "labels")
    t0 = time.perf_counter()
    localize_images(idx, png, tmp / "png", labels=labels, top_n=10, progress=False, jobs=jobs)
    t = (time.perf_counter() - t0) / len(paths)
    idx.close()
    return t


def _per_pair():  # type: ignore[no-untyped-def]
    """The matcher as before match_many: one ``match`` per candidate."""
    from kse.frontend import MnnRatioMatcher

    class PerPair(MnnRatioMatcher):
        match_many = None

    return PerPair()


def _old_pool(idx, paths, root, kw):  # type: ignore[no-untyped-def]
    """The pool as it ran before this change: numpy's BLAS left at its default threads."""
    from contextlib import nullcontext

    from kse.frontend import parallel, pipeline

    saved = parallel.blas_threads
    parallel.blas_threads = lambda n: nullcontext()  # type: ignore[assignment]
    try:
        return pipeline.localize_images(idx, paths, root, **kw)
    finally:
        parallel.blas_threads = saved


def _peer(root, m, paths) -> float:  # type: ignore[no-untyped-def]
    from kse.frontend import ReferenceIndex, SiftExtractor
    from kse.frontend.parallel import blas_threads
    from kse.frontend.verify import VerifyConfig, verify_matches

    idx = ReferenceIndex.load(root)
    ext, vc = SiftExtractor(2000), VerifyConfig()
    prev = cv2.getNumThreads()
    cv2.setNumThreads(1)
    with blas_threads(1):
        t0 = time.perf_counter()
        for p in paths:
            fq = ext.extract(cv2.imread(str(m.resolve(p))))
            cand, _ = idx.retrieve(idx.global_descriptor(fq)[None], 10)
            for r in cand[0]:
                fr = idx.features(int(r))
                kq, kr = _bf_pairs(fq.descriptors, fr.descriptors, 0.8)
                verify_matches(fq.keypoints[kq], fr.keypoints[kr], vc)
        t = (time.perf_counter() - t0) / len(paths)
    cv2.setNumThreads(prev)
    idx.close()
    return t


def _stage_profile(idx, m, labels, paths) -> str:  # type: ignore[no-untyped-def]
    """Where one core's time goes per image on the current path (the stages of
    pipeline._one_query timed one by one; the rest: D_kpm classes, the result row)."""
    from kse.frontend import MnnRatioMatcher, SiftExtractor, read_image
    from kse.frontend.parallel import blas_threads
    from kse.frontend.semantics import keypoint_classes
    from kse.frontend.verify import VerifyConfig, verify_matches

    ext, mt, vc = SiftExtractor(2000), MnnRatioMatcher(), VerifyConfig()
    t = dict.fromkeys(("read", "sift", "retrieve", "ref", "match", "verify", "rest"), 0.0)
    prev = cv2.getNumThreads()
    cv2.setNumThreads(1)
    with blas_threads(1):
        for p in paths:  # a fresh index, as in the runs above: the cache fills as it goes
            c = [time.perf_counter()]
            img = read_image(m.resolve(p))
            lab = labels.labels(img, p)
            c.append(time.perf_counter())
            fq = ext.extract(img)
            c.append(time.perf_counter())
            cand, _ = idx.retrieve(idx.global_descriptor(fq)[None], 10)
            c.append(time.perf_counter())
            refs = [idx.features(int(j)) for j in cand[0]]
            c.append(time.perf_counter())
            raw = mt.match_many(fq, refs)
            c.append(time.perf_counter())
            for fr, mm in zip(refs, raw, strict=True):
                verify_matches(fq.keypoints[mm.idx_q], fr.keypoints[mm.idx_r], vc)
            c.append(time.perf_counter())
            keypoint_classes(lab, fq.keypoints, fq.image_size)
            c.append(time.perf_counter())
            for k, a, b in zip(t, c[:-1], c[1:], strict=True):
                t[k] += b - a
    cv2.setNumThreads(prev)
    idx.close()
    for k in t:
        t[k] /= len(paths)
    names = {
        "read": "image and label-map decoding", "sift": "SIFT (OpenCV detectAndCompute)",
        "retrieve": "VLAD + retrieval", "ref": "reference features (cache)",
        "match": "matching (match_many, 10 candidates)",
        "verify": "verification (USAC F + H, 10 pairs)",
        "rest": "D_kpm classes",
    }  # fmt: skip
    rows = ["| stage, one core (current path) | ms/image |", "|---|---:|"]
    rows += [f"| {names[k]} | {1e3 * v:.1f} |" for k, v in t.items()]
    rows.append(f"| sum | {1e3 * sum(t.values()):.0f} |")
    return "\n".join(rows)


def _bf_pairs(q: np.ndarray, r: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(q, r, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(r, q)}
    keep = [
        (a.queryIdx, a.trainIdx) for a, b in (p for p in fwd if len(p) == 2)
        if a.distance < ratio * b.distance and back.get(a.trainIdx) == a.queryIdx
    ]  # fmt: skip
    arr = np.array(keep, np.int64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def _retrieval_section(quick: bool) -> str:
    from kse.frontend import GlobalIndex
    from kse.frontend.retrieval import faiss_available

    n, d, top = 100_000, 256, 10
    rng = np.random.default_rng(0)
    db = rng.standard_normal((n, d), dtype=np.float32)
    q1 = rng.standard_normal((1, d), dtype=np.float32)
    qb = rng.standard_normal((100, d), dtype=np.float32)
    reps = 3 if quick else 10
    idx = GlobalIndex(db, backend="numpy")
    dbn = idx.db

    def brute(q: np.ndarray) -> np.ndarray:
        qn = q / np.linalg.norm(q, axis=1, keepdims=True)
        return np.argsort(-(qn @ dbn.T), axis=1)[:, :top]

    np.testing.assert_array_equal(idx.search(qb, top)[0], brute(qb))

    def row(name: str, one, many) -> str:  # type: ignore[no-untyped-def]
        return f"| {name} | {1e3 * _best(one, reps):.2f} | {1e3 * _best(many, reps):.1f} |"

    rows = [
        f"| search, {n:,} refs x {d}-D, top-{top} | 1 query (ms) | 100 queries (ms) |",
        "|---|---:|---:|",
        row(
            "kse GlobalIndex numpy (argpartition)",
            lambda: idx.search(q1, top),
            lambda: idx.search(qb, top),
        ),
        row("peer: brute-force numpy cosine + full sort", lambda: brute(q1), lambda: brute(qb)),
    ]
    if faiss_available():
        fidx = GlobalIndex(db, backend="faiss")
        assert np.array_equal(fidx.search(qb, top)[0], idx.search(qb, top)[0])
        rows.append(
            row(
                "kse GlobalIndex faiss (IndexFlatIP)",
                lambda: fidx.search(q1, top),
                lambda: fidx.search(qb, top),
            )
        )
    else:
        rows.append("| kse GlobalIndex faiss | not installed | not installed |")
    return "\n".join(rows)


def run(quick: bool) -> str:
    return (
        "## frontend\n\nSIFT + matching on simulator renders at 960x600; retrieval over "
        "synthetic unit descriptors (best of several runs; results checked equal); world seed "
        f"{_world_seed()}.\n\n"
        + _features_section(quick)
        + "\n\n"
        + _pipeline_section(quick)
        + "\n\n"
        + _retrieval_section(quick)
        + "\n"
    )
