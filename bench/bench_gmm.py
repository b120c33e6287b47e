# SPDX-License-Identifier: Apache-2.0
"""Tail threshold beta (eq. 14), chi2 threshold (eq. 12), probability levels: kse against its
peers in the same run.

Peer path for beta: scipy.optimize.brentq on the mixture survival function written with
scipy.special.ndtr, bracketed by the per-component quantiles (scipy.special.ndtri). Peer for the
chi2 threshold: scipy.special.chdtri. Peer for the exact HPD level: its Monte Carlo estimate with
4000 draws per fix (kse.eval.measurement.hpd_level(method="monte_carlo"), numpy). Mixtures: K = 3,
seeded, zero means, sigma in [0.1, 5] (rho in [-0.9, 0.9] for the levels).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
from scipy import optimize, special

import kse

TAIL = 0.005  # (1 - 0.99) / 2


def _best(fn: Callable[[], object], repeat: int) -> float:
    """Best wall time of `repeat` calls, seconds."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _scipy_beta(w: np.ndarray, s: np.ndarray, tail: float) -> float:
    q = s * special.ndtri(1.0 - tail)
    return optimize.brentq(
        lambda x: float(w @ special.ndtr(-x / s)) - tail, q.min(), q.max(), xtol=1e-14, rtol=1e-15
    )


