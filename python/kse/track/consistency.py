# SPDX-License-Identifier: Apache-2.0
"""Filter consistency over whole drives: does a filter's position covariance match its errors?

* ``nees_position``: the per-step position NEES e^T P^-1 e (chi2_2 for a consistent filter);
* ``windowed_mean_nees`` and ``nees_band``: its centred moving average over W valid steps and
  the two-sided band of the mean of W independent chi2_2 values;
* ``radius_for_level``: the radius r with P(|e| <= r) = level for e ~ N(0, P), the circle that
  holds the error with that probability (|e|^2 is a generalized chi-square: Hoyt distribution);
* ``plot_consistency`` (one PNG, one column per filter/condition) and ``consistency_summary``
  (per panel: fraction of errors inside each radius, ANEES).

Covariances may be (N, d, d) with d >= 2; the leading 2x2 block (x, y) is the position one, as in
``kse.io.plotting``. Errors are e = r_gt - r_hat in metres. Reading the plots: docs/consistency.md.
"""

from __future__ import annotations

import math
import os
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import special, stats

from kse.eval.metrics import CREDIBILITY_LEVELS as LEVELS
from kse.eval.metrics import (
    as_covs2,
    check_window,
    eig2,
    nees_band,
    nees_position,
    windowed_mean_nees,
)

__all__ = [
    "ConsistencyPanel",
    "consistency_summary",
    "nees_band",
    "nees_position",
    "plot_consistency",
    "radius_for_level",
    "windowed_mean_nees",
]

_F64 = npt.NDArray[np.float64]
nan = float("nan")

# Quadrature of the exact cdf (see _cdf_scaled): 32-node Gauss-Legendre for b <= _B_SWITCH,
# 24-node Gauss-Hermite above; both are accurate to ~1e-14 absolute over the whole range
# (checked against 30-digit mpmath quadrature for b in [4, 24], s/l1 in [1e-3, 30]).
_B_SWITCH = 8.0
_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)
_GL_PHI = (_GL_X + 1.0) * (np.pi / 4.0)  # nodes on [0, pi/2]
_GL_W = _GL_W * (np.pi / 4.0)
_GL_COS, _GL_SIN = np.cos(_GL_PHI), np.sin(_GL_PHI)
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(24)  # weight exp(-z^2 / 2)
_GH_W = _GH_W / np.sqrt(2.0 * np.pi)
# l2 / l1 below this: |e|^2 = l1 z1^2 to relative 1e-15 (chi2_1 closed form); above 1 - this:
# isotropic closed form.
_RHO_ZERO = 1e-15
_RHO_ONE = 1e-12


def _cdf_scaled(s: _F64, rho: _F64) -> _F64:
    """P(z1^2 + rho z2^2 <= s), z1, z2 independent N(0, 1), 0 < rho <= 1, s > 0 (arrays).

    Conditioning on z2 (the small-variance component): F = E[erf(sqrt((s - rho z2^2) / 2))] over
    |z2| <= b = sqrt(s / rho). For b <= 8: z2 = b sin(phi), F = 2 int_0^{pi/2} b phi_N(b sin phi)
    cos(phi) erf(sqrt(s / 2) cos phi) dphi, an analytic integrand (no endpoint singularity) for
    Gauss-Legendre. For b > 8 the cut-off carries < 1e-15 of the mass and Gauss-Hermite in z2
    converges fast (the integrand's branch points lie at +-b)."""
    out = np.empty_like(s)
    b2 = s / rho
    small = b2 <= _B_SWITCH * _B_SWITCH
    if small.any():
        b = np.sqrt(b2[small])[:, None]
        k = np.sqrt(0.5 * s[small])[:, None]
        g = np.exp(-0.5 * (b * _GL_SIN) ** 2) * _GL_COS * special.erf(k * _GL_COS)
        out[small] = (2.0 / np.sqrt(2.0 * np.pi)) * b[:, 0] * (g @ _GL_W)
    big = ~small
    if big.any():
        arg = s[big][:, None] - rho[big][:, None] * (_GH_X * _GH_X)
        out[big] = special.erf(np.sqrt(0.5 * np.maximum(arg, 0.0))) @ _GH_W
    return out


