# SPDX-License-Identifier: Apache-2.0
"""The experiment's configuration: ExperimentConfig and its profiles (configs/experiment.json).

Two sections nest the configs of the code they drive: ``train`` is a kse.net.train.TrainConfig
(KSE-Net's training; its ``model`` the kse.net.model.ModelConfig) and ``vapor_config`` a
kse.net.vapor.VaporConfig (Table I's row 1). The experiment sets some TrainConfig keys per net
from keys of its own (TRAIN_SET_BY: the K, the seed, the device, the threads), so they are not
part of the train section. In a config file a section merges into the base's key by key; a
dotted key (``train.epochs``, ``vapor_config.samples``) names one key of a section, in a file
or an override (``kse experiment --set train.epochs=3``).

The flat keys of the layout before the sections (LEGACY_KEYS: ``epochs``, ``len``,
``vapor_options``, ...) still load, each with a DeprecationWarning that names its new place;
``upgrade_config_record`` maps a config recorded in that layout (an older run's state.json) onto
the sections, so that the run resumes.
"""

from __future__ import annotations

import copy
import json
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # kse.net.train and kse.net.vapor load torch: imported where they are used
    from kse.net.train import TrainConfig
    from kse.net.vapor import VaporConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
PROFILES = ("quick", "demo", "paper")

__all__ = [
    "CONFIG_DIR",
    "LEGACY_KEYS",
    "PROFILES",
    "SECTIONS",
    "TRAIN_SET_BY",
    "ExperimentConfig",
    "upgrade_config_record",
]

# the nested configs: ExperimentConfig.train (TrainConfig) and .vapor_config (VaporConfig)
SECTIONS = ("train", "vapor_config")
# the mappings merged key by key (a section and the model in the train section); any other
# value, a mapping (track) included, replaces the one before it
_MERGED = ("train", "train.model", "vapor_config")

# the flat keys of the layout before the sections, and their place now
LEGACY_KEYS: dict[str, str] = {
    "len": "train.model.len",
    "epochs": "train.epochs",
    "batch_size": "train.batch_size",
    "lr": "train.lr",
    "lambda_reg": "train.lambda_reg",
    "grad_clip": "train.grad_clip",
    "point_widths": "train.model.point_widths",
    "packed_training": "train.packed",
    "vapor_options": "vapor_config",
}

# TrainConfig keys that the experiment sets for each net from its own keys: not in the section
TRAIN_SET_BY: dict[str, str] = {
    "model.k": "components (one net per K)",
    "seed": "seed (+ K)",
    "device": "device",
    "num_threads": "threads",
    "progress": "run_experiment's progress",
    "val_fraction": "val_fraction (the experiment's own validation blocks)",
}


def _default_train() -> TrainConfig:
    from kse.net.train import TrainConfig

    return TrainConfig()


def _default_vapor() -> VaporConfig:
    from kse.net.vapor import VaporConfig

    return VaporConfig()