def run(quick: bool) -> str:
    rng = np.random.default_rng(2024)
    n_batch = 10_000 if quick else 100_000
    n_single = 300 if quick else 2_000
    n_scipy = 100 if quick else 500
    repeat = 3 if quick else 5
    k = 3
    w = rng.dirichlet(np.ones(k), size=n_batch)
    s = rng.uniform(0.1, 5.0, size=(n_batch, k))
    m = np.zeros_like(s)
    g1 = [kse.Gmm1(weights=w[i], sigmas=s[i]) for i in range(n_single)]

    t_batch = _best(lambda: kse.tail_threshold_batch(w, m, s, TAIL), repeat) / n_batch
    cpu_batch = float("inf")  # process CPU time: not inflated by other processes' load
    for _ in range(repeat):
        c0 = time.process_time()
        kse.tail_threshold_batch(w, m, s, TAIL)
        cpu_batch = min(cpu_batch, time.process_time() - c0)
    cpu_batch /= n_batch
    t_single = _best(lambda: [kse.tail_threshold(g, TAIL) for g in g1], repeat) / n_single
    t_single_build = (
        _best(
            lambda: [
                kse.tail_threshold(kse.Gmm1(weights=w[i], sigmas=s[i]), TAIL)
                for i in range(n_single)
            ],
            repeat,
        )
        / n_single
    )
    t_scipy = (
        _best(lambda: [_scipy_beta(w[i], s[i], TAIL) for i in range(n_scipy)], repeat) / n_scipy
    )

    ours = kse.tail_threshold_batch(w[:n_scipy], m[:n_scipy], s[:n_scipy], TAIL)
    peer = np.array([_scipy_beta(w[i], s[i], TAIL) for i in range(n_scipy)])
    max_rel = float(np.max(np.abs(ours - peer) / peer))
    ref = kse.tail_threshold(kse.Gmm1(weights=[0.6, 0.3, 0.1], sigmas=[0.2, 0.5, 1.5]), TAIL)
    ref_err = abs(ref - 2.4672979624672196) / 2.4672979624672196

    n_chi = 20_000 if quick else 200_000
    t_chi = _best(lambda: [kse.chi2_quantile(0.99) for _ in range(n_chi)], repeat) / n_chi
    t_chdtri = _best(lambda: [special.chdtri(2, 0.01) for _ in range(n_chi)], repeat) / n_chi
    n_chi4 = n_chi // 10
    t_chi4 = _best(lambda: [kse.chi2_quantile(0.99, 4) for _ in range(n_chi4)], repeat) / n_chi4
    t_chdtri4 = _best(lambda: [special.chdtri(4, 0.01) for _ in range(n_chi4)], repeat) / n_chi4
    chi_err = abs(kse.chi2_quantile(0.99, 4) - special.chdtri(4, 0.01)) / special.chdtri(4, 0.01)

    # probability levels of N errors (GM marginalised) vs the same formula vectorised in numpy.
    params = np.stack([w, s, rng.uniform(0.1, 5.0, size=(n_batch, k)), np.zeros((n_batch, k))], -1)
    params[..., 3] = rng.uniform(-0.9, 0.9, size=(n_batch, k))
    e = rng.normal(0.0, 3.0, size=(n_batch, 2))

    def numpy_levels() -> np.ndarray:
        r = np.linalg.norm(e, axis=1)
        d = e / r[:, None]
        sx, sy, rho = params[..., 1], params[..., 2], params[..., 3]
        var = (sx * d[:, :1]) ** 2 + 2 * rho * sx * sy * d[:, :1] * d[:, 1:] + (sy * d[:, 1:]) ** 2
        return np.sum(params[..., 0] * special.erf(r[:, None] / np.sqrt(2 * var)), axis=1)

    t_lvl = _best(lambda: kse.probability_level_batch(params, e), repeat) / n_batch
    t_lvl_np = _best(numpy_levels, repeat) / n_batch
    lvl_err = float(np.max(np.abs(kse.probability_level_batch(params, e) - numpy_levels())))

    # Exact HPD level (K = 3, the same rows) vs its Monte Carlo estimate with 4000 draws per fix
    # (kse.eval.measurement, numpy): per fix, batched and single calls.
    from kse.eval import measurement as evaluation

    n_hpd = 2_000 if quick else 10_000
    n_hpd_single = 300 if quick else 2_000
    n_mc = 100 if quick else 500
    hp, he = params[:n_hpd], e[:n_hpd]
    t_hpd = _best(lambda: kse.hpd_level_batch(hp, he), repeat) / n_hpd
    cpu_hpd = float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        kse.hpd_level_batch(hp, he)
        cpu_hpd = min(cpu_hpd, time.process_time() - c0)
    cpu_hpd /= n_hpd
    g2 = [kse.Gmm2.from_params(params[i]) for i in range(n_hpd_single)]
    t_hpd_single = (
        _best(lambda: [kse.hpd_level(g, e[i]) for i, g in enumerate(g2)], repeat) / n_hpd_single
    )

    def mc_levels() -> np.ndarray:
        return evaluation.hpd_level(
            e[:n_mc], params[:n_mc], samples=4000, seed=1, method="monte_carlo"
        )

    t_hpd_mc = _best(mc_levels, repeat) / n_mc
    hpd_err = float(np.max(np.abs(kse.hpd_level_batch(params[:n_mc], e[:n_mc]) - mc_levels())))

    us = 1e6
    rows = [
        (f"beta, batched (per mixture, N={n_batch})", t_batch, t_scipy),
        ("beta, single call from Python (Gmm1 prebuilt)", t_single, t_scipy),
        ("beta, single call incl. Gmm1 construction", t_single_build, t_scipy),
        ("chi2 threshold nu=2, single call", t_chi, t_chdtri),
        ("chi2 threshold nu=4, single call", t_chi4, t_chdtri4),
        ("probability level, batched (per fix)", t_lvl, t_lvl_np),
        (f"exact HPD level, K=3, batched (us per fix, N={n_hpd})", t_hpd, t_hpd_mc),
        ("exact HPD level, K=3, single call from Python (Gmm2 prebuilt)", t_hpd_single, t_hpd_mc),
    ]
    peers = [
        "brentq + ndtr",
        "brentq + ndtr",
        "brentq + ndtr",
        "special.chdtri",
        "special.chdtri",
        "numpy/special.erf vectorised",
        "Monte Carlo 4000 draws (numpy)",
        "Monte Carlo 4000 draws (numpy)",
    ]
    lines = [
        "## gmm: tail threshold, chi2 threshold, probability levels",
        "",
        f"K = {k} mixtures, tail = {TAIL}; best of {repeat} runs; peers in the same process.",
        "",
        "| operation | kse (us) | peer | peer (us) | speed-up |",
        "|---|---:|---|---:|---:|",
    ]
    for (name, ours_t, peer_t), peer_name in zip(rows, peers, strict=True):
        lines.append(
            f"| {name} | {ours_t * us:.3f} | {peer_name} | {peer_t * us:.3f} | "
            f"{peer_t / ours_t:.0f}x |"
        )
    lines += [
        "",
        f"Agreement: max relative |beta_kse - beta_scipy| over {n_scipy} mixtures = {max_rel:.1e}; "
        f"reference beta relative error = {ref_err:.1e}; chi2 nu=4 relative error = {chi_err:.1e}; "
        f"max |level_kse - level_numpy| = {lvl_err:.1e}.",
        f"Batched beta CPU time (time.process_time): {cpu_batch * us:.3f} us per mixture; "
        f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs "
        "(wall times above include preemption).",
        f"Target (batched beta <= 1 us per mixture and >= 30x scipy): "
        f"{'met' if t_batch <= 1e-6 and t_scipy / t_batch >= 30 else 'NOT met'}.",
        f"Exact HPD level: batched CPU time {cpu_hpd * us:.1f} us per fix; max |exact - Monte "
        f"Carlo| over {n_mc} fixes = {hpd_err:.1e} (the estimate's standard error is <= 0.008).",
        f"Target (exact HPD level, K = 3, <= 20 us per fix, batched and single call): "
        f"{'met' if max(t_hpd, t_hpd_single) <= 20e-6 else 'NOT met'}.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run(quick=True))
