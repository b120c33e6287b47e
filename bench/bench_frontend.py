# SPDX-License-Identifier: Apache-2.0
"""Front-end benchmark: SIFT extraction + matching at 960x600 on images rendered from the
simulator (peer: OpenCV's BFMatcher knnMatch + ratio test), and retrieval latency over 100,000
synthetic references (peers: brute-force numpy cosine with a full sort; faiss IndexFlatIP where
installed)."""

from __future__ import annotations

import time

import cv2
import numpy as np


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

    world = build_world(SimConfig.load(profile="quick"))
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
    from kse.frontend import MnnRatioMatcher, SiftExtractor

    n = 4 if quick else 12
    imgs = _images(n)
    ext = SiftExtractor(max_keypoints=2000)
    mt = MnnRatioMatcher(ratio=0.8)
    t0 = time.perf_counter()
    feats = [ext.extract(im) for im in imgs]
    t_ext = (time.perf_counter() - t0) / n
    pairs = [(feats[i], feats[i + 1]) for i in range(n - 1)]
    reps = 1 if quick else 3
    t_kse = _best(lambda: [mt.match(a, b) for a, b in pairs], reps) / len(pairs)
    t_cv = _best(
        lambda: [_bf_ratio(a.descriptors, b.descriptors, 0.8) for a, b in pairs], reps
    ) / len(pairs)
    n_kse = np.mean([len(mt.match(a, b)) for a, b in pairs])
    n_cv = np.mean([_bf_ratio(a.descriptors, b.descriptors, 0.8) for a, b in pairs])
    kp = np.mean([len(f) for f in feats])
    rows = [
        "| step (960x600, SIFT 2000 kp) | kse | peer: cv2.BFMatcher knnMatch + ratio + MNN |",
        "|---|---:|---:|",
        f"| SIFT extraction (ms/image, {kp:.0f} kp avg) | {1e3 * t_ext:.1f} | (same) |",
        f"| MNN + ratio matching (ms/pair) | {1e3 * t_kse:.1f} | {1e3 * t_cv:.1f} |",
        f"| matches per consecutive pair | {n_kse:.0f} | {n_cv:.0f} |",
        f"| images/s, extract + 1 match | {1 / (t_ext + t_kse):.2f} | {1 / (t_ext + t_cv):.2f} |",
        f"| images/s, extract + top-10 matches | {1 / (t_ext + 10 * t_kse):.2f} | "
        f"{1 / (t_ext + 10 * t_cv):.2f} |",
    ]
    return "\n".join(rows)


def _pipeline_section(quick: bool) -> str:
    """kse match's per-image path (SIFT 2000, VLAD, top-10 MNN matching, USAC verification of
    every pair) at 960x600: one thread (OpenCV's threads off: one core), the thread pool over
    all usable cores, and the peer (cv2.BFMatcher knnMatch + ratio + MNN, then the same
    verification), serial."""
    import tempfile
    from pathlib import Path

    from kse.frontend import PngLabels, SiftExtractor, VladConfig, build_index, read_manifest
    from kse.frontend.pipeline import default_jobs, localize_images
    from kse.frontend.verify import VerifyConfig, verify_matches
    from kse.sim import SimConfig, build_world
    from kse.sim.render import render_traversals

    n_q = 6 if quick else 16
    world = build_world(SimConfig.load(profile="quick"))
    ref = world.traversal("ref_sunny")
    q = world.traversal("eval_sunny")
    frames = {
        "ref_sunny": np.flatnonzero((ref.s > 60) & (ref.s < 60 + 2 * n_q + 20))[::2],
        "eval_sunny": np.flatnonzero((q.s > 66) & (q.s < 66 + 2 * n_q))[:n_q],
    }
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        mf = render_traversals(world, out, list(frames), frames, (960, 600), progress=False)
        m = read_manifest(mf)
        labels = PngLabels(out / "labels")
        vlad = VladConfig(n_clusters=16, pca_dim=32, max_train_descriptors=20_000)
        idx = build_index(m, out / "index", SiftExtractor(2000), labels, vlad, progress=False)
        qs = m.select("query")[0]
        jobs = default_jobs()
        kw = {"labels": labels, "top_n": 10, "progress": False}
        times, results = {}, {}
        for name, j in (("1", 1), ("n", jobs)):
            prev = cv2.getNumThreads()
            if j == 1:
                cv2.setNumThreads(1)  # the one-core path
            t0 = time.perf_counter()
            results[name] = localize_images(idx, qs.paths, m.root, jobs=j, **kw)  # type: ignore[arg-type]
            times[name] = (time.perf_counter() - t0) / len(qs)
            cv2.setNumThreads(prev)
        assert np.array_equal(results["1"].kp_q, results["n"].kp_q)
        ext, vc = SiftExtractor(2000), VerifyConfig()
        cv2.setNumThreads(1)
        t0 = time.perf_counter()
        for p in qs.paths:
            fq = ext.extract(cv2.imread(str(m.resolve(p))))
            cand, _ = idx.retrieve(idx.global_descriptor(fq)[None], 10)
            for r in cand[0]:
                fr = idx.features(int(r))
                kq, kr = _bf_pairs(fq.descriptors, fr.descriptors, 0.8)
                verify_matches(fq.keypoints[kq], fr.keypoints[kr], vc)
        t_peer = (time.perf_counter() - t0) / len(qs)
        cv2.setNumThreads(prev)
        idx.close()
    rows = [
        f"| kse match path (960x600, SIFT 2000, top-10, verified), {len(qs)} queries | "
        "ms/image | images/s |",
        "|---|---:|---:|",
        f"| kse, 1 job, OpenCV 1 thread (one core) | {1e3 * times['1']:.0f} | "
        f"{1 / times['1']:.2f} |",
        f"| kse, {jobs} jobs (thread pool over frames) | {1e3 * times['n']:.0f} | "
        f"{1 / times['n']:.2f} |",
        f"| peer: cv2.BFMatcher knnMatch + ratio + MNN, same verification, one core | "
        f"{1e3 * t_peer:.0f} | {1 / t_peer:.2f} |",
        "| target (issue 10): >= 12 images/s on 2 cores | | 12 |",
    ]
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
        "synthetic unit descriptors (best of several runs; results checked equal).\n\n"
        + _features_section(quick)
        + "\n\n"
        + _pipeline_section(quick)
        + "\n\n"
        + _retrieval_section(quick)
        + "\n"
    )
