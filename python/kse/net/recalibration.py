# SPDX-License-Identifier: Apache-2.0
"""Post-hoc recalibration of KSE-Net mixtures, fitted on held-out training fixes.

KSE-Net trained by mixture NLL is not coverage-calibrated (docs/kse-net.md, "Calibration"): the
zero-mean Gaussian family cannot express errors whose along-track offset the network sees but
whose sign it cannot state, nor the GPS label noise of the references that no input shows, and
the mis-calibration differs per condition. The recalibration maps every component covariance as

    R' = c_r^2 R + tau_r^2 I        (weights unchanged)

where r is the *regime* of the fix, chosen one of two ways (``by``):

- ``"reference"``: the reference traversal (mapping session) whose image gave the fix, known to
  the front end at run time. Each reference with at least ``min_fixes`` fitting fixes is a
  regime; the last regime, named ``"*"``, is fitted on all fitting fixes and takes the fixes of
  any other reference. A reference's GPS labels carry their own drift, and the query conditions
  that match it differ, so this is what the floor follows best (docs/kse-net.md, "Regimes").
- ``"inputs"``: the nearest of a few centroids in a space of input statistics that the model
  sees at run time (log(1 + n_valid), mean match score, share of matches whose two classes
  agree; no condition label), found by k-means on the fitting data.

``fit_recalibration`` takes the references when the fitting fixes come from at least two with
``min_fixes`` fixes each (``by="auto"``), else the inputs. Each regime gets its floor tau_r (an
isotropic floor in metres: what no input shows) and scale c_r (``floor_per_regime=False``: one
floor for all, fitted with one global scale), all so that the exact 2-D HPD coverage of the
fitting fixes at ``levels`` (default 68.3 / 95.4 / 99.7 %) is as close as possible to the
nominal one (least squares; the estimator of
``kse.eval.measurement.hpd_level``). A regime with fewer
than ``min_fixes`` fitting fixes is not formed; without inputs or references there is one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from kse import _core
from kse.eval.metrics import CREDIBILITY_LEVELS as LEVELS

FORMAT = "kse-recalibration"
VERSION = 2  # 2: regimes by reference traversal (``by``, ``references``)
FEATURES = ("log1p_n_valid", "mean_score", "class_agreement")
MIN_FIXES = 100  # default fewest fitting fixes per regime (and in all)
OTHER_REFERENCES = "*"  # the regime of references without their own (by="reference")
BY = ("inputs", "reference")
POOLED_MAX_FIXES = 3000  # the "*" regime's fit reads a seeded subset of at most this many fixes

__all__ = [
    "FEATURES",
    "MIN_FIXES",
    "OTHER_REFERENCES",
    "Recalibration",
    "cross_validate",
    "fit_model_recalibration",
    "fit_recalibration",
    "input_features",
    "raw_params",
    "transform_params",
]


def _check_params(params: Any, name: str = "params") -> np.ndarray:
    p = np.asarray(params, np.float64)
    if p.ndim != 3 or p.shape[2] != 4 or p.shape[1] < 1:
        raise ValueError(f"{name} must have shape (N, K, 4), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite")
    if np.any(p[..., 0] < 0) or np.any(p[..., 1:3] <= 0) or np.any(np.abs(p[..., 3]) >= 1):
        raise ValueError(f"{name}: need w >= 0, sigma_x, sigma_y > 0 and |rho| < 1")
    return p


def _check_inputs(dkpm: Any, mask: Any, n: int | None) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(dkpm, np.float32)
    m = np.asarray(mask, bool)
    if x.ndim != 3 or x.shape[2] != 7:
        raise ValueError(f"dkpm must have shape (N, Len, 7), got {x.shape}")
    if m.shape != x.shape[:2]:
        raise ValueError(f"mask must have shape {x.shape[:2]}, got {m.shape}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"dkpm must have one row per mixture ({n}), got {x.shape[0]}")
    return x, m


def input_features(dkpm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, 3) statistics of D_kpm that tell the regimes apart (``FEATURES``): log(1 + n_valid),
    the mean match score and the share of valid rows with class_q == class_r (0 when empty)."""
    x, m = _check_inputs(dkpm, mask, None)
    n = m.sum(axis=1)
    denom = np.maximum(n, 1)
    score = np.where(m, x[..., 4], 0.0).sum(axis=1) / denom
    agree = np.where(m, x[..., 5] == x[..., 6], False).sum(axis=1) / denom
    return np.stack([np.log1p(n), score, agree], axis=1).astype(np.float64)


