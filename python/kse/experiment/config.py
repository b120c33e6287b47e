# SPDX-License-Identifier: Apache-2.0
"""The experiment's configuration: ExperimentConfig and its profiles (configs/experiment.json)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
PROFILES = ("quick", "demo", "paper")

__all__ = ["CONFIG_DIR", "PROFILES", "ExperimentConfig"]


@dataclass
class ExperimentConfig:
    """Every knob of an experiment; JSON files in kse/configs/experiment.json give the profiles."""

    name: str = "demo"
    seed: int = 0
    sim_profile: str = "demo"  # profile of the simulator's config (kse.sim.SimConfig.load)
    sim_config: str | None = None  # a simulator JSON; None = the built-in default
    dataset: str | None = None  # an existing dataset folder instead of simulating
    components: list[int] = field(default_factory=lambda: [1, 3])
    len: int = 256  # D_kpm rows (Len)
    epochs: int = 80
    batch_size: int = 16
    lr: float = 1e-3
    lambda_reg: float = 5e-4
    grad_clip: float = 0.0  # KSE-Net training: clip the gradient norm (0 = off, the paper)
    point_widths: list[int] | None = None  # KSE-Net per-row MLP widths (None = default)
    val_fraction: float = 0.15  # of the training queries, for best-epoch and constant cov
    levels: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.025])
    nkpm_bins: int = 10
    # fit kse.net.recalibration on the held-out "val" drives and apply it to KSE-Net's output (no
    # "val" drives in the dataset: no recalibration)
    recalibrate: bool = True
    track: dict[str, Any] = field(default_factory=dict)  # kse.TrackConfig overrides
    plot_every: int = 10  # ellipse every n-th step in trajectory plots
    # Table I's row 1: the VAPOR-style pose regressor of kse.net.vapor (renders the simulated
    # world, so it runs only on a dataset that kse.sim wrote); vapor_options: overrides of
    # kse.net.vapor.VaporConfig (docs/experiment.md, "VAPOR")
    vapor: bool = True
    vapor_options: dict[str, Any] = field(default_factory=dict)
    # torch device of KSE-Net's training and prediction (kse.net.device: cpu, cuda, cuda:N, auto);
    # a resumed run may change it (steps.RESUME_IGNORED): devices agree within float tolerance
    device: str = "cpu"
    # KSE-Net training through KseNet.forward_packed (kse.net.train.TrainConfig.packed): the same
    # protocol, equal to the padded path up to float rounding, several times faster; a resumed
    # run may change it (steps.RESUME_IGNORED). Off by default (the padded path, as the paper
    # describes it); the demo and paper profiles turn it on, the quick profile keeps the padded
    # path end to end in `make test`.
    packed_training: bool = False
    # torch threads of the run (0: one per core, as before this key existed). On a 2-core machine
    # that another job shares, 1 is the safe choice: 2 threads then wait on each other at every
    # parallel region (measured on the shared dev box: KSE-Net training 5-45x slower than on
    # 1 thread). KSE-Net's training runs on this many threads too, 0 meaning
    # kse.net.repro.TRAIN_THREADS (1), so that it gives the same bits on any machine; the bits
    # depend on the thread count (docs/kse-net.md, "Reproducible training"). A resumed run may
    # change it.
    threads: int = 0

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        profile: str = "demo",
        overrides: dict[str, Any] | None = None,
    ) -> ExperimentConfig:
        """A config file holds {"base": {...}, "profiles": {"quick": {...}, ...}}; the profile's
        entries override the base, then ``overrides``."""
        p = Path(path) if path is not None else CONFIG_DIR / "experiment.json"
        if not p.is_file():
            raise FileNotFoundError(f"experiment config not found: {p}")
        raw = json.loads(p.read_text())
        profiles = raw.get("profiles", {})
        if profile not in profiles:
            raise ValueError(f"profile must be one of {sorted(profiles)}, got {profile!r}")
        merged = {**raw.get("base", {}), **profiles[profile], **(overrides or {})}
        merged.setdefault("name", profile)
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(merged) - known)
        if unknown:
            raise ValueError(f"{p}: unknown experiment keys {unknown}")
        cfg = cls(**merged)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if not self.components or any(k < 1 for k in self.components):
            raise ValueError(f"components must be positive integers, got {self.components}")
        if any(not 0 <= lv < 1 for lv in self.levels):
            raise ValueError(f"levels must lie in [0, 1), got {self.levels}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0 (0: one per core), got {self.threads}")
        if self.epochs < 1 or self.len < 1 or self.batch_size < 1:
            raise ValueError("epochs, len and batch_size must be >= 1")
        if not 0 < self.val_fraction < 0.5:
            raise ValueError(f"val_fraction must lie in (0, 0.5), got {self.val_fraction}")
        if not isinstance(self.vapor, bool):
            raise ValueError(f"vapor must be true or false, got {self.vapor!r}")
        from kse.net.device import resolve_device
        from kse.net.vapor import VaporConfig

        resolve_device(self.device, "device")
        VaporConfig.from_dict(self.vapor_options, where="vapor_options")
