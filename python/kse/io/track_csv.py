# SPDX-License-Identifier: Apache-2.0
"""The CSV of ``kse track`` and the C++ program ``kse_track``: fixes with their car-frame
mixtures in, the filtered track out (docs/filters.md, "kse track / kse_track")."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from kse.io.atomic import atomic_write

__all__ = ["TRACK_HEADER", "read_track_csv", "write_track_csv"]

TRACK_HEADER = "t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized"


def read_track_csv(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Columns t,x,y,w0,sx0,sy0,rho0[,...][,gt_x,gt_y]; empty x, y = no fix. Returns t (N,),
    fixes (N, 2), mixtures (N, K, 4) and ground_truth (N, 2) or None."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    lines = p.read_text().splitlines()
    if not lines:
        raise ValueError(f"{p}: empty file (expected a header t,x,y,w0,sx0,sy0,rho0)")
    header = lines[0].strip().split(",")
    if header[:3] != ["t", "x", "y"]:
        raise ValueError(f"{p}: header must start with t,x,y,w0,sx0,sy0,rho0")
    data = np.genfromtxt(p, delimiter=",", skip_header=1, dtype=np.float64, ndmin=2)
    has_gt = header[-2:] == ["gt_x", "gt_y"]
    mix_cols = len(header) - 3 - (2 if has_gt else 0)
    if mix_cols < 4 or mix_cols % 4:
        raise ValueError(f"{p}: after t,x,y there must be 4 columns (w,sx,sy,rho) per component")
    n = data.shape[0]
    return {
        "t": data[:, 0],
        "fixes": data[:, 1:3],
        "mixtures": data[:, 3 : 3 + mix_cols].reshape(n, mix_cols // 4, 4),
        "ground_truth": data[:, -2:] if has_gt else None,
    }


def write_track_csv(path: str | os.PathLike[str], t: np.ndarray, res: Any) -> Path:
    """A kse.TrackResult as TRACK_HEADER rows (with ``,error,level`` when it has ground-truth
    statistics), at full float64 precision, atomically."""
    cols = [np.asarray(t)[:, None], res.states, res.covs[:, 0, 0:2], res.covs[:, 1, 1:2]]
    cols += [res.rejected[:, None].astype(float), res.initialized[:, None].astype(float)]
    header = TRACK_HEADER
    if res.error is not None and res.level is not None:
        cols += [res.error[:, None], res.level[:, None]]
        header += ",error,level"
    with atomic_write(path, "path") as tmp:
        np.savetxt(tmp, np.hstack(cols), delimiter=",", header=header, comments="", fmt="%.17g")
    return Path(path)
