# SPDX-License-Identifier: Apache-2.0
"""The one comparison of a stored run configuration with the current one, for resuming
(kse.net.train's checkpoint, kse.experiment's state.json). Keys that cannot change results
(progress bars, thread counts, output-only options) are left out by the caller; the rest must be
equal, and a difference is named key by key. Standard library only."""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

__all__ = ["config_differences"]

_ABSENT = object()


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(_flat(value, name + "."))
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


def config_differences(
    stored: Mapping[str, Any],
    current: Mapping[str, Any],
    ignore: Collection[str] = (),
    *,
    where: str = "checkpoint",
) -> list[str]:
    """``"setting 'epochs' differs: checkpoint 20, now 30"`` for every key (dotted for nested
    mappings; tuples compare equal to lists) whose values differ, except those in ``ignore``."""
    a, b = _flat(stored), _flat(current)
    out = []
    for key in sorted(set(a) | set(b)):
        if key in ignore or key.split(".", 1)[0] in ignore:
            continue
        old, new = a.get(key, _ABSENT), b.get(key, _ABSENT)
        if old != new:
            show = ["(not set)" if v is _ABSENT else repr(v) for v in (old, new)]
            out.append(f"setting {key!r} differs: {where} {show[0]}, now {show[1]}")
    return out