@dataclass
class ExperimentConfig:
    """Every knob of an experiment; JSON files in kse/configs/experiment.json give the profiles."""

    name: str = "demo"
    seed: int = 0
    sim_profile: str = "demo"  # profile of the simulator's config (kse.sim.SimConfig.load)
    sim_config: str | None = None  # a simulator JSON; None = the built-in default
    dataset: str | None = None  # an existing dataset folder instead of simulating
    components: list[int] = field(default_factory=lambda: [1, 3])
    # KSE-Net's training (kse.net.train.TrainConfig; train.model: D_kpm rows (len), per-row MLP
    # widths, ...); each net trains with it and TRAIN_SET_BY's keys (its K, seed + K, device,
    # threads). train.grad_clip: clip the gradient norm (0 = off, the paper); train.packed:
    # through KseNet.forward_packed, the same protocol, equal to the padded path up to float
    # rounding, several times faster; a resumed run may change it (steps.RESUME_IGNORED). Off by
    # default (the padded path, as the paper describes it); the demo and paper profiles turn it
    # on, the quick profile keeps the padded path end to end in `make test`.
    train: TrainConfig = field(default_factory=_default_train)
    val_fraction: float = 0.15  # of the training queries, for best-epoch and constant cov
    levels: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.025])
    nkpm_bins: int = 10
    # fit kse.net.recalibration on the held-out "val" drives and apply it to KSE-Net's output (no
    # "val" drives in the dataset: no recalibration)
    recalibrate: bool = True
    track: dict[str, Any] = field(default_factory=dict)  # kse.TrackConfig overrides
    plot_every: int = 10  # ellipse every n-th step in trajectory plots
    # Table I's row 1: the VAPOR-style pose regressor of kse.net.vapor (renders the simulated
    # world, so it runs only on a dataset that kse.sim wrote); vapor_config: its
    # kse.net.vapor.VaporConfig (docs/experiment.md, "VAPOR")
    vapor: bool = True
    vapor_config: VaporConfig = field(default_factory=_default_vapor)
    # torch device of KSE-Net's training and prediction (kse.net.device: cpu, cuda, cuda:N, auto);
    # a resumed run may change it (steps.RESUME_IGNORED): devices agree within float tolerance
    device: str = "cpu"
    # torch threads of the run (0: one per core, as before this key existed). On a 2-core machine
    # that another job shares, 1 is the safe choice: 2 threads then wait on each other at every
    # parallel region (measured on the shared dev box: KSE-Net training 5-45x slower than on
    # 1 thread). KSE-Net's training runs on this many threads too, 0 meaning
    # kse.net.repro.TRAIN_THREADS (1), so that it gives the same bits on any machine; the bits
    # depend on the thread count (docs/kse-net.md, "Reproducible training"). A resumed run may
    # change it.
    threads: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.train, Mapping):
            from kse.net.train import TrainConfig

            try:
                self.train = TrainConfig.from_dict(dict(self.train), where="train")
            except (TypeError, ValueError) as exc:
                msg = str(exc)
                raise ValueError(msg if msg.startswith("train") else f"train: {msg}") from None
        if isinstance(self.vapor_config, Mapping):
            from kse.net.vapor import VaporConfig

            self.vapor_config = VaporConfig.from_dict(dict(self.vapor_config), "vapor_config")

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        profile: str = "demo",
        overrides: dict[str, Any] | None = None,
    ) -> ExperimentConfig:
        """A config file holds {"base": {...}, "profiles": {"quick": {...}, ...}}; the profile's
        entries override the base, then ``overrides`` (the sections key by key; a flat key of
        the old layout warns and goes to its place in them)."""
        p = Path(path) if path is not None else CONFIG_DIR / "experiment.json"
        if not p.is_file():
            raise FileNotFoundError(f"experiment config not found: {p}")
        raw = json.loads(p.read_text())
        profiles = raw.get("profiles", {})
        if profile not in profiles:
            raise ValueError(f"profile must be one of {sorted(profiles)}, got {profile!r}")
        layers = [(f"{p} base", raw.get("base", {})), (f"{p} profile {profile!r}",
                  profiles[profile]), ("overrides", overrides or {})]  # fmt: skip
        merged: dict[str, Any] = {}
        for where, layer in layers:
            if "vapor_options" in layer:  # the old key replaced the whole mapping before it
                merged.pop("vapor_config", None)
            _merge(merged, _nested(layer, where))
        merged.setdefault("name", profile)
        unknown = _unknown_keys(merged)
        if unknown:
            raise ValueError(f"{p}: unknown experiment keys {unknown}")
        set_by = sorted(set(_flat_keys(merged.get("train"))) & set(TRAIN_SET_BY))
        if set_by:
            k = set_by[0]
            raise ValueError(
                f"{p}: train.{k}: set by the experiment from its {TRAIN_SET_BY[k]}, not in the "
                "train section"
            )
        cfg = cls(**merged)
        cfg.validate()
        return cfg

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> ExperimentConfig:
        """The config of a record (to_dict's, summary.json's and state.json's ``config``); one
        in the flat layout of older runs is mapped onto the sections first
        (upgrade_config_record)."""
        return cls(**upgrade_config_record(raw))

    def to_dict(self) -> dict[str, Any]:
        """The config as JSON data, with its sections (the train section without the keys that
        the experiment sets per net, TRAIN_SET_BY); what state.json and summary.json record."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "train":
                value = _train_section(value)
            elif f.name == "vapor_config":
                value = value.to_dict()
            out[f.name] = copy.deepcopy(value)
        return out

    def train_config(self, k: int, seed: int, progress: bool) -> TrainConfig:
        """The TrainConfig of KSE-Net with K = k and training seed ``seed``: the train section
        with that K, the seed seed + k, progress, the device and the thread count (0:
        kse.net.repro.TRAIN_THREADS, the same on every machine)."""
        t = self.train
        return replace(t, model=replace(t.model, k=k), seed=seed + k, progress=progress,
                       device=self.device, num_threads=self.threads)  # fmt: skip

    def validate(self) -> None:
        if not self.components or any(k < 1 for k in self.components):
            raise ValueError(f"components must be positive integers, got {self.components}")
        if any(not 0 <= lv < 1 for lv in self.levels):
            raise ValueError(f"levels must lie in [0, 1), got {self.levels}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0 (0: one per core), got {self.threads}")
        self._validate_train()
        if not 0 < self.val_fraction < 0.5:
            raise ValueError(f"val_fraction must lie in (0, 0.5), got {self.val_fraction}")
        if not isinstance(self.vapor, bool):
            raise ValueError(f"vapor must be true or false, got {self.vapor!r}")
        from kse.net.device import resolve_device
        from kse.net.vapor import VaporConfig

        resolve_device(self.device, "device")
        if not isinstance(self.vapor_config, VaporConfig):
            raise ValueError(f"vapor_config: must be a VaporConfig, got {self.vapor_config!r}")
        self.vapor_config.validate("vapor_config")

    def _validate_train(self) -> None:
        """The train section: TrainConfig's own checks, the experiment's (at least one epoch,
        row and batch row), and TRAIN_SET_BY's keys at their defaults."""
        from kse.net.train import TrainConfig

        t = self.train
        if not isinstance(t, TrainConfig):
            raise ValueError(f"train: must be a TrainConfig, got {t!r}")
        try:
            t.validate()
        except ValueError as exc:
            raise ValueError(f"train: {exc}") from None
        if t.epochs < 1 or t.model.len < 1 or t.batch_size < 1:
            raise ValueError("train.epochs, train.model.len and train.batch_size must be >= 1")
        default = TrainConfig()
        for key, by in TRAIN_SET_BY.items():
            obj, d = (t.model, default.model) if key.startswith("model.") else (t, default)
            name = key.rpartition(".")[2]
            if getattr(obj, name) != getattr(d, name):
                raise ValueError(
                    f"train.{key}: set by the experiment from its {by}; leave it at its default "
                    f"({getattr(d, name)!r})"
                )


