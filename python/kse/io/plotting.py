# SPDX-License-Identifier: Apache-2.0
"""Track plots: the filtered trajectory with uncertainty ellipses, fixes, rejected fixes and the
ground truth, drawn with matplotlib (Agg) into an Axes or written to a PNG atomically.

The axes frame the data: ``track_limits`` takes robust limits (percentiles) of the track and the
ground truth with a margin, so a 1 km ellipse or a fix 5 km off never sets the view (what lies
outside is clipped). A written PNG has an error-over-time panel when the ground truth is given.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["ellipse_points", "error_bound", "plot_track", "track_limits"]

# track_limits: the central share of the points that sets the view, the margin around it
LIMIT_PERCENTILES = (1.0, 99.0)
MARGIN_SHARE = 0.1
MIN_MARGIN_M = 10.0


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


def track_limits(
    *point_sets: npt.ArrayLike | None,
    percentiles: tuple[float, float] = LIMIT_PERCENTILES,
    margin: float = MARGIN_SHARE,
    min_margin: float = MIN_MARGIN_M,
) -> tuple[tuple[float, float], tuple[float, float]]:
    """((x0, x1), (y0, y1)) framing the finite rows of the (N, >=2) point sets (the track and
    the ground truth; not the fixes or ellipses): per axis the ``percentiles`` of all points,
    widened by ``margin`` of the larger span (at least ``min_margin`` metres), and the shorter
    side widened to the longer about its centre (an equal-aspect view)."""
    pts = [np.asarray(p, np.float64)[:, :2] for p in point_sets if p is not None]
    xy = np.concatenate(pts) if pts else np.zeros((0, 2))
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if not len(xy):
        raise ValueError("point_sets: no finite point to frame")
    lo, hi = np.percentile(xy, percentiles, axis=0)
    half = 0.5 * float(np.max(hi - lo))
    half += max(margin * 2.0 * half, min_margin)
    c = 0.5 * (lo + hi)
    return (c[0] - half, c[0] + half), (c[1] - half, c[1] + half)


def error_bound(covs: npt.ArrayLike, level: float = 0.954) -> np.ndarray:
    """The semi-major axis of each level-p ellipse of the position covariances (N, >=2, >=2):
    sqrt(chi2_2^-1(p) lambda_max), with chi2_2^-1(p) = -2 ln(1 - p) in closed form. A track
    error beyond it lies outside that ellipse, whatever the direction: the bound the error panel
    draws, so that over-confidence shows at a glance."""
    p = np.asarray(covs, dtype=np.float64)[:, :2, :2]
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: must lie in (0, 1), got {level}")
    lam = np.linalg.eigvalsh(0.5 * (p + np.swapaxes(p, 1, 2)))[:, -1]
    return np.sqrt(-2.0 * np.log1p(-level) * np.maximum(lam, 0.0))


def _error_panel(
    ax: Any, t: np.ndarray, s: np.ndarray, gt: np.ndarray, f: Any, bound: np.ndarray, level: float
) -> None:
    """|track - ground truth| (and |fix - ground truth|) over time, with the track's level-p
    bound (error_bound) as a band: the frames where the error leaves it are marked."""
    d = np.hypot(*(s[:, :2] - gt[:, :2]).T)
    ax.fill_between(t, 0.0, bound, color="tab:blue", alpha=0.12, lw=0,
                    label=f"{100 * level:.1f}% ellipse, semi-major axis")  # fmt: skip
    out = d > bound
    if out.any():
        ax.plot(t[out], d[out], "o", ms=3, mfc="none", color="tab:red",
                label=f"outside the bound ({100 * out.mean():.0f}% of frames)")  # fmt: skip
    ax.plot(t, d, "-", color="tab:blue", lw=1.2, label="track")
    if f is not None:
        ax.plot(t, np.hypot(*(f - gt[:, :2]).T), ".", ms=3, color="tab:orange", label="fixes")
        d = np.hypot(*(s[:, :2] - gt[:, :2]).T)
        top = np.nanpercentile(np.r_[d, np.hypot(*(f - gt[:, :2]).T)], 95) if len(d) else 1.0
        ax.set_ylim(0.0, max(1.5 * float(top), 1.0) if np.isfinite(top) else None)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def _check_track(
    t: npt.ArrayLike, states: npt.ArrayLike, covs: npt.ArrayLike, every: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """plot_track's t (N,), states and covs as float arrays, their shapes and every checked."""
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
    return tt, s, p


def _track_figure(error_panel: bool) -> tuple[Any, Any, Any]:
    """(figure, track Axes, error Axes or None) of a written plot (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not error_panel:
        fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
        return fig, ax, None
    fig, (ax, ax_err) = plt.subplots(
        2, 1, figsize=(8, 10.5), dpi=120, gridspec_kw={"height_ratios": [3, 1]}
    )
    return fig, ax, ax_err


def _draw_fixes(
    ax: Any, fixes: npt.ArrayLike | None, rejected: npt.ArrayLike | None, n: int
) -> npt.NDArray[np.float64] | None:
    """Draws the accepted fixes (finite rows) as dots and the rejected ones as red crosses;
    returns the fixes as a float array (None without fixes)."""
    if fixes is None:
        return None
    f = np.asarray(fixes, dtype=np.float64)
    ok = np.isfinite(f).all(axis=1)
    rej = np.zeros(n, bool) if rejected is None else np.asarray(rejected, dtype=bool)
    acc = ok & ~rej
    ax.plot(f[acc, 0], f[acc, 1], ".", ms=3, color="tab:orange", alpha=0.6, label="fixes")
    if rej.any():
        ax.plot(f[rej, 0], f[rej, 1], "x", ms=5, color="tab:red", label="rejected fixes")
    return f


def _draw_states(
    ax: Any, s: npt.NDArray[np.float64], p: npt.NDArray[np.float64], every: int, level: float
) -> None:
    """Draws the track and the level-p ellipses of its covariances every ``every`` steps."""
    ax.plot(s[:, 0], s[:, 1], "-", color="tab:blue", lw=1.5, label="track")
    for i in range(0, s.shape[0], every):
        e = ellipse_points(s[i], p[i], level)
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:blue", lw=0.6, alpha=0.6)
    ax.plot([], [], "-", color="tab:blue", lw=0.6, alpha=0.6, label=f"{100 * level:.1f}% ellipses")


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
    the ground truth (N, 2). The view is ``track_limits`` of the track and the ground truth.
    ax_or_path: a matplotlib Axes (returned) or a path: the figure is written there as PNG
    (atomically; with an error-over-time panel below when gt is given) and the path returned."""
    tt, s, p = _check_track(t, states, covs, every)
    own_figure = not hasattr(ax_or_path, "plot")
    if own_figure:
        fig, ax, ax_err = _track_figure(gt is not None)
    else:
        ax = ax_or_path
    g = None if gt is None else np.asarray(gt, dtype=np.float64)
    if g is not None:
        ax.plot(g[:, 0], g[:, 1], "-", color="0.3", lw=1.0, label="ground truth")
    f = _draw_fixes(ax, fixes, rejected, s.shape[0])
    _draw_states(ax, s, p, every, level)
    (x0, x1), (y0, y1) = track_limits(s, g)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    if not own_figure:
        return ax
    if g is not None:
        _error_panel(ax_err, tt, s, g, f, error_bound(p, level), level)
    from kse.io.atomic import atomic_write

    path = Path(os.fspath(ax_or_path))
    try:
        with atomic_write(path, "path") as tmp:
            fig.savefig(tmp, format="png")
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path
