# SPDX-License-Identifier: Apache-2.0
"""Soak: 10^6 steps for every filter x gating (white and correlated fix errors) through the
whole-traversal runner, on a drive with outlier fixes, 60 s gaps without fixes and stops.

Each combination runs as 10 consecutive traversals of 10^5 steps (as a long-lived process would
call run_track), and the table reports, per combination: us per step, NaN or infinite outputs
(must be 0), the filter's repair counters (failed factorisations are repaired and counted, never
hidden), restarts, and the growth of the process's resident memory between the 2nd and the
10th traversal (flat memory: a leak of even 100 bytes per step would show as ~80 MB). The peer
is the same run with no outliers, gaps or stops (the cost of the abuse itself)."""

from __future__ import annotations

import os
import resource
import time

import numpy as np

import kse

STEPS = 100_000  # per traversal
CHUNKS = 10  # traversals per combination: 10^6 steps


def _rss_mb() -> float:
    """Current resident set size in MiB (Linux /proc; falls back to the peak)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _drive(n: int, seed: int, abuse: bool):
    """A 10 Hz drive: curves, stops of 30 s every 5,000 steps, a 60 s gap without fixes every
    20,000 steps, 2 % outlier fixes 0.2-5 km off; K = 3 mixtures with a heavy third component."""
    rng = np.random.default_rng(seed)
    dt = np.full(n, 0.1)
    speed = np.full(n, 10.0)
    if abuse:
        for s in range(2_000, n, 5_000):
            speed[s : s + 300] = 0.0  # 30 s stop
        for g in range(10_000, n, 20_000):
            dt[g] = 60.0  # 60 s gap
    t = np.cumsum(dt) - dt[0]
    th = 0.3 + np.cumsum(rng.normal(0, 0.01, n))
    step = (speed * dt)[:, None] * np.c_[np.cos(th), np.sin(th)]
    step[dt > 1.0] = 0.0  # parked during the gap
    pos = np.cumsum(step, axis=0)
    fixes = pos + rng.normal(size=(n, 2)) * 1.5
    if abuse:
        out = rng.random(n) < 0.02
        ang = rng.uniform(0, 2 * np.pi, n)
        fixes[out] += rng.uniform(200, 5_000, n)[out, None] * np.c_[np.cos(ang), np.sin(ang)][out]
        fixes[rng.random(n) < 0.05] = np.nan  # missing fixes
    w = np.array([0.7, 0.25, 0.05])
    sig = np.array([[1.0, 2.0], [3.0, 5.0], [400.0, 400.0]])
    mix = np.broadcast_to(np.c_[w, sig, np.zeros(3)], (n, 3, 4)).copy()
    return t, fixes, mix


COMBOS = [
    ("spf", "none"),
    ("spf", "chi2"),
    ("spf", "gm"),
    ("spf", "mixture_chi2"),
    ("gsf", "none"),
    ("gsf", "chi2"),
    ("gsf", "gm"),
    ("gsf", "mixture_chi2"),
]


def _soak(filt: str, gating: str, share: float, abuse: bool, chunks: int, steps: int) -> dict:
    cfg = kse.TrackConfig(
        filter=filt, gating=gating, reject_level=0.0 if gating == "none" else 0.01
    )
    cfg.error_share = share
    cfg.error_tau = 10.0
    cfg.error_max_sigma = 5.0
    bad = repairs = restarts = rejected = 0
    elapsed = 0.0
    rss: list[float] = []
    for c in range(chunks):
        t, fixes, mix = _drive(steps, seed=1000 + c, abuse=abuse)
        t0 = time.perf_counter()
        res = kse.run_track(t, fixes, mix, cfg)
        elapsed += time.perf_counter() - t0
        states, covs = np.asarray(res.states), np.asarray(res.covs)
        bad += int(
            (~np.isfinite(states)).any(axis=1).sum() + (~np.isfinite(covs)).any(axis=(1, 2)).sum()
        )
        ctr = res.counters
        repairs += ctr.posterior_repairs + ctr.predict_recoveries + ctr.numerical_resets
        restarts += res.n_restarts
        rejected += res.n_rejected
        del res, states, covs
        rss.append(_rss_mb())
    growth = rss[-1] - rss[1] if len(rss) > 1 else 0.0
    return {
        "us": elapsed / (chunks * steps) * 1e6,
        "bad": bad,
        "repairs": repairs,
        "restarts": restarts,
        "rejected": rejected,
        "growth": growth,
    }


def run(quick: bool) -> str:
    chunks, steps = (3, 20_000) if quick else (CHUNKS, STEPS)
    total = chunks * steps
    lines = [
        "## Soak: run_track, every filter x gating",
        "",
        f"{total:,} steps per row ({chunks} traversals of {steps:,}), 10 Hz, K = 3 mixtures; "
        "abuse = 2 % outliers 0.2-5 km off, 5 % missing fixes, a 30 s stop every 500 s, a 60 s gap "
        "every 2,000 s; peer = the same filter on the clean drive. load "
        f"{os.getloadavg()[0]:.1f}.",
        "",
        "| filter | gating | fix errors | us/step abuse | us/step peer | non-finite | repairs | "
        "restarts | rejected | RSS growth (MiB) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for filt, gating in COMBOS:
        for share, name in ((0.0, "white"), (0.5, "correlated")):
            a = _soak(filt, gating, share, True, chunks, steps)
            p = _soak(filt, gating, share, False, 1, steps)
            lines.append(
                f"| {filt} | {gating} | {name} | {a['us']:.2f} | {p['us']:.2f} | {a['bad']} | "
                f"{a['repairs']} | {a['restarts']} | {a['rejected']:,} | {a['growth']:+.1f} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(run(quick=True))