def _pdf_scaled(s: _F64, rho: _F64) -> _F64:
    """Density of z1^2 + rho z2^2 at s > 0, 0 < rho < 1:
    exp(-s (1 + rho) / (4 rho)) I0(s (1 - rho) / (4 rho)) / (2 sqrt(rho))."""
    x = s * (1.0 - rho) / (4.0 * rho)
    return np.exp(-0.5 * s) * special.i0e(x) / (2.0 * np.sqrt(rho))


def radius_for_level(covs: npt.ArrayLike, level: float) -> _F64:
    """Radius r (N,) with P(|e| <= r) = level for e ~ N(0, P), covs (N, 2, 2) (or (N, d, d): the
    leading 2x2 block): the circle about the estimate that holds the error with that probability.

    |e|^2 = l1 z1^2 + l2 z2^2 with l1 >= l2 the eigenvalues of P (a generalized chi-square; |e|
    follows the Hoyt distribution). Isotropic P (l1 = l2 = l): r = sqrt(-2 l ln(1 - level)).
    l2 = 0: r = sqrt(l1 chi2_1 quantile(level)). Otherwise the exact cdf is evaluated by 1-D
    quadrature (~1e-15 absolute) and inverted by safeguarded Newton steps (bracketed between the
    l1 chi2_1 and l1 chi2_2 quantiles). Against 30-digit mpmath the radius is within 1e-13
    (relative) for levels up to 0.997 and 2e-11 at 0.99999, for l2 / l1 from 1e-13 to 1; the
    error grows as 1 - level shrinks (a fixed cdf error over a smaller tail density).

    Rows with non-finite entries give NaN, as do P with an eigenvalue below -1e-9 * the largest
    (not a covariance); smaller negative eigenvalues (round-off) count as 0; P = 0 gives 0."""
    if not isinstance(level, int | float | np.floating) or not 0.0 < float(level) < 1.0:
        raise ValueError(f"level: must lie in (0, 1), got {level!r}")
    level = float(level)
    p = as_covs2(covs, "covs")
    out = np.full(p.shape[0], np.nan)
    ok = np.asarray(np.isfinite(p).all(axis=(1, 2)))
    l1, l2, _ = eig2(np.where(ok[:, None, None], p, 0.0))
    ok &= (l1 >= 0) & (l2 >= -1e-9 * np.abs(l1))
    l2 = np.clip(l2, 0.0, None)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(l1 > 0, l2 / np.where(l1 > 0, l1, 1.0), 1.0)
    c2 = -2.0 * math.log1p(-level)  # chi2_2 quantile
    c1 = float(stats.chi2.ppf(level, 1))
    s = np.full(p.shape[0], np.nan)  # |e|^2 quantile / l1
    s[ok & (l1 == 0)] = 0.0
    iso = ok & (l1 > 0) & (rho >= 1.0 - _RHO_ONE)
    s[iso] = c2
    line = ok & (l1 > 0) & (rho <= _RHO_ZERO)
    s[line] = c1
    gen = np.flatnonzero(ok & (l1 > 0) & (rho > _RHO_ZERO) & (rho < 1.0 - _RHO_ONE))
    if gen.size:
        s[gen] = _invert_cdf(rho[gen], level, c1, c2)
    out[ok] = np.sqrt(l1[ok] * s[ok])
    return out


