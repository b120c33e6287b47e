# SPDX-License-Identifier: Apache-2.0
"""KSE-Net inference (eager, TorchScript, C++ libtorch) and training throughput, against the same
run's float32 GEMM rate (torch.mm) as the ceiling."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from kse.net.model import (
    KseNet,
    ModelConfig,
    count_flops,
    count_parameters,
    l2_penalty,
    mixture_nll,
)
from kse.net.predictor import export_model, load_model

ROOT = Path(__file__).resolve().parent.parent


def _best(fn, reps: int, inner: int) -> float:
    for _ in range(3):  # warm-up (TorchScript optimises on its first calls)
        fn()
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t) / inner)
    return best


def _gemm_rate(quick: bool) -> float:
    n = 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = _best(lambda: torch.mm(a, b), 3 if quick else 7, 2 if quick else 5)
    return 2 * n**3 / t


def _inputs(b: int, cfg: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(b, cfg.len, 7, generator=g)
    x[..., 5:] = torch.randint(0, 19, (b, cfg.len, 2), generator=g).float()
    return x, torch.ones(b, cfg.len, dtype=torch.bool)


def _cpp_app() -> Path | None:
    for d in (os.environ.get("KSE_BUILD_DIR"), ROOT / "build"):
        if d and (Path(d) / "kse_net_infer").is_file():
            return Path(d) / "kse_net_infer"
    return None


def _cpp_time(app: Path, model: Path, b: int, iters: int) -> float:
    out = subprocess.run(
        [str(app), str(model), "--bench", str(b), str(iters)],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    ).stdout.split()
    return float(out[out.index("us_per_call") + 1]) * 1e-6


def run(quick: bool) -> str:
    # One thread for every runtime and for the GEMM ceiling: comparable numbers on a shared
    # machine (the C++ program gets OMP_NUM_THREADS=1 too).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(quick)
    finally:
        torch.set_num_threads(threads)


def _run(quick: bool) -> str:
    torch.manual_seed(0)
    cfg = ModelConfig()
    net = KseNet(cfg).eval()
    flops = count_flops(cfg)
    gemm = _gemm_rate(quick)
    reps, big = (3, 2) if quick else (7, 5)
    rows: list[tuple[str, float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = export_model(net, Path(tmp) / "model.pt")
        scripted = load_model(path).module
        app = _cpp_app()
        for name, fn in (("eager", net), ("TorchScript", scripted)):
            with torch.no_grad():
                x1, m1 = _inputs(1, cfg)
                t1 = _best(lambda fn=fn, x1=x1, m1=m1: fn(x1, m1), reps, 20 if quick else 100)
                xb, mb = _inputs(256, cfg)
                tb = _best(lambda fn=fn, xb=xb, mb=mb: fn(xb, mb), reps, big)
            rows.append((name, t1, tb))
        if app is not None:
            t1 = _cpp_time(app, path, 1, 200 if quick else 1000)
            tb = _cpp_time(app, path, 256, 5 if quick else 20)
            rows.append(("C++ libtorch (kse_net_infer)", t1, tb))
    # Training throughput (paper defaults: batch 16, Adam, lambda_reg 5e-4).
    train_net = KseNet(cfg)
    opt = torch.optim.Adam(train_net.parameters(), lr=1e-3)
    xt, mt = _inputs(16, cfg)
    et = torch.randn(16, 2)

    def step() -> None:
        loss = mixture_nll(train_net(xt, mt), et) + 5e-4 * l2_penalty(train_net)
        opt.zero_grad()
        loss.backward()
        opt.step()

    t_step = _best(step, reps, 5 if quick else 20)
    lines = [
        "## model",
        "",
        f"KSE-Net defaults (K = {cfg.k}, Len = {cfg.len}, widths {cfg.point_widths} / "
        f"{cfg.head_widths}): {count_parameters(net):,} parameters, {flops / 1e6:.1f} MFLOP per "
        f"pair. Ceiling: torch.mm 1024^3 float32 = {gemm / 1e9:.1f} GFLOP/s. All runtimes and the "
        "ceiling on 1 thread. Targets: batch-1 <= 2 ms; batch-256 >= 25 % of the GEMM rate.",
        "",
        "| runtime | batch-1 latency (ms) | batch-256 (pairs/s) | batch-256 GFLOP/s | % of GEMM |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, t1, tb in rows:
        rate = 256 * flops / tb
        lines.append(
            f"| {name} | {t1 * 1e3:.3f} | {256 / tb:,.0f} | {rate / 1e9:.1f} | "
            f"{100 * rate / gemm:.0f} % |"
        )
    if _cpp_app() is None:
        lines.append(
            "| C++ libtorch | not built (set KSE_BUILD_DIR to a KSE_WITH_TORCH build) | | | |"
        )
    lines += [
        "",
        f"Training (batch 16, Adam, eq. 16 loss): {16 / t_step:,.0f} samples/s "
        f"({t_step * 1e3:.2f} ms per step).",
        "",
    ]
    return "\n".join(lines)