def transform_params(params: np.ndarray, scale: Any, floor: Any) -> np.ndarray:
    """R' = scale^2 R + floor^2 I for every component; scale and floor are scalars or (N,)."""
    p = np.array(params, np.float64, copy=True)
    c = np.asarray(scale, np.float64).reshape(-1, 1) if np.ndim(scale) else float(scale)
    t = np.asarray(floor, np.float64).reshape(-1, 1) if np.ndim(floor) else float(floor)
    sx, sy, rho = p[..., 1].copy(), p[..., 2].copy(), p[..., 3].copy()
    vx = (c * sx) ** 2 + t**2
    vy = (c * sy) ** 2 + t**2
    p[..., 1] = np.sqrt(vx)
    p[..., 2] = np.sqrt(vy)
    p[..., 3] = c * c * rho * sx * sy / np.sqrt(vx * vy)
    return p


def _check_references(references: Any, n: int) -> np.ndarray:
    """(n,) str array of reference names from one name or a sequence of n names."""
    if isinstance(references, str):
        return np.full(n, references, dtype=object)
    r = np.asarray(references, dtype=object)
    if r.shape != (n,) or not all(isinstance(v, str) for v in r):
        raise ValueError(
            f"references must be one name or {n} reference traversal names (one per fix), "
            f"got shape {r.shape}"
        )
    return r


