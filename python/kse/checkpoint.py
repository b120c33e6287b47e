# SPDX-License-Identifier: Apache-2.0
"""The training-checkpoint format, shared by kse.train (writes, resumes) and kse.predictor
(``kse export``: checkpoint -> TorchScript).

A checkpoint is a ``torch.save`` dict with ``format`` = ``"kse-checkpoint"``, ``version``,
``kse_version``, ``config`` (TrainConfig.to_dict()), ``model`` / ``optimizer`` state dicts,
``epoch`` (epochs finished), ``history``, ``best_val``, ``best_epoch`` and ``rng`` (torch, numpy
and Python RNG states). This module depends on kse.model and kse._io only, so that train and
predictor can both import it at top level.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from kse._io import atomic_write
from kse.model import KseNet, ModelConfig

CHECKPOINT_FORMAT = "kse-checkpoint"
CHECKPOINT_VERSION = 1

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "load_checkpoint",
    "model_from_checkpoint",
    "save_checkpoint",
]


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> None:
    """torch.save ``state`` to path atomically (a crash mid-write leaves the old file)."""
    with atomic_write(path, "path") as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint written by kse.train.train(); ValueError for anything else."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from exc
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} file")
    return ck


def model_from_checkpoint(ck: dict[str, Any]) -> KseNet:
    """The KSE-Net of a loaded checkpoint, in eval mode."""
    model = KseNet(ModelConfig(**ck["config"]["model"]))
    model.load_state_dict(ck["model"])
    model.eval()
    return model
