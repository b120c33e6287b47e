# SPDX-License-Identifier: Apache-2.0
"""The torch device of training, experiments and the predictor (docs/kse-net.md, "Devices").

``"cpu"`` (the default everywhere), ``"cuda"`` / ``"cuda:N"`` when torch sees a CUDA device, or
``"auto"``: ``"cuda"`` if ``torch.cuda.is_available()``, else ``"cpu"``. Anything else, or a CUDA
device that is not there, is a ValueError naming the argument, before torch is asked to use it.
"""

from __future__ import annotations

import copy
import re
from typing import Any

import torch

__all__ = ["DEVICE_CHOICES", "cpu_copy", "module_device", "resolve_device"]

DEVICE_CHOICES = "'cpu', 'cuda', 'cuda:N' or 'auto'"
_CUDA = re.compile(r"cuda(?::(\d+))?")


def resolve_device(device: str | torch.device, arg: str = "device") -> torch.device:
    """The torch.device for ``device`` (see the module doc); ``arg`` names the argument in the
    ValueError for an unknown or unavailable device."""
    name = str(device) if isinstance(device, torch.device) else device
    if not isinstance(name, str):
        raise ValueError(f"{arg}: must be {DEVICE_CHOICES}, got {device!r}")
    name = name.strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    m = _CUDA.fullmatch(name)
    if m is None:
        raise ValueError(f"{arg}: must be {DEVICE_CHOICES}, got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"{arg}: {device!r} requested but torch.cuda.is_available() is False")
    if m.group(1) is None:
        return torch.device("cuda")
    index, count = int(m.group(1)), torch.cuda.device_count()
    if index >= count:
        raise ValueError(f"{arg}: {device!r} requested but torch sees {count} CUDA device(s)")
    return torch.device("cuda", index)


def module_device(module: Any) -> torch.device:
    """The device of a module's first parameter or buffer (CPU for a module without any)."""
    for t in list(module.parameters()) + list(module.buffers()):
        return t.device  # type: ignore[no-any-return]
    return torch.device("cpu")


def cpu_copy(module: Any) -> Any:
    """``module`` itself when all its tensors are on the CPU, else a CPU copy (the original stays
    on its device): what the exports script or trace."""
    tensors = list(module.parameters()) + list(module.buffers())
    if all(t.device.type == "cpu" for t in tensors):
        return module
    return copy.deepcopy(module).cpu()
