# SPDX-License-Identifier: Apache-2.0
"""KSE-Net (§III-B, eqs. 3-5): D_kpm (B, Len, 7) + mask (B, Len) -> mixture (B, K, 4).

PointNet-style: the five numeric columns of each row and the learnable semantic encodings
``se[class_q]``, ``se[class_r]`` (one scalar per class, 19 + unknown: the paper's table) go through
a shared per-row MLP; a masked symmetric pooling (max and mean over the valid rows only, plus
log(1 + n_valid) / log(1 + Len)) gives one vector per pair; an empty D_kpm (n_kpm = 0) uses a
learned embedding instead; a head gives, per component, the rows ``(w, sigma_x, sigma_y, rho)``:
w by softmax, sigma = sigma_floor + sigma_init exp(.), rho = rho_max tanh(.). Car frame, metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

NUM_CLASS_ENCODINGS = 20  # 19 Cityscapes trainIds + unknown (255 -> index 19)
NUMERIC_COLUMNS = 5

__all__ = [
    "KseNet",
    "ModelConfig",
    "count_flops",
    "count_parameters",
    "l2_penalty",
    "mixture_log_prob",
    "mixture_nll",
]


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush float denormals to zero inside the block (``torch.set_flush_denormal``; on x86 the
    FTZ and DAZ flags) and restore the caller's setting afterwards. Training and prediction use it:
    heavy-tailed errors drive some float32 terms into denormals, ~100x slower on x86. The flag is
    process-wide, so leaving it on would make every later double computation in the process
    (numpy, scipy, kse._core) read 5e-324 as 0."""
    tiny = np.nextafter(np.float64(0.0), np.float64(1.0))
    was_on = bool(tiny * np.float64(1.0) == 0.0)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(was_on)