def _invert_cdf(rho: _F64, level: float, c1: float, c2: float) -> _F64:
    """s with P(z1^2 + rho z2^2 <= s) = level; Newton steps kept inside a shrinking bracket,
    a geometric bisection step where Newton would leave it."""
    # z1^2 <= Q <= z1^2 + z2^2 and Q >= rho (z1^2 + z2^2): bracket [max(c1, rho c2), c2]
    lo = np.maximum(c1, rho * c2)
    hi = np.full_like(rho, c2)
    # start: Patnaik's moment-matched g chi2_h (mean 1 + rho, variance 2 (1 + rho^2))
    g = (1.0 + rho * rho) / (1.0 + rho)
    x = g * stats.chi2.ppf(level, (1.0 + rho) / g)
    x = np.where((x > lo) & (x < hi), x, np.sqrt(lo * hi))
    act = np.arange(rho.size)
    for _ in range(200):
        xa, ra = x[act], rho[act]
        f = _cdf_scaled(xa, ra) - level
        below = f < 0
        lo[act] = np.where(below, xa, lo[act])
        hi[act] = np.where(below, hi[act], xa)
        d = _pdf_scaled(xa, ra)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = xa - f / d
        la, ha = lo[act], hi[act]
        bad = ~np.isfinite(xn) | (xn <= la) | (xn >= ha)
        xn = np.where(f == 0, xa, np.where(bad, np.sqrt(la * ha), xn))
        done = (np.abs(xn - xa) <= 1e-14 * xa) | (ha - la <= 4e-16 * ha) | (f == 0)
        x[act] = xn
        act = act[~done]
        if act.size == 0:
            break
    return x


@dataclass
class ConsistencyPanel:
    """One filter run on one condition (one column of ``plot_consistency``).

    t (N,) seconds; covs (N, 2, 2) (or (N, d, d)) position covariances; the error either as its
    magnitude ``error`` (N,) metres or as vectors ``error_xy`` (N, 2) (then error = |error_xy|);
    ``nees`` (N,) or, when absent, computed from error_xy and covs. NaN rows: no estimate.
    rejected (N,) bool: the fix of that step was rejected by the gate; restarts (N,) bool: the
    filter was (re)initialised at that step."""

    label: str
    condition: str
    t: npt.ArrayLike
    covs: npt.ArrayLike
    error: npt.ArrayLike | None = None
    error_xy: npt.ArrayLike | None = None
    nees: npt.ArrayLike | None = None
    rejected: npt.ArrayLike | None = None
    restarts: npt.ArrayLike | None = None


@dataclass
class _Checked:
    label: str
    condition: str
    t: _F64
    covs: _F64
    error: _F64
    nees: _F64
    rejected: npt.NDArray[np.bool_]
    restarts: npt.NDArray[np.bool_]


def _as_panel(p: ConsistencyPanel | Mapping[str, Any], i: int) -> ConsistencyPanel:
    if isinstance(p, ConsistencyPanel):
        return p
    if not isinstance(p, Mapping):
        raise ValueError(f"panels[{i}]: must be a ConsistencyPanel or a dict, got {type(p)}")
    names = {f.name for f in fields(ConsistencyPanel)}
    extra = sorted(set(p) - names)
    if extra:
        raise ValueError(f"panels[{i}]: unknown keys {extra}; allowed: {sorted(names)}")
    missing = sorted(k for k in ("label", "condition", "t", "covs") if k not in p)
    if missing:
        raise ValueError(f"panels[{i}]: missing keys {missing}")
    return ConsistencyPanel(**p)


