# SPDX-License-Identifier: Apache-2.0
"""The training-checkpoint format, shared by kse.net.train (writes, resumes) and kse.net.predictor
(``kse export``: checkpoint -> TorchScript).

The training state is a dict with ``format`` = ``"kse-checkpoint"``, ``version``,
``kse_version``, ``config`` (TrainConfig.to_dict()), ``model`` / ``optimizer`` state dicts,
``epoch`` (epochs finished), ``history``, ``best_val``, ``best_epoch`` and ``rng`` (torch, numpy
and Python RNG states; ``cuda`` too when trained on a CUDA device), every tensor on the CPU.
Version 2 files (written since) are a ``torch.save`` wrapper ``{"format", "version": 2,
"sha256", "payload"}`` whose ``payload`` is the ``torch.save`` bytes of that state (a uint8
tensor, so that they are stored raw) and ``sha256`` their SHA-256,
checked on load; version 1 files (the state itself, no checksum) still load, with a warning
(docs/kse-net.md). This module depends on kse.net.model and
kse.io.atomic only, so that train and predictor can both import it at top level.
"""

from __future__ import annotations

import hashlib
import io
import os
import warnings
from pathlib import Path
from typing import Any

import torch

from kse.io.atomic import atomic_write, check_sha256
from kse.net.model import KseNet, ModelConfig

CHECKPOINT_FORMAT = "kse-checkpoint"
CHECKPOINT_VERSION = 2
STATE_KEYS = ("config", "model", "optimizer", "epoch", "history", "best_val", "best_epoch", "rng")

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "load_checkpoint",
    "model_from_checkpoint",
    "save_checkpoint",
]


def _to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor in its dicts, lists and tuples on the CPU (tensors already
    there are kept as they are, so a CPU run's bytes do not change)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> None:
    """Write ``state`` as a version-2 checkpoint (payload + SHA-256), atomically (a crash
    mid-write leaves the old file). Tensors are saved on the CPU, whatever device they are on,
    so that a checkpoint loads (and a run resumes) on any machine."""
    buf = io.BytesIO()
    torch.save(_to_cpu(state), buf)
    payload = buf.getvalue()
    wrapper = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8),
    }
    with atomic_write(path, "path") as tmp:
        torch.save(wrapper, tmp)


def _torch_load(path: Path, source: Any, what: str) -> Any:
    try:
        return torch.load(source, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable {what} ({type(exc).__name__}: {exc})") from exc


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The training state of a checkpoint written by kse.net.train.train(); ValueError naming the
    file for anything else: another kind of file, a newer version, a checksum mismatch."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ck = _torch_load(path, path, "checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} file")
    version = ck.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{path}: version: must be a positive integer, got {version!r}")
    if version > CHECKPOINT_VERSION:
        raise ValueError(
            f"{path}: version: must be <= {CHECKPOINT_VERSION} (this kse), got {version}"
        )
    if version == 1:
        warnings.warn(
            f"{path}: checkpoint format version 1 carries no checksum; loaded without an "
            "integrity check",
            stacklevel=2,
        )
        state = ck
    else:
        tensor = ck.get("payload")
        if not isinstance(tensor, torch.Tensor) or tensor.dtype != torch.uint8 or tensor.ndim != 1:
            raise ValueError(f"{path}: payload: must be a 1-D uint8 tensor, got {tensor!r:.60}")
        payload = tensor.numpy().tobytes()
        check_sha256(path, ck.get("sha256"), hashlib.sha256(payload).hexdigest())
        state = _torch_load(path, io.BytesIO(payload), "checkpoint payload")
        if not isinstance(state, dict):
            raise ValueError(f"{path}: payload: must be a dict, got {type(state).__name__}")
    for key in STATE_KEYS:
        if key not in state:
            raise ValueError(f"{path}: {key}: missing from the checkpoint")
    return state


def model_from_checkpoint(ck: dict[str, Any]) -> KseNet:
    """The KSE-Net of a loaded checkpoint, in eval mode."""
    model = KseNet(ModelConfig(**ck["config"]["model"]))
    model.load_state_dict(ck["model"])
    model.eval()
    return model
