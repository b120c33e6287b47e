# SPDX-License-Identifier: Apache-2.0
"""Track plots: the filtered trajectory with uncertainty ellipses, fixes, rejected fixes and the
ground truth, drawn with matplotlib (Agg) into an Axes or written to a PNG atomically."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["ellipse_points", "plot_track"]


def ellipse_points(
    mean: npt.ArrayLike, cov: npt.ArrayLike, level: float = 0.954, n: int = 64
) -> npt.NDArray[np.float64]:
    """(n, 2) points of the level-p ellipse {e : e^T C^-1 e = chi2_2 quantile(p)} about mean,
    with chi2_2 quantile(p) = -2 ln(1 - p)."""
    m = np.asarray(mean, dtype=np.float64)[:2]
    c = np.asarray(cov, dtype=np.float64)[:2, :2]
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: must lie in (0, 1), got {level}")
    r = np.sqrt(-2.0 * np.log1p(-level))
    vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
    a = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    return m + r * (circle * np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T


def plot_track(
    ax_or_path: Any,
    t: npt.ArrayLike,
    states: npt.ArrayLike,
    covs: npt.ArrayLike,
    gt: npt.ArrayLike | None = None,
    fixes: npt.ArrayLike | None = None,
    rejected: npt.ArrayLike | None = None,
    every: int = 10,
    level: float = 0.954,
    title: str | None = None,
) -> Any:
    """Draws the track (states (N, 5) or (N, 2)), level-p ellipses of covs (N, >=2, >=2) every
    `every` steps, fixes (N, 2; NaN rows skipped), rejected fixes (bool (N,)) as red crosses and
    the ground truth (N, 2). ax_or_path: a matplotlib Axes (returned) or a path: the figure is
    written there as PNG (atomically) and the path returned."""
    s = np.asarray(states, dtype=np.float64)
    p = np.asarray(covs, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < 2:
        raise ValueError(f"states: must have shape (N, 5) or (N, 2), got {s.shape}")
    n = s.shape[0]
    if tt.shape != (n,):
        raise ValueError(f"t: must have shape ({n},), got {tt.shape}")
    if p.ndim != 3 or p.shape[0] != n or p.shape[1] < 2 or p.shape[2] < 2:
        raise ValueError(f"covs: must have shape ({n}, 5, 5) or ({n}, 2, 2), got {p.shape}")
    if every < 1:
        raise ValueError(f"every: must be >= 1, got {every}")
    own_figure = not hasattr(ax_or_path, "plot")
    if own_figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    else:
        ax = ax_or_path
    if gt is not None:
        g = np.asarray(gt, dtype=np.float64)
        ax.plot(g[:, 0], g[:, 1], "-", color="0.3", lw=1.0, label="ground truth")
    if fixes is not None:
        f = np.asarray(fixes, dtype=np.float64)
        ok = np.isfinite(f).all(axis=1)
        rej = np.zeros(n, bool) if rejected is None else np.asarray(rejected, dtype=bool)
        acc = ok & ~rej
        ax.plot(f[acc, 0], f[acc, 1], ".", ms=3, color="tab:orange", alpha=0.6, label="fixes")
        if rej.any():
            ax.plot(f[rej, 0], f[rej, 1], "x", ms=5, color="tab:red", label="rejected fixes")
    ax.plot(s[:, 0], s[:, 1], "-", color="tab:blue", lw=1.5, label="track")
    for i in range(0, n, every):
        e = ellipse_points(s[i], p[i], level)
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:blue", lw=0.6, alpha=0.6)
    ax.plot([], [], "-", color="tab:blue", lw=0.6, alpha=0.6, label=f"{100 * level:.1f}% ellipses")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    if not own_figure:
        return ax
    from kse._io import atomic_write

    path = Path(os.fspath(ax_or_path))
    try:
        with atomic_write(path, "path") as tmp:
            fig.savefig(tmp, format="png")
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path