def _check_panel(raw: ConsistencyPanel | Mapping[str, Any], i: int) -> _Checked:
    p = _as_panel(raw, i)
    name = f"panels[{i}]"
    t = np.asarray(p.t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{name}.t: must have shape (N,), got {t.shape}")
    n = t.shape[0]
    covs = as_covs2(p.covs, f"{name}.covs", n)

    def given(v: npt.ArrayLike | None, what: str, shape: tuple[int, ...]) -> np.ndarray | None:
        if v is None:
            return None
        a = np.asarray(v, dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"{name}.{what}: must have shape {shape}, got {a.shape}")
        return a

    exy = given(p.error_xy, "error_xy", (n, 2))
    err = given(p.error, "error", (n,))
    if err is None and exy is None:
        raise ValueError(f"{name}.error: give the error magnitude (N,) or error_xy (N, 2)")
    if err is None:
        err = np.hypot(exy[:, 0], exy[:, 1])  # type: ignore[index]
    nees = given(p.nees, "nees", (n,))
    if nees is None and exy is None:
        raise ValueError(f"{name}.nees: give nees (N,) or error_xy (N, 2) to compute it from")
    if nees is None:
        nees = nees_position(exy, covs)  # type: ignore[arg-type]

    def flags(v: npt.ArrayLike | None, what: str) -> npt.NDArray[np.bool_]:
        if v is None:
            return np.zeros(n, dtype=bool)
        f = np.asarray(v)
        if f.shape != (n,):
            raise ValueError(f"{name}.{what}: must have shape ({n},), got {f.shape}")
        return f.astype(bool)

    return _Checked(
        str(p.label),
        str(p.condition),
        t,
        covs,
        err,
        nees,
        flags(p.rejected, "rejected"),
        flags(p.restarts, "restarts"),
    )


def _check_panels(panels: Sequence[ConsistencyPanel | Mapping[str, Any]]) -> list[_Checked]:
    if isinstance(panels, ConsistencyPanel | Mapping):
        panels = [panels]
    if len(panels) == 0:
        raise ValueError("panels: need at least one panel")
    return [_check_panel(p, i) for i, p in enumerate(panels)]


def consistency_summary(
    panels: Sequence[ConsistencyPanel | Mapping[str, Any]],
    levels: Sequence[float] = LEVELS,
) -> list[dict[str, Any]]:
    """Per panel, for tables: label, condition, ``steps`` (steps with a finite error and
    covariance), ``inside_<100 level>`` (e.g. ``inside_68.3``: the fraction of those steps with
    |e| <= radius_for_level(P, level); NaN without steps), ``nees_steps`` (steps with a NEES) and
    ``anees`` (their mean NEES, 2 for a consistent filter; NaN without steps, +inf when a
    singular covariance met an error)."""
    return [
        _summary_row(p, [radius_for_level(p.covs, lv) for lv in levels], levels)
        for p in _check_panels(panels)
    ]


def _summary_row(p: _Checked, radii: list[_F64], levels: Sequence[float]) -> dict[str, Any]:
    ok = np.isfinite(p.error) & np.all([np.isfinite(r) for r in radii], axis=0)
    row: dict[str, Any] = {"label": p.label, "condition": p.condition, "steps": int(ok.sum())}
    for lv, r in zip(levels, radii, strict=True):
        row[f"inside_{100 * lv:.1f}"] = float(np.mean(p.error[ok] <= r[ok])) if ok.any() else nan
    v = p.nees[~np.isnan(p.nees)]
    row["nees_steps"] = int(v.size)
    row["anees"] = float(np.mean(v)) if v.size else nan
    return row


def _robust_top(values: list[_F64], margin: float = 1.3) -> float:
    """Upper y limit: margin * the 99th percentile of the finite values, or just above their
    maximum when that is lower (no clipping needed)."""
    v = np.concatenate([x[np.isfinite(x)] for x in values]) if values else np.zeros(0)
    if v.size == 0:
        return 1.0
    top = float(np.max(v))
    if top <= 0.0:
        return 1.0
    lim = margin * float(np.percentile(v, 99))
    return 1.05 * top if top <= lim else lim


def plot_consistency(
    panels: Sequence[ConsistencyPanel | Mapping[str, Any]],
    path: str | os.PathLike[str],
    title: str | None = None,
    *,
    window: int = 50,
    prob: float = 0.95,
) -> Path:
    """One PNG (written atomically to path, which is returned), one column per panel (a
    ``ConsistencyPanel`` or a dict of its fields), two rows:

    * top: the error magnitude |e| over time against the filter's 68.3 / 95.4 / 99.7 % radii
      (``radius_for_level``) as nested shaded bands; rejected fixes as red ticks along the
      bottom, restarts as dashed vertical lines; the fraction of errors inside each radius;
    * bottom: the NEES averaged over ``window`` valid steps (``windowed_mean_nees``, log y)
      with the ``prob`` band of ``nees_band`` and the expected value 2.

    The y axes are zoomed to the data (margin * 99th percentile); clipped values are drawn as
    triangles on the upper edge and the plot says how many there are."""
    checked = _check_panels(panels)
    w = check_window(window)
    band = nees_band(w, prob)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kse.io.atomic import atomic_write

    ncol = len(checked)
    fig, axes = plt.subplots(
        2,
        ncol,
        figsize=(4.6 * ncol + 1.8, 7.2),
        squeeze=False,
        sharex="col",
        gridspec_kw={"height_ratios": [1.25, 1.0]},
    )
    for j, p in enumerate(checked):
        radii = [radius_for_level(p.covs, lv) for lv in LEVELS]
        row = _summary_row(p, radii, LEVELS)
        clip_top = _draw_errors(axes[0, j], p, radii)
        clip_bottom = _draw_nees(axes[1, j], p, w, band, prob)
        axes[0, j].set_title(_errors_title(p, row, clip_top), fontsize=9)
        axes[1, j].set_title(_nees_title(p, row, clip_bottom), fontsize=9)
        axes[1, j].set_xlabel("time [s]")
    axes[0, 0].set_ylabel("position error |e| [m]")
    axes[1, 0].set_ylabel(f"NEES, centred mean over {w} steps")
    for r in range(2):  # one legend per row, right of the last column: no data hidden
        _row_legend(axes[r])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(os.fspath(path))
    try:
        with atomic_write(path, "path") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return path


def _errors_title(p: _Checked, row: dict[str, Any], clip: list[str]) -> str:
    """The top panel's title: label and condition (wrapped), the fraction of errors inside
    each radius, and the clipping notes."""
    if row["steps"]:
        inside = "/".join(f"{100 * row[f'inside_{100 * lv:.1f}']:.1f}" for lv in LEVELS)
        lines = [f"inside 68.3/95.4/99.7 % radii: {inside} % of {_count(row['steps'], 'step')}"]
    else:
        lines = ["no step with an estimate"]
    head = textwrap.wrap(f"{p.label} — {p.condition}", width=60)  # panels side by side
    return "\n".join([*head, *lines, *clip])


def _nees_title(p: _Checked, row: dict[str, Any], clip: list[str]) -> str:
    """The bottom panel's title: the ANEES and its steps (and how many NEES are infinite),
    then the clipping notes."""
    anees = f"{row['anees']:.3g}" if row["nees_steps"] else "–"
    lines = [f"ANEES {anees} over {_count(row['nees_steps'], 'step')}"]
    n_inf = int(np.sum(np.isinf(p.nees)))
    if n_inf:
        lines[0] += f" ({n_inf} inf: singular P met an error)"
    return "\n".join(lines + clip)


def _row_legend(axes_row: Any) -> None:
    """One legend for a row of panels (each label once), right of its last panel."""
    handles: dict[str, Any] = {}
    for ax in axes_row:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    axes_row[-1].legend(
        handles.values(),
        handles.keys(),
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        fontsize=8,
        frameon=False,
    )


def _mark_events(ax: Any, p: _Checked, rug: bool) -> None:
    tt = p.t[p.restarts & np.isfinite(p.t)]
    for k, tr in enumerate(tt):
        ax.axvline(tr, color="tab:purple", ls="--", lw=0.9, label="restart" if k == 0 else None)
    if rug and p.rejected.any():
        ax.plot(
            p.t[p.rejected],
            np.full(int(p.rejected.sum()), 0.0),
            "|",
            ms=8,
            mew=0.8,
            color="tab:red",
            transform=ax.get_xaxis_transform(),
            label="rejected fix",
            clip_on=False,
        )


def _draw_errors(ax: Any, p: _Checked, radii: list[_F64]) -> list[str]:
    """Draws the top panel; returns the clipping note (a list of at most one line)."""
    t = p.t
    ft = np.isfinite(t)
    shades = (0.45, 0.28, 0.14)
    lower = np.zeros_like(t)
    for lv, r, a in zip(LEVELS, radii, shades, strict=True):
        label = f"{100 * lv:.1f} % radius"
        ax.fill_between(t, lower, r, color="tab:blue", alpha=a, lw=0, label=label)
        lower = r
    ok = np.isfinite(p.error) & ft
    few = int(ok.sum()) <= 60
    if few:  # bands of a few steps are slivers: mark each radius too
        for r, a in zip(radii, shades, strict=True):
            ax.plot(t, r, "_", ms=14, mew=2.0, color="tab:blue", alpha=min(1.0, 2.0 * a))
    ax.plot(t, p.error, "-", color="k", lw=0.6, marker="." if few else None, ms=5, label="|e|")
    top = _robust_top([p.error[ok], radii[-1][ft]])
    ax.set_ylim(0.0, top)
    over = ok & (p.error > top)
    r_over = int(np.sum(radii[-1][ft] > top))
    notes = []
    if over.any():
        y = np.full(int(over.sum()), 0.97 * top)
        ax.plot(t[over], y, "^", ms=4, color="k", label="|e| above the axis")
        notes.append(f"{_count(int(over.sum()), 'error')} (▲)")
    if r_over:
        notes.append(f"99.7 % radius at {_count(r_over, 'step')}")
    _mark_events(ax, p, rug=True)
    _set_xlim(ax, t)
    ax.grid(alpha=0.3, lw=0.5)
    return [f"y clipped at {top:.3g} m: " + ", ".join(notes) + " above"] if notes else []


def _draw_nees(ax: Any, p: _Checked, w: int, band: tuple[float, float], prob: float) -> list[str]:
    """Draws the bottom panel; returns the clipping note (a list of at most one line)."""
    from matplotlib import ticker

    t = p.t
    wn = windowed_mean_nees(p.nees, w)
    ax.set_yscale("log")
    label = f"{100 * prob:g} % band (independent steps)"
    ax.axhspan(band[0], band[1], color="tab:green", alpha=0.18, lw=0, label=label)
    ax.axhline(2.0, color="tab:green", ls="--", lw=1.0, label="expected NEES 2")
    ax.plot(t, wn, "-", color="k", lw=0.9, label=f"NEES, mean over {w} steps")
    fin = wn[np.isfinite(wn) & (wn > 0)]
    top = max(_robust_top([fin], margin=1.6), 1.25 * band[1])
    bottom = band[0] / 1.25
    if fin.size:
        bottom = min(bottom, float(np.percentile(fin, 1)) / 1.6)
    ax.set_ylim(bottom, top)
    over = np.isfinite(t) & (wn > top)  # +inf counts (singular covariance)
    notes = []
    if over.any():
        y = np.full(int(over.sum()), top / 1.06)
        ax.plot(t[over], y, "^", ms=4, color="k", label="NEES above the axis")
        notes.append(f"y clipped at {top:.3g}: {_count(int(over.sum()), 'step')} above (▲)")
    under = np.isfinite(t) & (wn < bottom)
    if under.any():
        notes.append(f"{_count(int(under.sum()), 'step')} below {bottom:.2g}")
    _mark_events(ax, p, rug=False)
    if not fin.size:
        msg = f"fewer than {w} steps with a NEES" if np.any(~np.isnan(p.nees)) else "no NEES"
        ax.text(0.5, 0.5, msg, transform=ax.transAxes, ha="center", va="center", fontsize=9)
    ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    _set_xlim(ax, t)
    ax.grid(alpha=0.3, lw=0.5, which="major")
    return ["; ".join(notes)] if notes else []


def _count(k: int, word: str) -> str:
    return f"{k} {word}" if k == 1 else f"{k} {word}s"


def _set_xlim(ax: Any, t: _F64) -> None:
    ft = t[np.isfinite(t)]
    if ft.size == 0:
        return
    lo, hi = float(ft.min()), float(ft.max())
    pad = 0.5 if hi == lo else 0.01 * (hi - lo)
    ax.set_xlim(lo - pad, hi + pad)
