# SPDX-License-Identifier: Apache-2.0
"""A VAPOR-style probabilistic absolute pose regressor: Table I's row 1.

In the spirit of F. Zangeneh, L. Bruns, A. Dekel, A. Pieropan and P. Jensfelt, "A probabilistic
framework for visual localization in ambiguous scenes", ICRA 2023 (VAPOR, [zangeneh2023]): one
image in, a *set* of pose hypotheses out, drawn by feeding latent noise z ~ N(0, I) through a
network conditioned on the image. VAPOR trains that sampler as the decoder of a conditional VAE
[sohn2015]; this one trains the same test-time sampler directly, with M latent draws per
training image and the energy score [gneiting2007] of those M hypotheses against the label,
mean_m |h_m - y| - 1/2 mean_{m != m'} |h_m - h_m'| (as in engression [shen2023]). The energy
score is strictly proper, so its minimiser's samples follow the predictive distribution, which
is what VAPOR's samples stand for and what the mixture fitted to them assumes; it needs no
encoder and no balance of a KL term against the likelihood. ``objective="wta"`` is the relaxed
winner-takes-all loss of [rupprecht2017] instead (the closest hypothesis takes 1 - eps of the
squared error, the others share eps): its hypotheses cover the modes but do not follow their
probabilities. docs/experiment.md ("VAPOR") says more. Nothing here is copied from any of these
papers' code.

``VaporNet``: a small CNN (three stride-2 convolutions and a linear layer) on a low-resolution
image, and an MLP from (image feature, z) to a hypothesis (x, y, cos, sin): the position,
normalised by the training positions' centre and scale, and the heading as a unit vector.
``train_vapor(images, positions, headings, config, seed)`` fits it (seeded, on one torch thread,
deterministic on the CPU, the global torch RNG left as it was); ``VaporRegressor.sample`` draws
hypotheses and ``VaporRegressor.predict`` turns each image's samples into a fix and a
K-component mixture (kse.net.mixture_fit). Images are (N, H, W, 3) uint8 arrays as kse.sim.render
writes them.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kse.io.atomic import atomic_write
from kse.net.mixture_fit import FittedGmm, fit_gmm, params_about

__all__ = [
    "VaporConfig",
    "VaporNet",
    "VaporPrediction",
    "VaporRegressor",
    "load_vapor",
    "train_vapor",
]

FORMAT = "kse-vapor"


@dataclass
class VaporConfig:
    """Every knob of the regressor, its training and its mixture fit."""

    image_size: list[int] = field(default_factory=lambda: [64, 40])  # W, H of the renders
    ref_stride: int = 2  # train on every n-th reference frame (neighbours ~1 m apart)
    latent_dim: int = 8
    width: int = 16  # channels of the first convolution (x2 for the next two)
    feature_dim: int = 128
    objective: str = "energy"  # "energy" (the energy score) or "wta" (relaxed winner-takes-all)
    hypotheses: int = 16  # M latent draws per training image
    epsilon: float = 0.05  # relaxed WTA: the share of the squared error the non-winners get
    heading_weight: float = 0.1  # weight of the winner's heading error (unit vectors)
    epochs: int = 40
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    augment: bool = True  # brightness x U(0.8, 1.2) and a shift of up to 2 px per image
    samples: int = 64  # hypotheses drawn per query at test time
    components: int = 3  # K of the fitted mixture
    floor_sigma: float = 1.0  # m: no component's standard deviation below this
    em_iters: int = 100

    @classmethod
    def from_dict(cls, raw: dict[str, Any] | None, where: str = "vapor_options") -> VaporConfig:
        raw = dict(raw or {})
        unknown = sorted(set(raw) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"{where}: unknown keys {unknown}")
        cfg = cls(**raw)
        cfg.validate(where)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def validate(self, where: str = "vapor_options") -> None:
        ints = {
            "ref_stride": 1,
            "latent_dim": 1,
            "width": 1,
            "feature_dim": 1,
            "hypotheses": 2,
            "epochs": 1,
            "batch_size": 1,
            "samples": 1,
            "components": 1,
            "em_iters": 1,
        }
        for name, least in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"{where}.{name}: must be an integer >= {least}, got {v!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 16:
            raise ValueError(f"{where}.image_size: must be [W, H] >= 16, got {self.image_size}")
        if self.objective not in ("energy", "wta"):
            raise ValueError(
                f"{where}.objective: must be 'energy' or 'wta', got {self.objective!r}"
            )
        if not 0 <= self.epsilon < 1:
            raise ValueError(f"{where}.epsilon: must lie in [0, 1), got {self.epsilon}")
        for name in ("heading_weight", "weight_decay"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{where}.{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "floor_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        if self.samples < self.components:
            raise ValueError(
                f"{where}.samples: must be >= components ({self.components}), got {self.samples}"
            )


class VaporNet(nn.Module):
    """Image (B, 3, H, W) in [0, 1] and latents (B, M, L) -> hypotheses (B, M, 4): normalised
    position (x, y) and heading (cos, sin) as a unit vector."""

    def __init__(self, cfg: VaporConfig) -> None:
        super().__init__()
        w, h = cfg.image_size
        c = cfg.width
        self.encoder = nn.Sequential(
            nn.Conv2d(3, c, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(c, 2 * c, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.encoder(torch.zeros(1, 3, h, w)).shape[1]
        self.feature = nn.Sequential(nn.Linear(n_flat, cfg.feature_dim), nn.ReLU())
        self.head = nn.Sequential(
            nn.Linear(cfg.feature_dim + cfg.latent_dim, 128),
            nn.ReLU(),
            nn.Linear(128, 64),
            nn.ReLU(),
            nn.Linear(64, 4),
        )

    def forward(self, image: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        f = self.feature(self.encoder(image))  # (B, F)
        f = f[:, None, :].expand(-1, z.shape[1], -1)
        out = self.head(torch.cat([f, z], dim=2))
        u = out[..., 2:] / out[..., 2:].norm(dim=2, keepdim=True).clamp_min(1e-6)
        return torch.cat([out[..., :2], u], dim=2)


@contextmanager
def _one_thread() -> Iterator[None]:
    """Run torch on one thread (restored after): VAPOR's numbers then do not depend on the
    machine's core count (float sums in another order), and its small CNN gains little from
    more threads (on a shared 2-core machine a second one can cost several times over)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _as_input(images: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


def _check_images(images: Any, cfg: VaporConfig) -> np.ndarray:
    a = np.asarray(images)
    w, h = cfg.image_size
    if a.ndim != 4 or a.shape[1:] != (h, w, 3):
        raise ValueError(f"images: must have shape (N, {h}, {w}, 3), got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError("images: must hold at least one image, got none")
    if a.dtype != np.uint8:
        raise ValueError(f"images: must be uint8, got {a.dtype}")
    return a


def _augment(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Brightness x U(0.8, 1.2) per image and a horizontal shift of -2..2 px (edge padded)."""
    b = x.shape[0]
    x = x * (0.8 + 0.4 * torch.rand(b, 1, 1, 1, generator=g))
    shift = torch.randint(-2, 3, (b,), generator=g)
    w = x.shape[3]
    idx = (torch.arange(w)[None, :] - shift[:, None]).clamp(0, w - 1)  # (B, W)
    idx = idx[:, None, None, :].expand(-1, x.shape[1], x.shape[2], -1)
    return torch.gather(x, 3, idx).clamp(0.0, 1.0)


def _energy_loss(hyp: torch.Tensor, y: torch.Tensor, u: torch.Tensor, cfg: VaporConfig) -> Any:
    """The energy score of the M hypotheses (B, M, 4) of each image against its label, on the
    vector (x, y, heading_weight * cos, heading_weight * sin): mean_m |h_m - y| - 1/2 of the
    mean pairwise |h_m - h_m'| (m != m'); mean over the batch."""
    lam = cfg.heading_weight
    h = torch.cat([hyp[..., :2], lam * hyp[..., 2:]], dim=2)
    t = torch.cat([y, lam * u], dim=1)[:, None, :]
    fit = ((h - t) ** 2).sum(dim=2).add(1e-12).sqrt().mean(dim=1)
    m = h.shape[1]
    pair = ((h[:, :, None] - h[:, None, :]) ** 2).sum(dim=3).add(1e-12).sqrt()
    spread = pair.sum(dim=(1, 2)) / (m * (m - 1))
    return (fit - 0.5 * spread).mean()


def _wta_loss(hyp: torch.Tensor, y: torch.Tensor, u: torch.Tensor, cfg: VaporConfig) -> Any:
    """Relaxed WTA over the M hypotheses (B, M, 4) of each image: (1 - eps) of the winner's
    squared position error, eps / (M - 1) of each other's, plus heading_weight times the
    winner's squared heading (unit vector) error; mean over the batch."""
    d = ((hyp[..., :2] - y[:, None, :]) ** 2).sum(dim=2)  # (B, M)
    best = d.argmin(dim=1)
    m = hyp.shape[1]
    wgt = torch.full_like(d, cfg.epsilon / (m - 1))
    wgt[torch.arange(len(best)), best] = 1.0 - cfg.epsilon
    dh = ((hyp[torch.arange(len(best)), best, 2:] - u) ** 2).sum(dim=1)
    return ((wgt * d).sum(dim=1) + cfg.heading_weight * dh).mean()


@dataclass
class VaporPrediction:
    """Per query image: the fix (N, 2) (the mean of the heaviest fitted component), the heading
    (N,) (the circular mean of that component's samples' headings), the mixture rows (N, K, 4)
    about the fix in that heading's car frame, the fitted inertial mixture and the samples
    (N, S, 2) with their headings (N, S)."""

    fix_xy: np.ndarray
    heading: np.ndarray
    params: np.ndarray
    gmm: FittedGmm
    samples: np.ndarray
    sample_heading: np.ndarray


class VaporRegressor:
    """A trained VaporNet with its position normalisation (centre (2,), scale) and config."""

    def __init__(self, net: VaporNet, centre: np.ndarray, scale: float, cfg: VaporConfig) -> None:
        self.net, self.cfg = net.eval(), cfg
        self.centre = np.asarray(centre, np.float64).reshape(2)
        self.scale = float(scale)

    def sample(
        self, images: np.ndarray, n: int | None = None, seed: int = 0, batch: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """n (default cfg.samples) hypotheses per image: positions (N, n, 2) in metres and
        headings (N, n) in radians; z drawn from a torch Generator seeded with ``seed``."""
        imgs = _check_images(images, self.cfg)
        n = self.cfg.samples if n is None else int(n)
        if n < 1:
            raise ValueError(f"n: must be >= 1, got {n}")
        g = torch.Generator().manual_seed(int(seed))
        pos, head = [], []
        with torch.no_grad(), _one_thread():
            for a in range(0, len(imgs), batch):
                x = _as_input(imgs[a : a + batch])
                z = torch.randn(len(x), n, self.cfg.latent_dim, generator=g)
                h = self.net(x, z).double().numpy()
                pos.append(h[..., :2] * self.scale + self.centre)
                head.append(np.arctan2(h[..., 3], h[..., 2]))
        return np.concatenate(pos), np.concatenate(head)

    def predict(self, images: np.ndarray, seed: int = 0) -> VaporPrediction:
        """Samples -> K-component mixture (kse.net.mixture_fit.fit_gmm with the config's floor) ->
        the fix, its heading and the mixture rows about the fix (params_about)."""
        pos, head = self.sample(images, seed=seed)
        cfg = self.cfg
        gmm = fit_gmm(pos, cfg.components, cfg.floor_sigma, cfg.em_iters, seed=seed)
        rows = np.arange(len(pos))
        top = np.argmax(gmm.weights, axis=1)
        fix = gmm.means[rows, top]
        r = gmm.resp[rows, :, top]  # (N, S): the samples' share in the heaviest component
        heading = np.arctan2((r * np.sin(head)).sum(1), (r * np.cos(head)).sum(1))
        params = params_about(gmm.weights, gmm.means, gmm.covs, fix, heading)
        return VaporPrediction(fix, heading, params, gmm, pos, head)

    def save(self, path: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> None:
        state = {
            "format": FORMAT,
            "config": self.cfg.to_dict(),
            "model": self.net.state_dict(),
            "centre": self.centre.tolist(),
            "scale": self.scale,
            "extra": extra or {},
        }
        with atomic_write(path, "path") as tmp:
            torch.save(state, tmp)


def load_vapor(path: str | os.PathLike[str]) -> VaporRegressor:
    """A regressor written by VaporRegressor.save; ValueError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VAPOR model not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable VAPOR model ({exc})") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    cfg = VaporConfig.from_dict(state["config"], where=str(path))
    net = VaporNet(cfg)
    net.load_state_dict(state["model"])
    return VaporRegressor(net, np.asarray(state["centre"]), float(state["scale"]), cfg)


def _check_training(images: Any, positions: Any, headings: Any, cfg: VaporConfig) -> tuple:
    imgs = _check_images(images, cfg)
    pos = np.asarray(positions, np.float64)
    if pos.shape != (len(imgs), 2):
        raise ValueError(f"positions: must have shape ({len(imgs)}, 2), got {pos.shape}")
    head = np.asarray(headings, np.float64)
    if head.shape != (len(imgs),):
        raise ValueError(f"headings: must have shape ({len(imgs)},), got {head.shape}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(head))):
        raise ValueError("positions, headings: must be finite")
    return imgs, pos, head


def train_vapor(
    images: np.ndarray,
    positions: np.ndarray,
    headings: np.ndarray,
    cfg: VaporConfig | None = None,
    seed: int = 0,
    progress: bool = False,
) -> tuple[VaporRegressor, list[float]]:
    """Train VaporNet on images (N, H, W, 3) uint8 labelled with positions (N, 2) m and headings
    (N,) rad: Adam, the relaxed WTA loss, ``cfg.epochs`` epochs of seeded shuffles. The global
    torch RNG is restored afterwards (the experiment's other steps keep their streams). Returns
    the regressor and the mean training loss per epoch."""
    from tqdm import tqdm

    cfg = cfg or VaporConfig()
    cfg.validate("cfg")
    imgs, pos, head = _check_training(images, positions, headings, cfg)
    centre = pos.mean(axis=0)
    scale = float(max(pos.std(axis=0).max(), 1.0))
    y_all = torch.from_numpy((pos - centre) / scale).float()
    u_all = torch.from_numpy(np.stack([np.cos(head), np.sin(head)], 1)).float()
    history: list[float] = []
    objective = _energy_loss if cfg.objective == "energy" else _wta_loss
    with torch.random.fork_rng(devices=[]), _one_thread():
        torch.manual_seed(seed)
        g = torch.Generator().manual_seed(seed + 1)
        net = VaporNet(cfg)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
        n = len(imgs)
        bar = tqdm(range(cfg.epochs), desc="VAPOR: training", unit="epoch", disable=not progress)
        for _ in bar:
            net.train()
            perm = torch.randperm(n, generator=g)
            total = 0.0
            for a in range(0, n, cfg.batch_size):
                idx = perm[a : a + cfg.batch_size]
                x = _as_input(imgs[idx.numpy()])
                if cfg.augment:
                    x = _augment(x, g)
                z = torch.randn(len(idx), cfg.hypotheses, cfg.latent_dim, generator=g)
                loss = objective(net(x, z), y_all[idx], u_all[idx], cfg)
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            sched.step()
            history.append(total / n)
            bar.set_postfix(loss=f"{history[-1]:.4f}")
        bar.close()
    return VaporRegressor(net, centre, scale, cfg), history