@dataclass
class ModelConfig:
    """Architecture of KSE-Net. Defaults: K = 3, Len = 256, per-row widths (64, 128, 256),
    head (128, 64): 117,216 parameters, about 21.4 MFLOP per pair (see docs/kse-net.md)."""

    k: int = 3
    len: int = 256
    point_widths: tuple[int, ...] = (64, 128, 256)
    head_widths: tuple[int, ...] = (128, 64)
    sigma_floor: float = 0.05  # metres: no component may be sharper than this
    sigma_init: float = 2.0  # metres: geometric centre of the initial component sigmas
    rho_max: float = 0.99
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.point_widths = tuple(int(w) for w in self.point_widths)
        self.head_widths = tuple(int(w) for w in self.head_widths)
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.len < 1:
            raise ValueError(f"len must be >= 1, got {self.len}")
        if (
            not self.point_widths
            or min(self.point_widths) < 1
            or min(self.head_widths, default=1) < 1
        ):
            raise ValueError("point_widths must be non-empty and all widths >= 1")
        if not self.sigma_floor > 0 or not self.sigma_init > self.sigma_floor:
            raise ValueError("need 0 < sigma_floor < sigma_init")
        if not 0 < self.rho_max < 1:
            raise ValueError(f"rho_max must lie in (0, 1), got {self.rho_max}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["point_widths"] = list(self.point_widths)
        d["head_widths"] = list(self.head_widths)
        return d


class KseNet(nn.Module):
    """KSE-Net. forward(dkpm (B, Len, 7) float, mask (B, Len) bool) -> (B, K, 4)."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = config or ModelConfig()
        self.config = cfg
        self.k: int = cfg.k
        self.len: int = cfg.len
        self.sigma_floor: float = cfg.sigma_floor
        self.sigma_init: float = cfg.sigma_init
        self.rho_max: float = cfg.rho_max
        # The semantic encoding table se[] (phi_se): one scalar per class + unknown.
        self.se = nn.Parameter(0.1 * torch.randn(NUM_CLASS_ENCODINGS))
        layers: list[nn.Module] = []
        width = NUMERIC_COLUMNS + 2
        for w in cfg.point_widths:
            layers += [nn.Linear(width, w), nn.ReLU(inplace=True)]
            width = w
        self.point_mlp = nn.Sequential(*layers)
        pooled = 2 * width
        self.empty = nn.Parameter(torch.zeros(pooled))
        head: list[nn.Module] = []
        width = pooled + 1
        for w in cfg.head_widths:
            head += [nn.Linear(width, w), nn.ReLU()]
            width = w
        last = nn.Linear(width, 4 * cfg.k)
        with torch.no_grad():
            # Start from components whose sigmas spread around sigma_init (factor 3 apart), so
            # that K > 1 components are not interchangeable from the first step.
            last.weight.mul_(0.1)
            bias = torch.zeros(cfg.k, 4)
            for j in range(cfg.k):
                s = cfg.sigma_init * 3.0 ** (j - (cfg.k - 1) / 2) - cfg.sigma_floor
                s = max(s, 1e-3)
                bias[j, 1] = bias[j, 2] = math.log(s / cfg.sigma_init)  # inverse of the sigma map
            last.bias.copy_(bias.reshape(-1))
        head.append(last)
        self.head = nn.Sequential(*head)
        self.log_len: float = math.log1p(cfg.len)
        self.chunk: int = 16

    def forward(self, dkpm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # Large batches run in chunks of `chunk` pairs: the per-row activations of a chunk stay in
        # cache, which about doubles the throughput at batch 256 (bench/bench_model.py).
        n = dkpm.size(0)
        if n <= self.chunk:
            return self._forward(dkpm, mask)
        outs: list[torch.Tensor] = []
        for a in range(0, n, self.chunk):
            outs.append(self._forward(dkpm[a : a + self.chunk], mask[a : a + self.chunk]))
        return torch.cat(outs, dim=0)

    def _forward(self, dkpm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        valid = mask.to(torch.bool)
        numeric = dkpm[..., :5]  # xq, yq, xr, yr, ms
        # trainIds 0..18 -> 0..18, 255 (and anything above 18) -> 19
        cls = torch.clamp(torch.round(dkpm[..., 5:7]), 0, 19)
        sem = self.se[cls.to(torch.long)]
        h = self.point_mlp(torch.cat([numeric, sem], dim=-1))  # (B, Len, C)
        count = valid.sum(dim=1, keepdim=True).to(h.dtype)  # (B, 1)
        # Masked pooling. The per-row features are ReLU outputs (>= 0), so zeroing the padding
        # rows (whatever they hold) keeps them from winning the max (a zero row can only tie a
        # valid maximum of 0) and from entering the mean; one pass serves both.
        hv = h.masked_fill(~valid.unsqueeze(-1), 0.0)
        return self._head(hv.amax(dim=1), hv.sum(dim=1), count)

    def _head(self, hmax: torch.Tensor, hsum: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        """From the pooled features — max and sum (B, C) over the rows with the padding rows
        zeroed — and the (B, 1) valid-row count (float) to the mixtures (B, K, 4)."""
        hmean = hsum / count.clamp(min=1.0)
        pooled = torch.cat([hmax, hmean], dim=-1)
        pooled = torch.where(count > 0, pooled, self.empty.unsqueeze(0).expand_as(pooled))
        g = torch.cat([pooled, torch.log1p(count) / self.log_len], dim=-1)
        out = self.head(g).view(-1, self.k, 4)
        w = torch.softmax(out[..., 0], dim=-1)
        # Log-scale sigmas: localisation errors span centimetres to kilometres, and a softplus
        # head would need an output of ~300 to express a 300 m outlier component (thousands of
        # Adam steps); exp reaches it at ~5. Clamped so that sigma stays finite.
        sx = self.sigma_floor + self.sigma_init * torch.exp(out[..., 1].clamp(-20.0, 12.0))
        sy = self.sigma_floor + self.sigma_init * torch.exp(out[..., 2].clamp(-20.0, 12.0))
        rho = self.rho_max * torch.tanh(out[..., 3])
        return torch.stack([w, sx, sy, rho], dim=-1)

    @torch.jit.unused
    def forward_packed(self, dkpm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The same mixtures as ``forward`` (equal up to float rounding), with the per-row MLP
        run on the valid rows only: the training path of ``kse.net.train`` (``TrainConfig.packed``).

        A padding row cannot change the output (its features are zeroed before the pooling), so
        its MLP pass is wasted work: at the paper's Len = 256 a simulated D_kpm holds ~47 valid
        rows on average. The valid rows (any mask, not only a prefix) are gathered into one
        (M, 7) matrix, go through the MLP, and are scattered back into zeros of shape
        (B, W, C), W = the last column any row of the batch uses, where the pooling and the head
        are those of ``forward``. One batch at a time (no chunking); not part of the TorchScript
        export."""
        valid = mask.to(torch.bool)
        b = valid.shape[0]
        count = valid.sum(dim=1, keepdim=True)  # (B, 1), over the whole mask
        used = torch.nonzero(valid.any(dim=0))
        width = int(used[-1, 0]) + 1 if used.numel() else 1
        # flat (pair * W + row) index of every valid row; index_copy / index_select move whole
        # rows (a boolean-mask scatter of (B, W, C) was a fifth of the step in its backward)
        idx = torch.nonzero(valid[:, :width].reshape(-1)).squeeze(1)  # (M,)
        rows = dkpm[:, :width].reshape(b * width, -1).index_select(0, idx)  # (M, 7)
        cls = torch.clamp(torch.round(rows[:, 5:7]), 0, 19)
        sem = self.se[cls.to(torch.long)]
        h_rows = self.point_mlp(torch.cat([rows[:, :5], sem], dim=-1))  # (M, C)
        c = h_rows.shape[-1]
        h = h_rows.new_zeros(b * width, c).index_copy(0, idx, h_rows).view(b, width, c)
        # padding rows of h are 0. max(dim) instead of forward's amax: the same values; its
        # backward sends a tie's gradient to one row instead of splitting it, which only differs
        # for exact positive ties between distinct rows (at 0 the ReLU passes no gradient), and
        # it is several times cheaper than amax's (a quarter of the step)
        return self._head(h.max(dim=1).values, h.sum(dim=1), count.to(h.dtype))


def mixture_log_prob(params: torch.Tensor, err: torch.Tensor) -> torch.Tensor:
    """log p(err) under the zero-mean mixture (eqs. 3-4): params (B, K, 4), err (B, 2) -> (B,)."""
    w, sx, sy, rho = params.unbind(-1)
    zx = err[:, 0:1] / sx
    zy = err[:, 1:2] / sy
    one_m = 1.0 - rho * rho
    q = (zx * zx - 2.0 * rho * zx * zy + zy * zy) / one_m
    log_n = -math.log(2.0 * math.pi) - torch.log(sx) - torch.log(sy) - 0.5 * torch.log(one_m)
    # A softmax weight can underflow to 0 in float32; log(0) = -inf would give 0 * inf = NaN in
    # the backward pass, so the log is taken of the weight clamped to the smallest normal.
    log_w = torch.log(w.clamp_min(torch.finfo(w.dtype).tiny))
    return torch.logsumexp(log_w + log_n - 0.5 * q, dim=-1)


def mixture_nll(params: torch.Tensor, err: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of the car-frame errors (first term of eq. 16)."""
    return -mixture_log_prob(params, err).mean()


def l2_penalty(model: nn.Module) -> torch.Tensor:
    """||phi_KSE||^2 of eq. (16): every network parameter except the encoding table se[]."""
    total = torch.zeros(())
    for name, p in model.named_parameters():
        if name.split(".")[-1] != "se":
            total = total + p.pow(2).sum()
    return total


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(config: ModelConfig) -> int:
    """Multiply-adds x 2 of one forward pass for one pair (linear layers only)."""
    flops, width = 0, NUMERIC_COLUMNS + 2
    for w in config.point_widths:
        flops += 2 * width * w * config.len
        width = w
    width = 2 * width + 1
    for w in (*config.head_widths, 4 * config.k):
        flops += 2 * width * w
        width = w
    return flops
