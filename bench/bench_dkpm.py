# SPDX-License-Identifier: Apache-2.0
"""D_kpm builder (C++, kse.build_dkpm_batch) against a plain numpy reference, per pair."""

from __future__ import annotations

import time

import numpy as np

import kse

N, LEN, SIZE = 2048, 256, (960, 600)


def _pairs(b: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    m = b * N
    return {
        "offsets": np.arange(b + 1, dtype=np.int64) * N,
        "kp_q": (rng.uniform(0, 1, (m, 2)) * [SIZE[0] - 1, SIZE[1] - 1]).astype(np.float32),
        "kp_r": (rng.uniform(0, 1, (m, 2)) * [SIZE[0] - 1, SIZE[1] - 1]).astype(np.float32),
        "scores": rng.uniform(0, 1, m).astype(np.float32),
        "class_q": rng.integers(0, 19, m).astype(np.uint8),
        "class_r": rng.integers(0, 19, m).astype(np.uint8),
    }


def _numpy_one(d: dict[str, np.ndarray], a: int, b: int) -> np.ndarray:
    s = d["scores"][a:b]
    if not (np.all(s >= 0) and np.all(s <= 1)):
        raise ValueError("scores")
    order = a + np.argsort(-s, kind="stable")[:LEN]
    rows = np.zeros((LEN, 7), np.float32)
    k = order.size
    scale = np.array([SIZE[0] - 1, SIZE[1] - 1], np.float32)
    rows[:k, 0:2] = d["kp_q"][order] / scale
    rows[:k, 2:4] = d["kp_r"][order] / scale
    rows[:k, 4] = d["scores"][order]
    rows[:k, 5] = d["class_q"][order]
    rows[:k, 6] = d["class_r"][order]
    return rows


def _time(fn, reps: int) -> float:
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def run(quick: bool) -> str:
    rng = np.random.default_rng(0)
    b = 64 if quick else 512
    d = _pairs(b, rng)

    def cpp_batch() -> None:
        kse.build_dkpm_batch(
            d["offsets"], d["kp_q"], d["kp_r"], d["scores"], d["class_q"], d["class_r"], SIZE,
            SIZE, LEN,
        )  # fmt: skip

    def cpp_single() -> None:
        for i in range(b):
            a, e = i * N, (i + 1) * N
            kse.build_dkpm(
                d["kp_q"][a:e], d["kp_r"][a:e], d["scores"][a:e], SIZE, SIZE,
                class_q=d["class_q"][a:e], class_r=d["class_r"][a:e], len=LEN,
            )  # fmt: skip

    sizes = np.array(SIZE, np.int32)

    def core_only() -> None:  # the binding without the Python wrapper's argument checks
        kse._core._build_dkpm_batch(
            d["offsets"], d["kp_q"], d["kp_r"], d["scores"], d["class_q"], d["class_r"], sizes,
            sizes, LEN,
        )  # fmt: skip

    def numpy_ref() -> None:
        for i in range(b):
            _numpy_one(d, i * N, (i + 1) * N)

    rows, _, _ = kse.build_dkpm_batch(
        d["offsets"], d["kp_q"], d["kp_r"], d["scores"], d["class_q"], d["class_r"], SIZE, SIZE,
        LEN,
    )  # fmt: skip
    assert np.array_equal(rows[3], _numpy_one(d, 3 * N, 4 * N))
    reps = 3 if quick else 7
    t_batch = _time(cpp_batch, reps) / b
    t_core = _time(core_only, reps) / b
    t_single = _time(cpp_single, reps) / b
    t_np = _time(numpy_ref, max(2, reps // 2)) / b
    us = 1e6
    lines = [
        "## dkpm",
        "",
        f"D_kpm per pair, n = {N} matches, Len = {LEN}, {b} pairs (best of {reps}); "
        "target <= 30 us/pair. Peer: numpy reference (argsort kind='stable').",
        "",
        "| builder | us / pair | vs numpy |",
        "|---|---:|---:|",
        f"| kse.build_dkpm_batch (C++, GIL released, one call) | {t_batch * us:.1f} | "
        f"{t_np / t_batch:.1f}x |",
        f"| kse._core._build_dkpm_batch (the binding, no Python checks) | {t_core * us:.1f} | "
        f"{t_np / t_core:.1f}x |",
        f"| kse.build_dkpm (C++, one call per pair) | {t_single * us:.1f} | "
        f"{t_np / t_single:.1f}x |",
        f"| numpy reference | {t_np * us:.1f} | 1.0x |",
        "",
        f"Target D_kpm <= 30 us/pair: {'met' if t_batch * us <= 30 else 'NOT met'} "
        f"({t_batch * us:.1f} us). Target >= 10x numpy for the batch: "
        f"{'met' if t_np / t_batch >= 10 else 'NOT met'} ({t_np / t_batch:.1f}x).",
        "",
    ]
    return "\n".join(lines)
