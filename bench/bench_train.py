# SPDX-License-Identifier: Apache-2.0
"""KSE-Net training throughput at the paper's protocol (batch 16, Len 256, Adam, eq. 16 loss,
gradient clip 5 as in the experiment): the packed path (TrainConfig.packed, KseNet.forward_packed)
against its peer in the same run, the padded path (KseNet.forward, the reference), for K = 1 and
K = 3, on one thread.

The rows are synthetic D_kpm whose valid-row counts follow the paper profile's training drives
(a third each sunny / night / snowy, normal with mean 105 / 17 / 25 and sd 35 / 8 / 10 rows,
clipped to [0, 256]; the paper profile's training rows hold 51 valid rows on average). Each path
runs kse.net.train's epoch loop (_train_epoch) over the same rows in the same order from the same
initial weights; the table gives the best of a few passes, and how far the packed path's
parameters are from the padded path's after 10 steps (float rounding: ~1e-7; over hundreds of
steps any rounding difference, a thread count's too, grows as Adam amplifies it).

A second table gives the cost of kse.net.repro's reproducible-training settings: an epoch of the
packed path (K = 3) pinned (ATen AVX2 kernels, MKL's COMPATIBLE branch, deterministic algorithms,
1 thread: what kse.net.train.train does) against native (the machine's own kernels, torch's
default threads; KSE_CPU_KERNELS=native), each in a fresh process (the kernels are chosen when
torch loads), both in this run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from kse.net.model import KseNet, ModelConfig, flush_denormals
from kse.net.train import TrainConfig, _Packed, _train_epoch

LEN = 256
BATCH = 16
HERE = Path(__file__).resolve().parent
PIN_VARS = ("KSE_CPU_KERNELS", "ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS",
            "ONEDNN_MAX_CPU_ISA")  # fmt: skip

# One timing in a fresh process: argv = a key of _MODES, rows, passes. Prints JSON: the best
# seconds per epoch and kse.net.repro.record().
_EPOCH_CHILD = """
import contextlib, json, sys, time
mode, n, passes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
from kse.net.repro import pin_cpu_kernels, record, training_numerics
pin_cpu_kernels()
import torch
sys.path.insert(0, sys.argv[4])
from bench_train import _rows, _setup
from kse.net.model import flush_denormals
from kse.net.train import _train_epoch
if mode == "native1":
    torch.set_num_threads(1)
rows = _rows(n)
cfg, model, net, optim = _setup(3, True)
numerics = training_numerics() if mode in ("pinned", "aten") else contextlib.nullcontext()
best = float("inf")
with flush_denormals(), numerics:
    rec = record()
    for _ in range(passes):
        t = time.perf_counter()
        _train_epoch(model, net, optim, cfg, rows, 0, 0, 1)
        best = min(best, time.perf_counter() - t)
