# SPDX-License-Identifier: Apache-2.0
"""Training of KSE-Net (§IV-B, eq. 16): Adam, lr 1e-3, batch 16, lambda_reg 5e-4, 80 epochs.

Input: arrays (D_kpm (N, Len, 7), mask (N, Len), car-frame error (N, 2)) or a kse.io.dataset folder
(D_kpm built with the C++ batch builder, errors from Traversal.error_car()). Output folder::

    checkpoint.pt   the state after the last finished epoch (atomic write every epoch)
    best.pt         the state at the epoch with the lowest validation loss
    history.json    per-epoch train / validation loss
    loss.png        the loss curves

``resume=True`` continues from checkpoint.pt exactly (model, optimiser, RNG states, history): the
shuffling of epoch e depends only on (seed, e). Every TrainConfig key but those in
RESUME_IGNORED (progress bar, thread count) must equal the checkpoint's; without a checkpoint
yet, resume starts fresh (a note on stderr). Under ``torchrun --nproc_per_node=N`` the same
code runs data-parallel (DDP, gloo on CPU): each global batch of ``batch_size`` rows is split
across the ranks and the gradients are averaged, so N processes follow one process's path.

``TrainConfig.device`` (kse.net.device:
"cpu", "cuda", "cuda:N", "auto") holds the model and the rows
on that device; the weights are initialised and the batches drawn on the CPU, so every device
starts from the same weights and order, and checkpoints hold CPU tensors: a run resumes on
another device (device is in RESUME_IGNORED). Under torchrun, "cuda" means cuda:$LOCAL_RANK.
"""

from __future__ import annotations

import math
import os
import random
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from kse._core import __version__
from kse.dkpm import dkpm_for_traversal
from kse.io.atomic import atomic_write, write_json_atomic
from kse.io.dataset import Dataset
from kse.io.resume import config_differences
from kse.net.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
)
from kse.net.device import module_device, resolve_device
from kse.net.model import KseNet, ModelConfig, flush_denormals, l2_penalty, mixture_log_prob
from kse.net.repro import pin_cpu_kernels, record, seed_all, training_numerics

__all__ = [
    "TrainConfig",
    "TrainData",
    "TrainResult",
    "evaluate_nll",
    "load_checkpoint",
    "load_training_data",
    "model_from_checkpoint",
    "train",
]


# TrainConfig keys that a resumed run may change. The thread count changes the bits (the order of
# a reduction: docs/kse-net.md, "Reproducible training"), not what is learnt.
# The device is one of them: results agree within float tolerance, not bit for bit, across devices;
# so does the packed training path (TrainConfig.packed), against the padded one.
RESUME_IGNORED = ("progress", "num_threads", "device", "packed")


