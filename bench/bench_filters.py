# SPDX-License-Identifier: Apache-2.0
"""Filters: us per step of kse's SPF (square-root UKF) and GSF (K = 3, cap 3) through the
whole-traversal runner, a 10,000-step traversal from Python, against FilterPy's
UnscentedKalmanFilter on the same CTRV problem, in the same run; and the online kse.Tracker's
step() latency (p50 / p99 per call through the Python binding) against FilterPy's UKF
predict + update step."""

from __future__ import annotations

import os
import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

import kse


def _problem(n: int, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    dt = 0.1
    t = np.arange(n) * dt
    th = 0.3 + np.cumsum(rng.normal(0, 0.01, n))
    pos = np.cumsum(8.0 * dt * np.c_[np.cos(th), np.sin(th)], axis=0)
    fixes = pos + rng.normal(size=(n, 2)) * 2.0
    w = rng.dirichlet(np.ones(k) * 2, size=n)
    sig = rng.uniform(0.5, 3.0, (n, k, 2)) * (1 + np.arange(k))[None, :, None]
    mix = np.concatenate([w[..., None], sig, rng.uniform(-0.5, 0.5, (n, k, 1))], axis=-1)
    return t, fixes, mix, pos


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _filterpy_us_per_step(t, fixes, mix, steps: int) -> float:
    step = _filterpy_step(fixes, mix)
    t0 = time.perf_counter()
    for i in range(1, steps):
        step(i)
    return (time.perf_counter() - t0) / (steps - 1) * 1e6


def run(quick: bool) -> str:
    n = 10_000
    reps = 3 if quick else 15
    t, fixes, mix1, gt = _problem(n, 1)
    _, _, mix3, _ = _problem(n, 3)
    spf_cfg = kse.TrackConfig(filter="spf")
    gsf_cfg = kse.TrackConfig(filter="gsf", gsf={"max_components": 3})
    spf_s = _best(lambda: kse.run_track(t, fixes, mix1, spf_cfg), reps)
    gsf_s = _best(lambda: kse.run_track(t, fixes, mix3, gsf_cfg), max(3, reps // 3))
    gsf_sal = kse.TrackConfig(filter="gsf", gsf={"max_components": 3, "merge": "salmond"})
    gsf_sal_s = _best(lambda: kse.run_track(t, fixes, mix3, gsf_sal), max(3, reps // 3))
    gsf_gm = kse.TrackConfig(
        filter="gsf", gsf={"max_components": 3}, gating="gm", reject_level=0.01
    )
    gsf_gm_s = _best(lambda: kse.run_track(t, fixes, mix3, gsf_gm, gt), max(3, reps // 3))
    spf_c = kse.TrackConfig(filter="spf", error_share=0.5, error_tau=5.0)
    spf_c_s = _best(lambda: kse.run_track(t, fixes, mix1, spf_c), reps)
    gsf_c = kse.TrackConfig(filter="gsf", gsf={"max_components": 3}, error_share=0.5, error_tau=5.0)
    gsf_c_s = _best(lambda: kse.run_track(t, fixes, mix3, gsf_c), max(3, reps // 3))
    gsf_c_gt = _best(lambda: kse.run_track(t, fixes, mix3, gsf_c, gt), max(3, reps // 3))
    # the scale bank (kse.track.bank): 9 Trackers weighed in Python, on the first nb steps, against
    # the one GSF with the online noise scale (W = 20) on the same steps
    from kse.track.bank import run_track_bank

    nb = 300 if quick else 2000
    gsf_w = kse.TrackConfig(filter="gsf", gsf={"max_components": 3}, noise_scale_window=20)
    gsf_w_s = _best(lambda: kse.run_track(t[:nb], fixes[:nb], mix3[:nb], gsf_w), 3)
    bank_s = _best(
        lambda: run_track_bank(t[:nb], fixes[:nb], mix3[:nb], gsf_cfg), 1 if quick else 2
    )
    fp_steps = 300 if quick else 2000
    fp_us = _filterpy_us_per_step(t, fixes, mix1, fp_steps)
    spf_us, gsf_us = spf_s / n * 1e6, gsf_s / n * 1e6
    rows = [
        (
            "SPF (square-root UKF), K = 1",
            f"{spf_us:.2f}",
            f"{fp_us:.1f}",
            f"{fp_us / spf_us:.0f}x",
            "<= 2 us, >= 100x",
            "yes" if spf_us <= 2 and fp_us / spf_us >= 100 else "no",
        ),
        (
            "GSF, K = 3, cap 3 (Runnalls merging, default)",
            f"{gsf_us:.2f}",
            "-",
            "-",
            "<= 8 us",
            "yes" if gsf_us <= 8 else "no",
        ),
        (
            "GSF, K = 3, cap 3 (Salmond merging)",
            f"{gsf_sal_s / n * 1e6:.2f}",
            "-",
            "-",
            "<= 8 us",
            "yes" if gsf_sal_s / n * 1e6 <= 8 else "no",
        ),
        (
            "GSF, K = 3, cap 3, GM gating 1 %, + credibility",
            f"{gsf_gm_s / n * 1e6:.2f}",
            "-",
            "-",
            "-",
            "-",
        ),
        (
            "SPF + correlated fix-error state (7 states), K = 1",
            f"{spf_c_s / n * 1e6:.2f}",
            "-",
            "-",
            "<= 2 us",
            "yes" if spf_c_s / n * 1e6 <= 2 else "no",
        ),
        (
            "GSF + correlated fix-error state, K = 3, cap 3",
            f"{gsf_c_s / n * 1e6:.2f}",
            "-",
            "-",
            "<= 10 us",
            "yes" if gsf_c_s / n * 1e6 <= 10 else "no",
        ),
        (
            "the same + truth: exact HPD level + NEES per step",
            f"{gsf_c_gt / n * 1e6:.2f}",
            "-",
            "-",
            "-",
            "-",
        ),
        (
            f"GSF, K = 3, cap 3, online noise scale W = 20 ({nb:,} steps)",
            f"{gsf_w_s / nb * 1e6:.2f}",
            "-",
            "-",
            "-",
            "-",
        ),
        (
            f"scale bank: 9 of the same GSF without W, weighed in Python ({nb:,} steps)",
            f"{bank_s / nb * 1e6:.0f}",
            "-",
            f"{bank_s / gsf_w_s:.0f}x the W = 20 GSF's time",
            "-",
            "-",
        ),
        (
            "10,000-step traversal from Python (SPF), ms",
            f"{spf_s * 1e3:.1f}",
            f"{fp_us * n / 1e3:.0f}",
            f"{fp_us * n / 1e6 / spf_s:.0f}x",
            "<= 50 ms",
            "yes" if spf_s * 1e3 <= 50 else "no",
        ),
    ]
    out = [
        "## filters",
        "",
        f"CTRV traversal, N = {n:,}, a fix every step (dt = 0.1 s); kse.run_track (C++ runner, GIL "
        f"released, best of {reps}) vs filterpy.kalman.UnscentedKalmanFilter (same sigma-point "
        f"parameters alpha = 0.5, beta = 2, kappa = 0; {fp_steps} steps). Wall-clock times; "
        f"load average at start {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs.",
        "",
        "| case | kse (us/step) | FilterPy UKF (us/step) | speed-up | target | met |",
        "|---|---|---|---|---|---|",
    ]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    out += ["", *_tracker_step(t, fixes, mix1, mix3, 2000 if quick else n)]
    out += ["", *_stop_and_go(3 if quick else 10)]
    return "\n".join(out) + "\n"


def _step_latencies(step, n: int) -> np.ndarray:
    """us per call of step(i) for i in 1..n-1 (perf_counter_ns around each call)."""
    out = np.empty(n - 1)
    clock = time.perf_counter_ns
    for i in range(1, n):
        t0 = clock()
        step(i)
        out[i - 1] = clock() - t0
    return out / 1e3


def _filterpy_step(fixes, mix):  # type: ignore[no-untyped-def]
    """FilterPy's UKF on the CTRV problem: step(i) is one predict + update with fix i."""

    def fx(s, dt):
        x, y, h, v, w = s
        if abs(w) > 1e-9:
            return np.array(
                [
                    x + v / w * (np.sin(h + w * dt) - np.sin(h)),
                    y + v / w * (np.cos(h) - np.cos(h + w * dt)),
                    h + w * dt,
                    v,
                    w,
                ]
            )
        return np.array([x + v * dt * np.cos(h), y + v * dt * np.sin(h), h, v, w])

    pts = MerweScaledSigmaPoints(5, alpha=0.5, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(dim_x=5, dim_z=2, dt=0.1, fx=fx, hx=lambda s: s[:2], points=pts)
    ukf.x = np.array([fixes[0, 0], fixes[0, 1], 0.3, 8.0, 0.0])
    ukf.P = np.diag([4.0, 4.0, 0.25, 4.0, 0.01])
    noise = kse.CtrvNoise()

    def step(i: int) -> None:
        ukf.Q = kse.ctrv_process_noise(ukf.x[2], 0.1, noise)
        ukf.predict()
        _, sx, sy, rho = mix[i, 0]
        c, s = np.cos(ukf.x[2]), np.sin(ukf.x[2])
        m = np.array([[s, c], [-c, s]])
        rc = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
        ukf.update(fixes[i], R=m @ rc @ m.T)

    return step


def _tracker_step(t, fixes, mix1, mix3, n: int) -> list[str]:  # type: ignore[no-untyped-def]
    """p50 / p99 of Tracker.step over a drive (the start and its replay included) for the GSF
    with the correlated state (K = 3, cap 3) and the SPF (K = 1), against FilterPy's step."""
    cases = [
        (
            "Tracker.step, GSF + correlated fix-error state, K = 3, cap 3",
            kse.TrackConfig(filter="gsf", gsf={"max_components": 3}, error_share=0.5),
            mix3,
            20.0,
        ),
        ("Tracker.step, SPF, K = 1", kse.TrackConfig(filter="spf"), mix1, 5.0),
    ]
    lines = [
        f"Online steps through the Python binding (kse.Tracker.step(t, fix, mixture), one call per "
        f"frame of a {n:,}-step drive, every call timed; the rows popped outside the timing): "
        "p50 / p99 per call.",
        "",
        "| case | p50 (us) | p99 (us) | FilterPy UKF p50 / p99 (us) | target (p50, p99) | met |",
        "|---|---|---|---|---|---|",
    ]
    fp = _step_latencies(_filterpy_step(fixes, mix1), min(n, 3000))
    fp50, fp99 = np.percentile(fp, [50, 99])
    for name, cfg, mix, target in cases:
        tr = kse.Tracker(cfg)
        tr.step(t[0], fixes[0], mix[0])
        lat = _step_latencies(lambda i, tr=tr, mix=mix: tr.step(t[i], fixes[i], mix[i]), n)
        tr.pop_final()
        p50, p99 = np.percentile(lat, [50, 99])
        lines.append(
            f"| {name} | {p50:.2f} | {p99:.2f} | {fp50:.1f} / {fp99:.1f} | <= {target:.0f} us | "
            f"{'yes' if p99 <= target else 'no'} |"
        )
    return lines


def _car_drive(rng: np.random.Generator, stop_frames: bool):
    """40 s at 10 m/s, braking 2 m/s^2, a 30 s stop, 1.5 m/s^2 up to 10 m/s, 40 s; frames every
    metre (plus one a second at the stop if stop_frames); fixes with 1-3 m Gaussian noise."""
    dt = 0.01
    v = np.r_[np.full(4000, 10.0), 10 - 2 * dt * np.arange(500), np.zeros(3000)]
    v = np.r_[v, 1.5 * dt * np.arange(667), np.full(4000, 10.0)]
    tt = np.arange(v.size) * dt
    th = 0.3 + np.cumsum(v * 0.01 * np.sin(2 * np.pi * tt / 60 + rng.uniform(0, 6.3))) * dt
    xy = np.cumsum(v[:, None] * np.c_[np.cos(th), np.sin(th)], axis=0) * dt
    dist = np.cumsum(v) * dt
    sel = np.unique(np.searchsorted(dist, np.arange(0.0, dist[-1], 1.0)))
    if stop_frames:
        sel = np.unique(np.r_[sel, np.flatnonzero(v == 0)[::100]])
    sig = rng.uniform(1.0, 3.0, sel.size)
    fixes = xy[sel] + rng.normal(size=(sel.size, 2)) * sig[:, None]
    return tt[sel], xy[sel], fixes, np.c_[np.ones(sel.size), sig, sig, np.zeros(sel.size)]


def _stop_and_go(runs: int) -> list[str]:
    old = kse.TrackConfig(
        max_predict_dt=1e9,
        reinit_gap=np.inf,
        init_window=1e-9,
        canonical_speed=False,
        process_noise=kse.CtrvNoise(sigma_accel=1.0, sigma_yaw_accel=0.5),
    )
    lines = [
        f"Stop-and-go car drive (SPF, {runs} runs, fixed seeds): d_err against the fixes' mean "
        "error, largest |theta_dot|, 95.4 % credibility; 'before' = sub-steps, re-initialisation, "
        "baseline start and canonical speed off, old process noise (1 m/s^2, 0.5 rad/s^2).",
        "",
        "| drive | runner | d_err (m) | fix error (m) | max abs theta_dot (rad/s) | cred 95.4 % "
        "| us/step |",
        "|---|---|---|---|---|---|---|",
    ]
    for stop_frames in (False, True):
        for name, cfg in (("before", old), ("after (defaults)", kse.TrackConfig())):
            rng = np.random.default_rng(5)
            d, fe, yaw, cred, sec, steps = [], [], [], [], 0.0, 0
            for _ in range(runs):
                t, gt, fixes, mix = _car_drive(rng, stop_frames)
                t0 = time.perf_counter()
                res = kse.run_track(t, fixes, mix, cfg, gt)
                sec += time.perf_counter() - t0
                steps += t.size
                d.append(res.d_err)
                fe.append(np.linalg.norm(fixes - gt, axis=1).mean())
                yaw.append(np.abs(res.states[res.initialized, 4]).max())
                cred.append(res.credibility[1])
            drive = (
                "frames at the stop (1/s)" if stop_frames else "no frames at the stop (30 s gap)"
            )
            lines.append(
                f"| {drive} | {name} | {np.mean(d):.2f} (max {np.max(d):.2f}) | {np.mean(fe):.2f} "
                f"| {np.max(yaw):.1f} | {np.mean(cred):.3f} | {sec / steps * 1e6:.2f} |"
            )
    return lines


if __name__ == "__main__":
    print(run(quick=True))
