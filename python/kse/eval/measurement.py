# SPDX-License-Identifier: Apache-2.0
"""Measurement-level evaluation of the paper (§IV-C, Fig. 3) and its two baselines.

* constant covariance: one car-frame 2x2 covariance for every fix, tuned on validation data
  (the maximum-likelihood covariance of a zero-mean Gaussian, i.e. the second moment of the
  validation errors);
* the n_kpm statistical model of [chen2023]: an isotropic error model sigma(n_kpm) built per
  traversal (condition) from training data by binning fixes by their number of keypoint matches
  (equal-count bins; per bin sigma^2 = mean(|e|^2)/2, the ML isotropic variance);
* GM condensed: the KSE-Net mixture condensed to one Gaussian (eq. 9), d^2 by eq. (17)
  (``kse.mahalanobis2_batch``; the mixture maths itself lives in kse._core);
* GM marginalised: the probability level P of the error under the mixture along the error
  direction (eq. 13), shown as F^-1_chi2_2(P) so that a calibrated model gives a chi2_2 density;
* GM 2-D HPD level (not in the paper): the exact mass of the mixture's highest-density region
  through the error (``kse.hpd_level_batch``), uniform for a calibrated model, likewise shown as
  F^-1_chi2_2 (``d2_hpd``).

Mixture arrays are (N, K, 4) rows (w, sigma_x, sigma_y, rho) in the car frame, as KSE-Net
outputs them; errors are (N, 2) car-frame e = r_gt - r_hat.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kse.eval.metrics import CREDIBILITY_LEVELS as LEVELS  # noqa: F401 (kse.eval.measurement.LEVELS)
from kse.eval.metrics import chi2_2_ppf as _chi2_2_ppf
from kse.eval.metrics import coverage


def params_from_covs(covs: np.ndarray) -> np.ndarray:
    """One-component (N, 1, 4) mixture rows from covariances (N, 2, 2) or one (2, 2)."""
    covs = np.asarray(covs, dtype=np.float64)
    if covs.ndim == 2:
        covs = covs[None]
    sx = np.sqrt(covs[:, 0, 0])
    sy = np.sqrt(covs[:, 1, 1])
    rho = covs[:, 0, 1] / (sx * sy)
    return np.stack([np.ones_like(sx), sx, sy, rho], axis=1)[:, None, :]


def params_isotropic(sigma: np.ndarray) -> np.ndarray:
    """(N, 1, 4) rows of isotropic Gaussians with standard deviations sigma (N,)."""
    sigma = np.asarray(sigma, dtype=np.float64)
    return np.stack([np.ones_like(sigma), sigma, sigma, np.zeros_like(sigma)], axis=1)[:, None]


def d2_gaussian(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Eq. (17): e^T R^-1 e for each row, covs (N, 2, 2) or one (2, 2)."""
    covs = np.broadcast_to(covs, (errors.shape[0], 2, 2))
    sol = np.linalg.solve(covs, errors[..., None])[..., 0]
    return np.einsum("ni,ni->n", errors, sol)