@dataclass
class Recalibration:
    """Per-regime covariance map R' = scale^2 R + floor^2 I (see the module doc).

    ``by="inputs"``: ``centroids`` live in the standardised feature space ((f - feature_mean) /
    feature_std); with one regime they may be empty and no inputs are needed.
    ``by="reference"``: ``references`` names the regimes, the last one ``"*"`` (every other
    reference); the fixes' reference names are needed, not their inputs."""

    scale: list[float]
    floor: list[float]  # metres
    centroids: list[list[float]] = field(default_factory=list)
    feature_mean: list[float] = field(default_factory=list)
    feature_std: list[float] = field(default_factory=list)
    n_fit: list[int] = field(default_factory=list)
    levels: list[float] = field(default_factory=lambda: list(LEVELS))
    method: str = "coverage"
    features: list[str] = field(default_factory=lambda: list(FEATURES))
    by: str = "inputs"
    references: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.scale = [float(v) for v in self.scale]
        self.floor = [float(v) for v in self.floor]
        self.centroids = [[float(v) for v in c] for c in self.centroids]
        self.feature_mean = [float(v) for v in self.feature_mean]
        self.feature_std = [float(v) for v in self.feature_std]
        self.n_fit = [int(v) for v in self.n_fit]
        self.levels = [float(v) for v in self.levels]
        self.features = [str(v) for v in self.features]
        self.references = [str(v) for v in self.references]
        r = len(self.scale)
        if r < 1:
            raise ValueError("scale must hold one value per regime (at least one)")
        if len(self.floor) != r:
            raise ValueError(f"floor must hold {r} values (one per regime), got {len(self.floor)}")
        if not all(math.isfinite(v) and v > 0 for v in self.scale):
            raise ValueError(f"scale must be finite and > 0, got {self.scale}")
        if not all(math.isfinite(v) and v >= 0 for v in self.floor):
            raise ValueError(f"floor must be finite and >= 0, got {self.floor}")
        if self.by not in BY:
            raise ValueError(f"by must be one of {list(BY)}, got {self.by!r}")
        if self.by == "reference":
            refs = self.references
            if len(refs) != r or not refs or refs[-1] != OTHER_REFERENCES:
                raise ValueError(
                    f"references must name the {r} regimes, the last one "
                    f"{OTHER_REFERENCES!r}, got {refs}"
                )
            if len(set(refs)) != r or OTHER_REFERENCES in refs[:-1]:
                raise ValueError(f"references must be distinct names, got {refs}")
            if self.centroids:
                raise ValueError('centroids must be empty with by="reference"')
        elif self.references:
            raise ValueError('references are only for by="reference"')
        elif r > 1:
            nf = len(self.features)
            if len(self.centroids) != r or any(len(c) != nf for c in self.centroids):
                raise ValueError(f"centroids must be {r} vectors of {nf} features")
            if len(self.feature_mean) != nf or len(self.feature_std) != nf:
                raise ValueError(f"feature_mean and feature_std must hold {nf} values")
            if not all(math.isfinite(v) and v > 0 for v in self.feature_std):
                raise ValueError("feature_std must be finite and > 0")
            if tuple(self.features) != FEATURES:
                raise ValueError(f"features must be {list(FEATURES)}, got {self.features}")
        if self.n_fit and len(self.n_fit) != r:
            raise ValueError(f"n_fit must hold {r} values (one per regime), got {len(self.n_fit)}")

    @classmethod
    def identity(cls) -> Recalibration:
        return cls(scale=[1.0], floor=[0.0])

    @property
    def n_regimes(self) -> int:
        return len(self.scale)

    def regimes(
        self,
        dkpm: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        references: Any = None,
        n: int | None = None,
    ) -> np.ndarray:
        """Regime index (N,) of each fix (all 0 with one regime): from its D_kpm (N, Len, 7) and
        mask (N, Len) with ``by="inputs"``, from ``references`` (one reference traversal name per
        fix, or one for all; a name without its own regime maps to ``"*"``) with
        ``by="reference"``. ``n``: the number of fixes when neither is given (one regime)."""
        size = n if n is not None else (None if dkpm is None else np.shape(dkpm)[0])
        if self.by == "reference":
            if references is None:
                raise ValueError(
                    f"references are needed: this recalibration's {self.n_regimes} regimes are "
                    f"the fixes' reference traversals ({self.references})"
                )
            if size is None:
                size = 1 if isinstance(references, str) else len(references)
            names, inverse = np.unique(_check_references(references, size).astype(str),
                                       return_inverse=True)  # fmt: skip
            index = {name: j for j, name in enumerate(self.references[:-1])}
            other = self.n_regimes - 1
            return np.array([index.get(v, other) for v in names], dtype=np.int64)[inverse]
        if self.n_regimes == 1:
            if size is None:
                raise ValueError("give dkpm (or n): the number of fixes")
            return np.zeros(size, dtype=np.int64)
        if dkpm is None or mask is None:
            raise ValueError(
                f"dkpm and mask are needed: this recalibration has {self.n_regimes} regimes "
                "chosen from the inputs"
            )
        f = input_features(dkpm, mask)
        z = (f - np.asarray(self.feature_mean)) / np.asarray(self.feature_std)
        c = np.asarray(self.centroids)
        return np.argmin(((z[:, None, :] - c[None]) ** 2).sum(axis=-1), axis=1)

    def _fix_regimes(
        self, p: np.ndarray, dkpm: np.ndarray | None, mask: np.ndarray | None, references: Any
    ) -> np.ndarray | None:
        """The regime of every row of p (None with one regime: no inputs needed)."""
        if self.n_regimes == 1:
            return None
        if self.by == "inputs" and dkpm is not None and mask is not None:
            _check_inputs(dkpm, mask, p.shape[0])
        return self.regimes(dkpm, mask, references, n=p.shape[0])

    def apply(
        self,
        params: np.ndarray,
        dkpm: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        references: Any = None,
    ) -> np.ndarray:
        """Recalibrated mixtures (N, K, 4) float64; the weights are kept. With more than one
        regime: dkpm (N, Len, 7) and mask (N, Len) for ``by="inputs"``, references (each fix's
        reference traversal name, or one for all) for ``by="reference"``."""
        p = _check_params(params)
        r = self._fix_regimes(p, dkpm, mask, references)
        if r is None:
            return transform_params(p, self.scale[0], self.floor[0])
        return transform_params(p, np.asarray(self.scale)[r], np.asarray(self.floor)[r])

    def split(
        self,
        params: np.ndarray,
        dkpm: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        references: Any = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``apply`` in its two parts: the mixtures scaled only, scale^2 R (N, K, 4), and each
        fix's floor (N,) m, so that apply = scale^2 R + floor^2 I. The floor is the part of the
        error that no input shows; kse.run_track can take it as the time-correlated part
        (``error_sigma``) and the scaled mixture as the white part (docs/filters.md)."""
        p = _check_params(params)
        r = self._fix_regimes(p, dkpm, mask, references)
        if r is None:
            r = np.zeros(p.shape[0], dtype=np.int64)
        return transform_params(p, np.asarray(self.scale)[r], 0.0), np.asarray(self.floor)[r]

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Recalibration:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} object")
        if int(d.get("version", 0)) > VERSION:
            raise ValueError(f"{FORMAT} version {d['version']} is newer than this kse")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known - {"format", "version"})
        if unknown:
            raise ValueError(f"{FORMAT}: unknown keys {unknown}")
        try:
            return cls(**{k: v for k, v in d.items() if k in known})
        except TypeError as exc:
            raise ValueError(f"{FORMAT}: {exc}") from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> Recalibration:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{FORMAT}: not JSON ({exc})") from exc
        return cls.from_dict(d)


# ----------------------------------------------------------------------------------------------
# fitting


def _kmeans(z: np.ndarray, k: int, iters: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic k-means: centroids start at the quantiles of the first principal axis
    (robust to a few outlying fixes), then Lloyd iterations."""
    zc = z - z.mean(axis=0)
    _, _, vt = np.linalg.svd(zc, full_matrices=False)
    proj = zc @ vt[0]
    order = np.argsort(proj, kind="stable")
    seeds = [order[int((j + 0.5) / k * len(order))] for j in range(k)]
    c = z[seeds].copy()
    a = np.zeros(len(z), dtype=np.int64)
    for _ in range(iters):
        a = np.argmin(((z[:, None, :] - c[None]) ** 2).sum(axis=-1), axis=1)
        new = np.array([z[a == j].mean(axis=0) if np.any(a == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c, a


class _Levels:
    """HPD levels of fixed errors under maps R' = c^2 R + tau^2 I of fixed mixtures, as a
    deterministic function of (c, tau). ``method="exact"``: the quadrature of
    kse.hpd_level_batch (the level the evaluation reports), every fix. ``"monte_carlo"``: the
    estimator of kse.eval.measurement.hpd_level with the draws made once (the maps keep the weights,
    so each draw's component and standard-normal pair can be reused: common random numbers),
    on a seeded subset of at most max_fixes fixes (bounded memory)."""

    def __init__(
        self,
        e: np.ndarray,
        p: np.ndarray,
        samples: int,
        seed: int,
        max_fixes: int,
        method: str = "exact",
    ) -> None:
        self.method = method
        self.e, self.p = e, p
        if method == "exact":
            return
        rng = np.random.default_rng(seed)
        if p.shape[0] > max_fixes:  # a seeded subset: bounded memory, coverage to < 1 point
            keep = np.sort(rng.choice(p.shape[0], size=max_fixes, replace=False))
            e, p = e[keep], p[keep]
        n, k = p.shape[0], p.shape[1]
        w = p[..., 0] / p[..., 0].sum(axis=1, keepdims=True)
        comp = (rng.random((n, samples, 1)) > np.cumsum(w, axis=1)[:, None, :]).sum(-1)
        self.comp = np.minimum(comp, k - 1)
        self.z = rng.standard_normal((n, samples, 2))
        self.e, self.p, self.w = e, p, w

    def __call__(self, c: float, tau: float) -> np.ndarray:
        q = transform_params(self.p, c, tau)
        if self.method == "exact":
            return np.asarray(_core.hpd_level_batch(q, self.e))
        from kse.eval.measurement import mixture_logpdf

        sx, sy, rho = q[..., 1], q[..., 2], q[..., 3]
        take = np.take_along_axis
        sxc, syc, rc = (take(v, self.comp, axis=1) for v in (sx, sy, rho))
        z = self.z
        x = np.stack(
            [sxc * z[..., 0], syc * (rc * z[..., 0] + np.sqrt(1 - rc * rc) * z[..., 1])], axis=-1
        )
        covs = np.empty(q.shape[:2] + (2, 2))
        covs[..., 0, 0] = sx * sx
        covs[..., 1, 1] = sy * sy
        covs[..., 0, 1] = covs[..., 1, 0] = rho * sx * sy
        lp_x = mixture_logpdf(x, self.w, covs)
        lp_e = mixture_logpdf(self.e[:, None, :], self.w, covs)
        out: np.ndarray = np.mean(lp_x >= lp_e, axis=1)
        return out


def _typical_sigma(p: np.ndarray) -> float:
    """Median over fixes of the dominant component's sqrt(sigma_x sigma_y)."""
    dom = np.argmax(p[..., 0], axis=1)
    pd = p[np.arange(len(p)), dom]
    return float(np.median(np.sqrt(pd[:, 1] * pd[:, 2])))


def _fit_scale(levels_of: _Levels, levels: np.ndarray, tau: float) -> tuple[float, float]:
    """The scale c minimising the squared coverage deviation for a fixed floor: (c, loss)."""
    from scipy.optimize import minimize_scalar

    def loss(log_c: float) -> float:
        u = levels_of(math.exp(log_c), tau)
        cov = np.array([np.mean(u <= lv) for lv in levels])
        # The coverage is a step function of c: the tiny pull towards c = 1 picks the mildest
        # scale among equally good ones.
        return float(np.sum((cov - levels) ** 2)) + 1e-6 * log_c**2

    r = minimize_scalar(loss, bounds=(math.log(0.2), math.log(5.0)), method="bounded",
                        options={"xatol": 5e-3})  # fmt: skip
    return math.exp(float(r.x)), float(r.fun)


def _fit_floor(
    levels_of: _Levels, levels: np.ndarray, floors: list[float], typical: float
) -> tuple[float, float]:
    """The (floor in metres, scale) pair with the smallest coverage deviation over the candidate
    floors (in units of ``typical``); a tiny pull picks the smallest of equally good floors."""
    best = (math.inf, 1.0, 0.0)
    for q in floors:
        c, loss = _fit_scale(levels_of, levels, q * typical)
        loss += 1e-6 * q**2
        if loss < best[0]:
            best = (loss, c, q * typical)
    return best[2], best[1]


def _check_fit_sizes(min_fixes: int, samples: int, max_fixes: int, method: str) -> None:
    """fit_recalibration's size and method arguments (ValueError naming the argument)."""
    if min_fixes < 10:
        raise ValueError(f"min_fixes must be >= 10, got {min_fixes}")
    if method not in ("exact", "monte_carlo"):
        raise ValueError(f"method must be 'exact' or 'monte_carlo', got {method!r}")
    if samples < 10:
        raise ValueError(f"samples must be >= 10, got {samples}")
    if max_fixes < min_fixes:
        raise ValueError(f"max_fixes must be >= min_fixes = {min_fixes}, got {max_fixes}")


def _input_regimes(
    dkpm: np.ndarray, mask: np.ndarray, k: int, min_fixes: int
) -> tuple[np.ndarray, dict[str, Any]]:
    """k-means regimes of the fitting inputs (fewer until every one holds min_fixes fixes):
    (assignment (N,), the Recalibration fields centroids / feature_mean / feature_std)."""
    f = input_features(dkpm, mask)
    mu, sd = f.mean(axis=0), f.std(axis=0)
    sd = np.where(sd > 1e-9, sd, 1.0)
    z = (f - mu) / sd
    assign = np.zeros(len(z), dtype=np.int64)
    while k > 1:
        centroids, assign = _kmeans(z, k)
        if np.bincount(assign, minlength=k).min() >= min_fixes:
            break
        k -= 1
    if k == 1:
        return np.zeros(len(z), dtype=np.int64), {}
    fields = {"centroids": [list(c) for c in centroids], "feature_mean": list(mu),
              "feature_std": list(sd)}  # fmt: skip
    return assign, fields


def _choose_by(
    by: str, references: Any, n: int, k: int | None, min_fixes: int
) -> tuple[list[str], np.ndarray]:
    """The reference regimes when fit_recalibration uses them (the references with at least
    min_fixes fitting fixes, sorted, then "*"; [] for the inputs' regimes) and each fix's
    reference name (empty when not used)."""
    if by not in ("auto", *BY):
        raise ValueError(f"by must be 'auto', 'inputs' or 'reference', got {by!r}")
    if by == "inputs" or k == 1 or (by == "auto" and references is None):
        return [], np.empty(0, dtype=object)
    if references is None:
        raise ValueError('by="reference" needs references (each fix\'s reference traversal)')
    names = _check_references(references, n)
    refs, counts = np.unique(names.astype(str), return_counts=True)
    own = [str(r) for r, c in zip(refs, counts, strict=True) if c >= min_fixes and r != "*"]
    if by == "auto" and len(own) < 2:
        return [], np.empty(0, dtype=object)
    return [*own, OTHER_REFERENCES], names


def _fit_one(
    lv_args: tuple[Any, ...], lv: np.ndarray, fl: list[float], typical: float,
    tau_c: tuple[float, float] | None,
) -> tuple[float, float]:  # fmt: skip
    """(floor, scale) of one regime: its own floor and scale, or its scale under the common
    floor tau_c[0] (floor_per_regime=False)."""
    levels_of = _Levels(*lv_args)
    if tau_c is None:
        return _fit_floor(levels_of, lv, fl, typical)
    return tau_c[0], _fit_scale(levels_of, lv, tau_c[0])[0]


def _check_fit_args(
    p: np.ndarray,
    errors: np.ndarray,
    dkpm: np.ndarray | None,
    mask: np.ndarray | None,
    regimes: int | None,
    levels: Sequence[float],
    min_fixes: int,
    floors: Sequence[float],
    samples: int,
    max_fixes: int,
    method: str,
) -> tuple[np.ndarray, np.ndarray, list[float], bool]:
    """Check fit_recalibration's arguments (p: the checked params); returns the errors and the
    levels as float arrays, the floors as floats, and whether the inputs were given."""
    e = np.asarray(errors, np.float64)
    if e.shape != (p.shape[0], 2):
        raise ValueError(f"errors must have shape ({p.shape[0]}, 2), got {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError("errors must be finite (drop fixes without an error)")
    lv = np.asarray(levels, np.float64)
    if lv.ndim != 1 or lv.size < 1 or np.any(lv <= 0) or np.any(lv >= 1):
        raise ValueError(f"levels must be values in (0, 1), got {list(levels)}")
    _check_fit_sizes(min_fixes, samples, max_fixes, method)
    if p.shape[0] < min_fixes:
        raise ValueError(f"params: need at least min_fixes = {min_fixes} fixes, got {p.shape[0]}")
    fl = [float(v) for v in floors]
    if not fl or any(not (math.isfinite(v) and v >= 0) for v in fl):
        raise ValueError(f"floors must be finite values >= 0, got {list(floors)}")
    have_inputs = dkpm is not None or mask is not None
    if have_inputs and (dkpm is None or mask is None):
        raise ValueError("give both dkpm and mask (or neither)")
    if regimes is not None and regimes < 1:
        raise ValueError(f"regimes must be >= 1, got {regimes}")
    return e, lv, fl, have_inputs


def _regime_rows(
    n: int,
    refs: list[str],
    names: np.ndarray,
    k: int,
    dkpm: np.ndarray | None,
    mask: np.ndarray | None,
    min_fixes: int,
    seed: int,
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """The fixes (rows into the n) of each regime and the Recalibration fields that say how the
    regimes are chosen: by reference (refs; the last, "*", fitted on a seeded subset of at most
    POOLED_MAX_FIXES of all fixes), k-means on the inputs (k > 1), or one regime of all."""
    fields: dict[str, Any] = {}
    rows: list[np.ndarray] = [np.arange(n)]
    if refs:
        rows = [np.flatnonzero(names == r) for r in refs[:-1]]
        rng = np.random.default_rng(seed)
        pooled = np.arange(n)
        if len(pooled) > POOLED_MAX_FIXES:
            pooled = np.sort(rng.choice(len(pooled), size=POOLED_MAX_FIXES, replace=False))
        rows.append(pooled)
        fields.update(by="reference", references=refs)
    elif k > 1:
        assert dkpm is not None and mask is not None
        _check_inputs(dkpm, mask, n)
        assign, regime_fields = _input_regimes(dkpm, mask, k, min_fixes)
        fields.update(regime_fields)
        if regime_fields:
            rows = [np.flatnonzero(assign == j) for j in range(len(regime_fields["centroids"]))]
    return rows, fields


def fit_recalibration(
    params: np.ndarray,
    errors: np.ndarray,
    dkpm: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    *,
    references: Any = None,
    by: str = "auto",
    regimes: int | None = None,
    levels: Sequence[float] = LEVELS,
    min_fixes: int = MIN_FIXES,
    floors: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0),
    floor_per_regime: bool = True,
    samples: int = 1000,
    seed: int = 0,
    max_fixes: int = 5000,
    method: str = "exact",
) -> Recalibration:
    """Fit a Recalibration on held-out fixes: predicted mixtures params (N, K, 4), their
    car-frame errors (N, 2); for regimes by reference each fix's reference traversal name
    (``references``, (N,) str), for regimes from the inputs their dkpm (N, Len, 7) and mask
    (N, Len). ``by``: ``"auto"`` (the references when at least two hold ``min_fixes`` fixes,
    else the inputs), ``"reference"`` or ``"inputs"``; ``regimes``: number of k-means regimes
    (default 3 with inputs, 1 without; 1 also means no reference regimes);
    ``floors``: candidate floors tau in units of the typical predicted sigma (the median of the
    dominant component's sqrt(sigma_x sigma_y)); ``floor_per_regime``: each regime fits its own
    floor with its scale (else one floor for all, fitted with one global scale);
    ``method``: the fit's HPD levels, ``"exact"`` (kse.hpd_level_batch's quadrature on every
    fix, the level the evaluation reports; the default) or ``"monte_carlo"`` (``samples`` draws
    per fix with ``seed``, on a seeded subset of at most ``max_fixes`` fixes per fit and regime;
    the only method before this release). The ``"*"`` regime of the reference regimes is fitted
    on a seeded subset of at most POOLED_MAX_FIXES of all fixes. Never fit on the data you
    evaluate on."""
    p = _check_params(params)
    e, lv, fl, have_inputs = _check_fit_args(
        p, errors, dkpm, mask, regimes, levels, min_fixes, floors, samples, max_fixes, method
    )
    refs, names = _choose_by(by, references, p.shape[0], regimes, min_fixes)
    k = regimes if regimes is not None else (3 if have_inputs else 1)
    if not refs and k > 1 and not have_inputs:
        raise ValueError("regimes > 1 need dkpm and mask (the regimes are chosen from them)")

    common: dict[str, Any] = {"levels": list(lv)}
    rows, fields = _regime_rows(p.shape[0], refs, names, k, dkpm, mask, min_fixes, seed)
    common.update(fields)
    # The floor (what no input shows: label noise, lane offsets) and the scale, per regime
    # (floor_per_regime; fitted on whole held-out drives, docs/kse-net.md) or one floor for all
    # fixes, fitted with one global scale, with a scale per regime under it.
    typical = _typical_sigma(p)
    sizes = (samples, seed, max_fixes, method)
    # (the global fit is only needed with one regime or one floor for all: it is most of the
    # cost of a fit, a full grid of floors over every fitting fix)
    tau_c = None
    if len(rows) == 1 or not floor_per_regime:
        tau_c = _fit_floor(_Levels(e, p, *sizes), lv, fl, typical)
    if len(rows) == 1:
        assert tau_c is not None
        return Recalibration(scale=[tau_c[1]], floor=[tau_c[0]], n_fit=[p.shape[0]],
                             method="coverage", **common)  # fmt: skip
    fits = [_fit_one((e[i], p[i], *sizes), lv, fl, typical, tau_c) for i in rows]
    counts = [len(i) for i in rows]
    if refs:
        counts[-1] = p.shape[0]  # "*": fitted on (a subset of) all fixes
    return Recalibration(scale=[c for _, c in fits], floor=[t for t, _ in fits], n_fit=counts,
                         method="coverage", **common)  # fmt: skip


def cross_validate(
    params: np.ndarray,
    errors: np.ndarray,
    folds: Any,
    conditions: Any,
    dkpm: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    *,
    references: Any = None,
    by: Sequence[str] = ("inputs", "reference"),
    levels: Sequence[float] = LEVELS,
    **fit_kw: Any,
) -> dict[str, dict[str, list[float]]]:
    """Which regimes suit a data set, on held-out data only: for every fold f of ``folds`` (N,)
    (e.g. the drive of each fix, so that a fold is whole drives), fit_recalibration with each
    choice of ``by`` on the other folds and read the exact HPD level of fold f's fixes. Returns
    {by: {condition: coverage (%) at each level}}, the held-out fixes of every fold pooled per
    ``conditions`` (N,) label (reporting only: nothing is fitted on it). Keyword arguments go to
    fit_recalibration (the same for every choice)."""
    p = _check_params(params)
    e = np.asarray(errors, np.float64)
    fold = np.asarray(folds)
    cond = np.asarray(conditions).astype(str)
    n = p.shape[0]
    if e.shape != (n, 2) or fold.shape != (n,) or cond.shape != (n,):
        raise ValueError(
            f"errors (N, 2), folds (N,) and conditions (N,) must match params' N = {n}"
        )
    keys = np.unique(fold)
    if keys.size < 2:
        raise ValueError(f"folds: need at least two folds, got {keys.size}")
    refs = None if references is None else _check_references(references, n)
    lv = np.asarray(levels, np.float64)
    out: dict[str, dict[str, list[float]]] = {}
    for choice in by:
        level = np.empty(n)
        for f in keys:
            fit, held = fold != f, fold == f
            sub = [None if a is None else a[fit] for a in (dkpm, mask, refs)]
            rc = fit_recalibration(
                p[fit],
                e[fit],
                sub[0],
                sub[1],
                references=sub[2],
                by=choice,
                levels=tuple(lv.tolist()),
                **fit_kw,
            )
            out_ = [None if a is None else a[held] for a in (dkpm, mask, refs)]
            q = rc.apply(p[held], out_[0], out_[1], out_[2])
            level[held] = np.asarray(_core.hpd_level_batch(q, e[held]))
        out[choice] = {
            c: [100.0 * float(np.mean(level[cond == c] <= v)) for v in lv]
            for c in dict.fromkeys(cond.tolist())
        }
    return out


def raw_params(model: Any, dkpm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, K, 4) float64 output of a KSE-Net (eager or scripted) with the weights renormalised
    in float64, as Predictor.predict(calibrated=False) gives it; run on the model's device."""
    import torch

    from kse.net.device import module_device

    x, m = _check_inputs(dkpm, mask, None)
    dev = module_device(model)
    with torch.no_grad():
        out = model(torch.from_numpy(np.ascontiguousarray(x)).to(dev), torch.from_numpy(m).to(dev))
    res: np.ndarray = out.cpu().numpy().astype(np.float64)
    res[..., 0] /= res[..., 0].sum(axis=-1, keepdims=True)
    return res


def fit_model_recalibration(
    model: Any, dkpm: np.ndarray, mask: np.ndarray, errors: np.ndarray, **kw: Any
) -> Recalibration:
    """fit_recalibration on a model's own predictions for held-out D_kpm (N, Len, 7), mask
    (N, Len) with known errors (N, 2); keyword arguments (``references``, ...) go to
    fit_recalibration."""
    return fit_recalibration(raw_params(model, dkpm, mask), errors, dkpm, mask, **kw)