def _train_section(train: TrainConfig) -> dict[str, Any]:
    """A TrainConfig's dict without TRAIN_SET_BY's keys."""
    d = train.to_dict()
    for key in TRAIN_SET_BY:
        head, _, name = key.rpartition(".")
        (d[head] if head else d).pop(name, None)
    return d


def _nest(path: str, value: Any) -> dict[str, Any]:
    """{"a": {"b": value}} of "a.b"."""
    out: Any = value
    for key in reversed(path.split(".")):
        out = {key: out}
    return dict(out)


def _merge(into: dict[str, Any], layer: Mapping[str, Any], prefix: str = "") -> None:
    """layer into ``into``: the mappings of _MERGED key by key, every other value replaced."""
    for key, value in layer.items():
        path = f"{prefix}{key}"
        old = into.get(key)
        if path in _MERGED and isinstance(value, Mapping) and isinstance(old, dict):
            _merge(old, value, path + ".")
        else:
            into[key] = copy.deepcopy(dict(value) if isinstance(value, Mapping) else value)


def _nested(layer: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A layer of a config (a file's base or profile, the overrides) with its dotted keys
    nested and the old layout's flat keys (LEGACY_KEYS) in their place, each with a
    DeprecationWarning; a dotted key outside the sections is left as it is (unknown)."""
    out: dict[str, Any] = {}
    for key, value in layer.items():
        new = LEGACY_KEYS.get(key)
        if new is not None:
            warnings.warn(
                f"{where}: experiment key {key!r} is deprecated: it is now {new!r} (the "
                f"{new.split('.')[0]} section of kse.experiment.ExperimentConfig)",
                DeprecationWarning,
                stacklevel=3,
            )
            if key == "point_widths" and value is None:  # None was the default widths
                from kse.net.model import ModelConfig

                value = list(ModelConfig().point_widths)
            key = new
        if "." in key and key.split(".")[0] in SECTIONS:
            _merge(out, _nest(key, value))
        else:
            _merge(out, {key: value})
    return out


def _flat_keys(section: Any, prefix: str = "") -> list[str]:
    """The dotted keys of a mapping (nested mappings but model.extra descended into)."""
    if not isinstance(section, Mapping):
        return []
    out = []
    for key, value in section.items():
        if isinstance(value, Mapping) and f"{prefix}{key}" == "model":
            out += _flat_keys(value, f"{prefix}{key}.")
        else:
            out.append(f"{prefix}{key}")
    return out


def _unknown_keys(merged: Mapping[str, Any]) -> list[str]:
    """The keys of a merged config that name no field: top-level ones and the sections'
    (dotted)."""
    from kse.net.model import ModelConfig
    from kse.net.train import TrainConfig
    from kse.net.vapor import VaporConfig

    top = {f.name for f in fields(ExperimentConfig)}
    known = {
        "train": {f.name for f in fields(TrainConfig)},
        "train.model": {f.name for f in fields(ModelConfig)},
        "vapor_config": {f.name for f in fields(VaporConfig)},
    }
    unknown = sorted(set(merged) - top)
    for section in SECTIONS:
        keys = _flat_keys(merged.get(section))
        for key in keys:
            head, _, name = f"{section}.{key}".rpartition(".")
            if name not in known[head]:
                unknown.append(f"{head}.{name}")
    return unknown


def upgrade_config_record(stored: Mapping[str, Any]) -> dict[str, Any]:
    """A config record (state.json's, summary.json's ``config``) with the sections, as the run
    that wrote it used them: a record of the flat layout of older runs gets its LEGACY_KEYS
    moved into the sections (one it lacks stays missing, so that a comparison still names it),
    the keys the flat layout had no key for (ModelConfig's others) at their defaults, and
    vapor_options (VaporConfig overrides) filled to the whole VaporConfig. A record with the
    sections is returned as it is (copied)."""
    if any(s in stored for s in SECTIONS) or not any(k in stored for k in LEGACY_KEYS):
        return copy.deepcopy(dict(stored))
    from kse.net.model import ModelConfig
    from kse.net.vapor import VaporConfig

    out = {k: copy.deepcopy(v) for k, v in stored.items() if k not in LEGACY_KEYS}
    model = ModelConfig().to_dict()
    train: dict[str, Any] = {
        "model": {k: v for k, v in model.items() if k not in ("k", "len", "point_widths")}
    }
    for old, new in LEGACY_KEYS.items():
        if old not in stored or not new.startswith("train."):
            continue
        value = copy.deepcopy(stored[old])
        if old == "point_widths" and value is None:
            value = model["point_widths"]
        _merge(train, _nest(new[len("train.") :], value), "train.")
    out["train"] = train
    if "vapor_options" in stored:
        try:
            out["vapor_config"] = VaporConfig.from_dict(stored["vapor_options"]).to_dict()
        except (TypeError, ValueError):  # not a valid one: kept, so that it differs
            out["vapor_config"] = copy.deepcopy(stored["vapor_options"])
    return out