def d2_marginalised(errors: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Fig. 3 "GM marginalised": F^-1_chi2_2(P) with P the probability level of e under the
    mixture along its own direction (kse.probability_level_batch, eq. 13)."""
    from kse import _core

    p = np.asarray(
        _core.probability_level_batch(
            np.ascontiguousarray(params, np.float64), np.ascontiguousarray(errors, np.float64)
        )
    )
    return _chi2_2_ppf(np.clip(p, 0.0, 1.0 - 1e-16))


def mixture_logpdf(x: np.ndarray, w: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """log p of zero-mean mixtures at points x (N, M, 2); w (N, K), covs (N, K, 2, 2)."""
    det = covs[..., 0, 0] * covs[..., 1, 1] - covs[..., 0, 1] ** 2  # (N, K)
    a, b, c = covs[..., 1, 1] / det, -covs[..., 0, 1] / det, covs[..., 0, 0] / det  # inverse
    x0, x1 = x[..., 0][:, :, None], x[..., 1][:, :, None]  # (N, M, 1)
    q = a[:, None] * x0 * x0 + 2 * b[:, None] * x0 * x1 + c[:, None] * x1 * x1  # (N, M, K)
    logc = np.log(np.maximum(w, 1e-300)) - np.log(2 * np.pi) - 0.5 * np.log(det)  # (N, K)
    t = logc[:, None, :] - 0.5 * q
    m = t.max(axis=-1, keepdims=True)
    return (m + np.log(np.exp(t - m).sum(axis=-1, keepdims=True)))[..., 0]


def hpd_level(
    errors: np.ndarray,
    params: np.ndarray,
    samples: int = 4000,
    seed: int = 0,
    chunk: int = 256,
    method: str = "exact",
) -> np.ndarray:
    """2-D probability level of each error: the mass of the highest-density region of its
    mixture whose boundary passes through e, P[p(X) >= p(e)].

    ``method="exact"`` (default): ``kse.hpd_level_batch``, a deterministic quadrature (absolute
    error ~1e-6, see docs/gmm.md); ``samples``, ``seed`` and ``chunk`` are then ignored.
    ``method="monte_carlo"``: the estimate from ``samples`` draws per fix (standard error
    <= 0.5 / sqrt(samples)), reproducible for a given ``seed``, in chunks of ``chunk`` fixes.

    Unlike the 1-D marginalised level of the paper, this level is uniform on [0, 1] when the
    errors follow the predicted mixtures, so F^-1_chi2_2 of it is chi2_2-distributed for a
    calibrated model (for one Gaussian it equals the chi2_2 cdf of the Mahalanobis distance).
    """
    errors = np.asarray(errors, np.float64)
    params = np.asarray(params, np.float64)
    if (
        errors.ndim != 2
        or errors.shape[1] != 2
        or params.ndim != 3
        or params.shape[2] != 4
        or params.shape[0] != errors.shape[0]
    ):
        raise ValueError(
            f"errors must be (N, 2) and params (N, K, 4), got {errors.shape} and {params.shape}"
        )
    from kse import _core

    if method == "exact":
        return np.asarray(
            _core.hpd_level_batch(np.ascontiguousarray(params), np.ascontiguousarray(errors))
        )
    if method != "monte_carlo":
        raise ValueError(f"method must be 'exact' or 'monte_carlo', got {method!r}")
    if samples < 10:
        raise ValueError(f"samples must be >= 10, got {samples}")
    rng = np.random.default_rng(seed)
    out = np.empty(errors.shape[0])
    for lo in range(0, errors.shape[0], chunk):
        pr, e = params[lo : lo + chunk], errors[lo : lo + chunk]
        n = pr.shape[0]
        w = pr[..., 0] / pr[..., 0].sum(axis=1, keepdims=True)
        covs = np.asarray(_core.covs_from_params_batch(pr))  # eq. (4), (n, K, 2, 2)
        sx, sy, rho = pr[..., 1], pr[..., 2], pr[..., 3]
        comp = (rng.random((n, samples, 1)) > np.cumsum(w, axis=1)[:, None, :]).sum(-1)
        comp = np.minimum(comp, pr.shape[1] - 1)  # (n, M) component of each draw
        z = rng.standard_normal((n, samples, 2))
        take = np.take_along_axis
        sxc, syc, rc = (take(v, comp, axis=1) for v in (sx, sy, rho))
        x = np.stack(
            [sxc * z[..., 0], syc * (rc * z[..., 0] + np.sqrt(1 - rc * rc) * z[..., 1])], axis=-1
        )
        lp_x = mixture_logpdf(x, w, covs)
        lp_e = mixture_logpdf(e[:, None, :], w, covs)
        out[lo : lo + chunk] = np.mean(lp_x >= lp_e, axis=1)
    return out


def d2_hpd(
    errors: np.ndarray,
    params: np.ndarray,
    samples: int = 4000,
    seed: int = 0,
    method: str = "exact",
) -> np.ndarray:
    """F^-1_chi2_2 of hpd_level: chi2_2-distributed for a calibrated mixture model. Levels are
    clipped below 1 first: to 1 - 1e-16 for the exact level (d^2 at most ~73.4: a level that
    rounds to 1 in double precision), to 1 - 0.5 / samples for the Monte Carlo estimate."""
    p = hpd_level(errors, params, samples, seed, method=method)
    top = 1.0 - 1e-16 if method == "exact" else 1.0 - 0.5 / samples
    return _chi2_2_ppf(np.clip(p, 0.0, top))


def constant_covariance(errors_val: np.ndarray, level: float = 0.683) -> np.ndarray:
    """Constant car-frame covariance tuned on validation errors (N, 2) -> (2, 2).

    Shape: the sample second moment of the errors. Scale: chosen so that exactly ``level`` of
    the validation errors fall inside the level region (a robust, quantile-matched fit: the ML
    covariance of heavy-tailed errors is dominated by the few outliers and would cover every
    region almost fully). This is the usual practice of tuning one covariance to the bulk."""
    e = errors_val[np.all(np.isfinite(errors_val), axis=1)]
    if e.shape[0] < 3:
        raise ValueError("errors_val: need at least 3 finite validation errors")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    shape = e.T @ e / e.shape[0] + 1e-12 * np.eye(2)
    d2 = d2_gaussian(e, shape)
    scale = float(np.quantile(d2, level)) / float(_chi2_2_ppf(level))
    return shape * max(scale, 1e-12)


@dataclass
class NkpmModel:
    """Isotropic error model sigma(n_kpm) of [chen2023], fitted on one traversal's training
    fixes: equal-count bins of n_kpm, per-bin ML variance mean(|e|^2)/2."""

    edges: np.ndarray  # (B+1,) bin edges in n_kpm
    sigmas: np.ndarray  # (B,) per-bin standard deviation, metres

    @classmethod
    def fit(cls, n_kpm: np.ndarray, errors: np.ndarray, bins: int = 10) -> NkpmModel:
        ok = np.all(np.isfinite(errors), axis=1)
        n, e = np.asarray(n_kpm, np.float64)[ok], errors[ok]
        if n.size < bins * 3:
            raise ValueError(f"n_kpm: need at least {bins * 3} finite fixes to fit {bins} bins")
        edges = np.unique(np.quantile(n, np.linspace(0, 1, bins + 1)))
        if edges.size < 2:
            edges = np.array([n.min(), n.min() + 1.0])
        idx = np.clip(np.searchsorted(edges, n, side="right") - 1, 0, edges.size - 2)
        sig = np.empty(edges.size - 1)
        overall = np.sqrt(np.mean(np.sum(e * e, axis=1)) / 2.0)
        for b in range(edges.size - 1):
            sel = idx == b
            sig[b] = np.sqrt(np.mean(np.sum(e[sel] ** 2, axis=1)) / 2.0) if sel.any() else overall
        return cls(edges=edges, sigmas=np.maximum(sig, 1e-3))

    def sigma(self, n_kpm: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.edges, np.asarray(n_kpm, np.float64), side="right") - 1
        return self.sigmas[np.clip(idx, 0, self.sigmas.size - 1)]

    def params(self, n_kpm: np.ndarray) -> np.ndarray:
        """(N, 1, 4) isotropic mixture rows for the filters."""
        return params_isotropic(self.sigma(n_kpm))


@dataclass
class CalibrationPanel:
    """One panel of Fig. 3: d^2 values of one uncertainty model on one condition."""

    model: str
    condition: str
    d2: np.ndarray

    @property
    def coverage(self) -> np.ndarray:
        return coverage(self.d2)


def plot_calibration(
    panels: list[CalibrationPanel], path: str | Path, bins: int = 60, d2_max: float = 16.0
) -> None:
    """Fig. 3: rows = models, columns = conditions; density histogram of d^2 against the
    chi2_2 density, observed 68.3/95.4/99.7 % coverage printed on each panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kse.io.atomic import atomic_write

    models = list(dict.fromkeys(p.model for p in panels))
    conds = list(dict.fromkeys(p.condition for p in panels))
    fig, axes = plt.subplots(
        len(models),
        len(conds),
        figsize=(4.2 * len(conds), 2.8 * len(models)),
        squeeze=False,
        sharex=True,
    )
    x = np.linspace(0, d2_max, 400)
    for p in panels:
        ax = axes[models.index(p.model), conds.index(p.condition)]
        d2 = p.d2[np.isfinite(p.d2)]
        ax.hist(
            np.clip(d2, 0, d2_max),
            bins=bins,
            range=(0, d2_max),
            density=True,
            color="tab:blue",
            alpha=0.7,
        )
        ax.plot(x, 0.5 * np.exp(-x / 2), "r--", lw=1.2, label=r"$\chi^2_2$")
        cov = p.coverage * 100
        tail = np.mean(d2 > d2_max) * 100
        ax.text(
            0.97,
            0.95,
            f"68.3/95.4/99.7%:\n{cov[0]:.1f}/{cov[1]:.1f}/{cov[2]:.1f}\n>{d2_max:g}: {tail:.1f}%",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=8,
            bbox={"fc": "white", "alpha": 0.8, "lw": 0},
        )
        ax.set_ylim(0, 0.6)
        if conds.index(p.condition) == 0:
            ax.set_ylabel(p.model)
        if models.index(p.model) == 0:
            ax.set_title(p.condition)
        if models.index(p.model) == len(models) - 1:
            ax.set_xlabel(r"$d^2(\hat r)$")
    fig.tight_layout()
    with atomic_write(path, "path") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