print(json.dumps({"s": best, "record": rec}))
"""
# mode -> (table label, environment of the child); "pinned" and "aten" train under
# kse.net.repro.training_numerics (1 thread, deterministic), "native1" on 1 thread
_MODES = {
    "native": ("native", {"KSE_CPU_KERNELS": "native"}),
    "native1": ("native, 1 thread", {"KSE_CPU_KERNELS": "native"}),
    "aten": (
        "pinned, MKL's own path",
        {"KSE_CPU_KERNELS": "native", "ATEN_CPU_CAPABILITY": "avx2"},
    ),
    "pinned": ("**pinned** (kse's default)", {}),
}


def _rows(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = np.random.default_rng(seed)
    cond = g.integers(0, 3, n)
    mu, sd = np.array([105.0, 17.0, 25.0])[cond], np.array([35.0, 8.0, 10.0])[cond]
    valid = np.clip(np.round(g.normal(mu, sd)), 0, LEN).astype(np.int64)
    mask = np.arange(LEN)[None] < valid[:, None]
    x = np.zeros((n, LEN, 7), np.float32)
    x[..., :5] = g.random((n, LEN, 5))
    x[..., 5:] = g.integers(0, 19, (n, LEN, 2))
    x[~mask] = 0.0
    err = (g.standard_normal((n, 2)) * np.where(cond == 1, 20.0, 3.0)[:, None]).astype(np.float32)
    return torch.from_numpy(x), torch.from_numpy(mask), torch.from_numpy(err)


def _setup(k: int, packed: bool):
    cfg = TrainConfig(
        model=ModelConfig(k=k, len=LEN), batch_size=BATCH, grad_clip=5.0, packed=packed,
        progress=False,
    )  # fmt: skip
    torch.manual_seed(0)
    model = KseNet(cfg.model)
    optim = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    return cfg, model, (_Packed(model) if packed else model), optim


def _time(k: int, packed: bool, rows: tuple[torch.Tensor, ...], passes: int) -> float:
    cfg, model, net, optim = _setup(k, packed)
    best = np.inf
    with flush_denormals():
        for _ in range(passes):
            t = time.perf_counter()
            _train_epoch(model, net, optim, cfg, rows, 0, 0, 1)
            best = min(best, time.perf_counter() - t)
    return rows[0].shape[0] / best


def _params_after(k: int, packed: bool, rows: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """The parameters after one epoch over rows (10 steps), from the seeded initial weights."""
    cfg, model, net, optim = _setup(k, packed)
    with flush_denormals():
        _train_epoch(model, net, optim, cfg, rows, 0, 0, 1)
    return torch.cat([q.detach().flatten() for q in model.parameters()])


def run(quick: bool) -> str:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        text = _run(quick)
    finally:
        torch.set_num_threads(threads)
    return text + "\n" + _run_numerics(quick)


def _epoch_child(mode: str, n: int, passes: int) -> dict[str, object]:
    env = {**{k: v for k, v in os.environ.items() if k not in PIN_VARS}, **_MODES[mode][1]}
    args = [sys.executable, "-c", _EPOCH_CHILD, mode, str(n), str(passes), str(HERE)]
    out = subprocess.run(args, env=env, check=True, capture_output=True, text=True)
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def _run_numerics(quick: bool) -> str:
    """The reproducible-training table: an epoch pinned against native, in fresh processes."""
    n, passes = (320, 2) if quick else (1600, 3)
    got = {m: _epoch_child(m, n, passes) for m in _MODES}
    native = float(got["native"]["s"])  # type: ignore[arg-type]
    lines = [
        "## train: reproducible settings",
        "",
        f"One epoch of the packed path, K = 3, {n} rows ({n // BATCH} steps), best of {passes}; "
        "each setting in a fresh process. Pinned = what kse.net.train.train does "
        "(kse.net.repro); native = KSE_CPU_KERNELS=native and torch's default threads.",
        "",
        "| setting | ATen kernels | MKL_CBWR | threads | deterministic | s / epoch | vs native |",
        "|---|---|---|---:|---|---:|---:|",
    ]
    for mode, (name, _) in _MODES.items():
        rec: dict[str, object] = got[mode]["record"]  # type: ignore[assignment]
        env: dict[str, object] = rec["env"]  # type: ignore[assignment]
        s = float(got[mode]["s"])  # type: ignore[arg-type]
        lines.append(
            f"| {name} | {rec['cpu_capability']} | {env['MKL_CBWR'] or '(unset)'} | "
            f"{rec['intra_op_threads']} | {rec['deterministic']} | {s:.2f} | {s / native:.2f}x |"
        )
    lines.append("")
    return "\n".join(lines)


def _run(quick: bool) -> str:
    n, passes = (320, 2) if quick else (1600, 3)
    rows = _rows(n)
    lines = [
        "## train",
        "",
        f"KSE-Net training, batch {BATCH}, Len {LEN}, Adam, grad clip 5, 1 thread; {n} synthetic "
        f"rows with the paper profile's valid-row counts (mean "
        f"{float(rows[1].sum(1).double().mean()):.0f} of {LEN}); best of {passes} passes of "
        f"{n // BATCH} steps. Peer: the padded path (KseNet.forward). Target: >= 2x (the "
        "paper-scale run in <= 90 min on 2 cores, docs/experiment.md).",
        "",
        "| K | path | samples/s | ms / step | vs padded | max abs parameter difference after "
        "10 steps |",
        "|---|---|---:|---:|---:|---:|",
    ]
    ten = tuple(t[: 10 * BATCH] for t in rows)
    for k in (1, 3):
        ref_rate = _time(k, False, rows, passes)
        rate = _time(k, True, rows, passes)
        diff = float((_params_after(k, True, ten) - _params_after(k, False, ten)).abs().max())
        ms = 1e3 * BATCH / ref_rate
        lines.append(f"| {k} | padded (reference) | {ref_rate:,.0f} | {ms:.2f} | 1.0x | |")
        lines.append(
            f"| {k} | packed | {rate:,.0f} | {1e3 * BATCH / rate:.2f} | {rate / ref_rate:.1f}x "
            f"| {diff:.1e} |"
        )
    lines.append("")
    return "\n".join(lines)