@dataclass
class TrainConfig:
    """Everything that determines a training run (the paper's defaults)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    lr: float = 1e-3
    batch_size: int = 16
    lambda_reg: float = 5e-4
    epochs: int = 80
    val_fraction: float = 0.1  # held out from the training rows when no validation set is given
    seed: int = 0
    progress: bool = True  # tqdm bar (rank 0)
    # intra-op torch threads during the run (0: kse.net.repro.TRAIN_THREADS, 1); the bits depend
    # on it, so a run that names none trains alike on every machine
    num_threads: int = 0
    grad_clip: float = 0.0  # > 0: clip the global gradient norm to this (0: off, as the paper)
    device: str = "cpu"  # torch device of the run: cpu, cuda, cuda:N or auto (kse.net.device)
    # True: the per-row MLP runs on the valid D_kpm rows only (KseNet.forward_packed), in
    # training and validation; the same model, loss, optimiser and batch order, equal to the
    # padded path up to float rounding (docs/kse-net.md, "Training throughput")
    packed: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = ModelConfig(**self.model)
        self.validate()

    @classmethod
    def from_dict(cls, raw: dict[str, Any] | None, where: str = "train") -> TrainConfig:
        """A TrainConfig from a JSON mapping (``model`` a mapping of ModelConfig's keys); an
        unknown key is a ValueError naming it as ``<where>.<key>``."""
        raw = dict(raw or {})
        model = raw.get("model", {})
        unknown = sorted(set(raw) - set(cls.__dataclass_fields__))
        if isinstance(model, dict):
            known = set(ModelConfig.__dataclass_fields__)
            unknown += sorted(f"model.{k}" for k in set(model) - known)
        if unknown:
            raise ValueError(f"{where}: unknown keys {unknown}")
        return cls(**raw)

    def validate(self) -> None:
        """The checks of every TrainConfig (run at construction; again for one changed since)."""
        if self.batch_size < 1 or self.epochs < 0 or not self.lr > 0 or self.lambda_reg < 0:
            raise ValueError("need batch_size >= 1, epochs >= 0, lr > 0, lambda_reg >= 0")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")
        if not self.grad_clip >= 0:
            raise ValueError(f"grad_clip must be >= 0, got {self.grad_clip}")
        if isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int):
            raise ValueError(f"num_threads must be an integer, got {self.num_threads!r}")
        if self.num_threads < 0:
            raise ValueError(f"num_threads must be >= 0 (0: 1 thread), got {self.num_threads}")
        resolve_device(self.device, "device")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d


@dataclass
class TrainData:
    """Training rows: D_kpm (N, Len, 7) float32, mask (N, Len) bool, error (N, 2) car frame."""

    dkpm: np.ndarray
    mask: np.ndarray
    err: np.ndarray
    references: np.ndarray | None = None  # (N,) str: each fix's reference traversal (optional)

    def __post_init__(self) -> None:
        self.dkpm = np.ascontiguousarray(self.dkpm, np.float32)
        self.mask = np.ascontiguousarray(self.mask, bool)
        self.err = np.ascontiguousarray(self.err, np.float32)
        n = self.dkpm.shape[0]
        if self.dkpm.ndim != 3 or self.dkpm.shape[2] != 7:
            raise ValueError(f"dkpm must have shape (N, Len, 7), got {self.dkpm.shape}")
        if self.mask.shape != self.dkpm.shape[:2]:
            raise ValueError(f"mask must have shape {self.dkpm.shape[:2]}, got {self.mask.shape}")
        if self.err.shape != (n, 2):
            raise ValueError(f"err must have shape ({n}, 2), got {self.err.shape}")
        if not np.all(np.isfinite(self.err)):
            raise ValueError("err must be finite (drop frames without a fix)")
        if self.references is not None:
            self.references = np.asarray(self.references, dtype=object)
            if self.references.shape != (n,):
                raise ValueError(f"references must have shape ({n},), got {self.references.shape}")

    def __len__(self) -> int:
        return int(self.dkpm.shape[0])

    def subset(self, idx: np.ndarray) -> TrainData:
        refs = None if self.references is None else self.references[idx]
        return TrainData(self.dkpm[idx], self.mask[idx], self.err[idx], refs)


@dataclass
class TrainResult:
    model: KseNet
    history: dict[str, list[float]]
    best_epoch: int
    best_val: float
    out_dir: Path | None


def load_training_data(
    root: str | os.PathLike[str],
    len: int = 256,  # noqa: A002
    splits: Sequence[str] = ("train",),
) -> TrainData:
    """All query frames with a fix in the given splits of a kse.io.dataset folder."""
    ds = Dataset.open(root)
    ref_sizes = [ds.load(name).frame_sizes() for name in ds.references()]
    parts: list[TrainData] = []
    for split in splits:
        for tr in ds.queries(split=split):
            rows, mask, _ = dkpm_for_traversal(tr, len, ref_sizes or None)
            err = tr.error_car()
            ok = np.all(np.isfinite(err), axis=1)
            refs = tr.fix_references(ds.references())
            parts.append(TrainData(rows[ok], mask[ok], err[ok], refs[ok]))
    if not parts:
        raise ValueError(f"{root}: no query traversals in splits {list(splits)}")
    return TrainData(
        np.concatenate([p.dkpm for p in parts]),
        np.concatenate([p.mask for p in parts]),
        np.concatenate([p.err for p in parts]),
        np.concatenate([p.references for p in parts if p.references is not None]),
    )


def evaluate_nll(
    model: torch.nn.Module, data: TrainData, batch: int = 4096, packed: bool = False
) -> float:
    """Mean mixture NLL of data under the model (no regulariser), on the model's device.
    ``packed``: through ``KseNet.forward_packed`` in batches of ``model.chunk`` pairs (the valid
    rows only; equal up to float rounding)."""
    if len(data) == 0:
        return float("nan")
    total = 0.0
    dev = module_device(model)
    fwd: Any = model
    if packed:
        assert isinstance(model, KseNet)
        fwd, batch = model.forward_packed, model.chunk
    with torch.inference_mode():
        for a in range(0, len(data), batch):
            x = torch.from_numpy(data.dkpm[a : a + batch]).to(dev)
            m = torch.from_numpy(data.mask[a : a + batch]).to(dev)
            e = torch.from_numpy(data.err[a : a + batch]).to(dev)
            total += float(-mixture_log_prob(fwd(x, m), e).sum())
    return total / len(data)


class _Packed(torch.nn.Module):
    """KseNet.forward_packed as a module's forward, for DDP to wrap (TrainConfig.packed)."""

    def __init__(self, model: KseNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, dkpm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.model.forward_packed(dkpm, mask)


def _rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """The RNG states to checkpoint; that of the CUDA device too when training on one."""
    s = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if device is not None and device.type == "cuda":
        s["cuda"] = torch.cuda.get_rng_state(device)
    return s


def _set_rng_state(s: dict[str, Any], device: torch.device | None = None) -> None:
    """Restore _rng_state's states; a CUDA state only when on CUDA and the checkpoint has one
    (one written on the CPU resumes on CUDA with the CUDA RNG as torch.manual_seed left it)."""
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if device is not None and device.type == "cuda" and "cuda" in s:
        torch.cuda.set_rng_state(s["cuda"], device)


def _plot(history: dict[str, list[float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ep = np.arange(1, len(history["train"]) + 1)
    ax.plot(ep, history["train"], label="train (NLL + reg)")
    ax.plot(ep, history["val"], label="validation NLL")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.legend()
    ax.grid(alpha=0.3)
    with atomic_write(path, "path") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _train_epoch(
    model: KseNet,
    net: torch.nn.Module,
    optim: torch.optim.Optimizer,
    config: TrainConfig,
    tensors: tuple[torch.Tensor, ...],
    epoch: int,
    rank: int,
    world: int,
) -> float:
    """One epoch over the rows (dkpm, mask, err) in the order of (seed, epoch); returns the
    training loss (mean NLL over all ranks + lambda_reg * the mean regulariser)."""
    dkpm, mask, err = tensors
    n, bs = dkpm.shape[0], config.batch_size
    model.train()
    g = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
    order = torch.randperm(n, generator=g)
    nll_sum = torch.zeros(2, dtype=torch.float64)  # (sum of NLL, rows)
    reg_sum, steps = 0.0, 0
    for a in range(0, n, bs):
        idx = order[a : a + bs]
        if idx.numel() < world:
            break  # a tail batch too small to give every rank a row
        mine = idx[rank::world].to(dkpm.device)
        logp = mixture_log_prob(net(dkpm[mine], mask[mine]), err[mine])
        reg = l2_penalty(model)
        # Sum over this rank's rows scaled by world / |batch|: DDP's gradient average over the
        # ranks then equals the gradient of the mean over the whole batch (eq. 16).
        loss = -logp.sum() * (world / idx.numel()) + config.lambda_reg * reg
        optim.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optim.step()
        nll_sum[0] += float(-logp.detach().sum())
        nll_sum[1] += float(mine.numel())
        reg_sum += float(reg.detach())
        steps += 1
    if world > 1:
        dist.all_reduce(nll_sum)
    return float(nll_sum[0] / nll_sum[1]) + config.lambda_reg * reg_sum / max(steps, 1)


def _resume_state(out: Path | None, config: TrainConfig, rank: int) -> dict[str, Any] | None:
    """The checkpoint to resume from (its settings checked against ``config``), or None when
    there is none yet (a note on stderr: the run starts fresh)."""
    if out is None:
        raise ValueError("resume needs out_dir")
    path = out / "checkpoint.pt"
    if not path.exists():
        if rank == 0:
            print(f"--resume: no checkpoint in {out} yet; starting fresh", file=sys.stderr)
        return None
    ck = load_checkpoint(path)
    diff = config_differences(ck["config"], config.to_dict(), RESUME_IGNORED)
    if diff:
        raise ValueError(f"--resume: {'; '.join(diff)} ({path})")
    return ck


def train(
    config: TrainConfig,
    data: TrainData,
    val: TrainData | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    resume: bool = False,
    stop_after: int | None = None,
) -> TrainResult:
    """Train KSE-Net; see the module doc. ``stop_after`` ends the run after that many epochs in
    this call (as an interruption would); ``resume`` continues from out_dir/checkpoint.pt.
    Denormals are flushed to zero during training only (kse.net.model.flush_denormals); the
    numeric environment (CPU kernels, threads, deterministic algorithms) is kse.net.repro's."""
    pin_cpu_kernels()  # applies unless torch already ran a kernel (then it warns)
    warn_only = resolve_device(config.device, "device").type != "cpu"
    with flush_denormals(), training_numerics(config.num_threads, warn_only=warn_only):
        return _train(config, data, val, out_dir, resume, stop_after)


def _train(
    config: TrainConfig,
    data: TrainData,
    val: TrainData | None,
    out_dir: str | os.PathLike[str] | None,
    resume: bool,
    stop_after: int | None,
) -> TrainResult:
    """train's body: check and split the data, seed, set up (or resume) the model and its
    optimiser, then one epoch after the other, checkpointing each in out_dir."""
    rank, world = _dist()
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    data, val = _split_rows(config, data, val, world)
    device = _run_device(config, world)
    seed_all(config.seed)
    model = KseNet(config.model).to(device)  # initialised on the CPU, then moved
    optim = torch.optim.Adam(model.parameters(), lr=config.lr)
    ck = _resume_state(out, config, rank) if resume else None
    history, best_val, best_epoch, start = _start_from(ck, model, optim, device)
    net: torch.nn.Module = _Packed(model) if config.packed else model
    if world > 1:
        ids = [device.index] if device.type == "cuda" else None
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=ids)

    tensors = tuple(torch.from_numpy(a).to(device) for a in (data.dkpm, data.mask, data.err))
    end = config.epochs if stop_after is None else min(config.epochs, start + stop_after)
    bar = tqdm(
        range(start, end),
        initial=start,
        total=config.epochs,
        desc="kse train",
        unit="epoch",
        disable=not config.progress or rank != 0,
    )
    for epoch in bar:
        train_loss = _train_epoch(model, net, optim, config, tensors, epoch, rank, world)
        model.eval()
        val_nll = evaluate_nll(model, val, packed=config.packed) if len(val) else train_loss
        history["train"].append(train_loss)
        history["val"].append(val_nll)
        improved = val_nll < best_val
        if improved:
            best_val, best_epoch = val_nll, epoch + 1
        state = _epoch_state(config, model, optim, epoch + 1, history, best_val, best_epoch, device)
        if out is not None and rank == 0:
            _save_epoch(out, state, improved)
        bar.set_postfix(train=f"{train_loss:.3f}", val=f"{val_nll:.3f}")
    if out is not None and rank == 0 and history["train"]:
        _plot(history, out / "loss.png")
    if world > 1:
        dist.barrier()
    model.eval()
    return TrainResult(model, history, best_epoch, best_val, out)


def _split_rows(
    config: TrainConfig, data: TrainData, val: TrainData | None, world: int
) -> tuple[TrainData, TrainData]:
    """(train rows, validation rows), checked: without val, a seeded val_fraction of data is
    held out for validation."""
    if data.dkpm.shape[1] != config.model.len:
        raise ValueError(f"data has Len = {data.dkpm.shape[1]}, model len = {config.model.len}")
    if val is None:
        perm = np.random.default_rng(config.seed).permutation(len(data))
        n_val = int(round(config.val_fraction * len(data)))
        val, data = data.subset(np.sort(perm[:n_val])), data.subset(np.sort(perm[n_val:]))
    if len(data) == 0:
        raise ValueError("no training rows")
    if config.batch_size < world:
        raise ValueError(f"batch_size {config.batch_size} < number of processes {world}")
    return data, val


def _start_from(
    ck: dict[str, Any] | None,
    model: KseNet,
    optim: torch.optim.Optimizer,
    device: torch.device,
) -> tuple[dict[str, list[float]], float, int, int]:
    """(history, best_val, best_epoch, first epoch) to start from: a fresh run's, or those of
    checkpoint ck, whose model, optimiser and RNG states are then restored."""
    history: dict[str, list[float]] = {"train": [], "val": []}
    best_val, best_epoch, start = math.inf, -1, 0
    if ck is not None:
        model.load_state_dict(ck["model"])
        optim.load_state_dict(ck["optimizer"])
        history = ck["history"]
        best_val, best_epoch, start = ck["best_val"], ck["best_epoch"], ck["epoch"]
        _set_rng_state(ck["rng"], device)
    return history, best_val, best_epoch, start


def _epoch_state(
    config: TrainConfig,
    model: KseNet,
    optim: torch.optim.Optimizer,
    epoch: int,
    history: dict[str, list[float]],
    best_val: float,
    best_epoch: int,
    device: torch.device,
) -> dict[str, Any]:
    """The checkpoint after ``epoch`` epochs: settings, model, optimiser, history, best epoch
    so far and the RNG states."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kse_version": __version__,
        "config": config.to_dict(),
        "model": model.state_dict(),
        "optimizer": optim.state_dict(),
        "epoch": epoch,
        "history": history,
        "best_val": best_val,
        "best_epoch": best_epoch,
        "rng": _rng_state(device),
        "numerics": record(config.num_threads),  # kse.net.repro: kernels, threads, versions
    }


def _save_epoch(out: Path, state: dict[str, Any], improved: bool) -> None:
    """Write an epoch's state: best.pt (when it improved), checkpoint.pt and history.json."""
    if improved:
        save_checkpoint(out / "best.pt", state)
    save_checkpoint(out / "checkpoint.pt", state)
    write_json_atomic(
        out / "history.json",
        {**state["history"], "best_epoch": state["best_epoch"], "best_val": state["best_val"]},
    )


def _run_device(config: TrainConfig, world: int) -> torch.device:
    """config.device as a torch.device; plain "cuda" under torchrun is this rank's GPU."""
    device = resolve_device(config.device, "device")
    if device.type == "cuda" and world > 1 and device.index is None:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device
