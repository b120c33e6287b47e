# SPDX-License-Identifier: Apache-2.0
"""Fitting 2-D Gaussian mixtures to point samples, and writing a fitted mixture as kse's
zero-mean noise rows around a fix (numpy only).

``fit_gmm`` is a batched, deterministic EM [dempster1977]: N independent sample sets (N, S, 2)
at once, each fitted with K full-covariance components; k-means++ seeding [arthur2007] from a
seeded numpy Generator, a
fixed iteration budget with a tolerance on the mean log-likelihood, and a floor on every
component's covariance eigenvalues (``floor_sigma`` squared: no component sharper than the
floor, and a set of identical samples gives floor-sized components instead of a singular fit).

``params_about`` expresses a fitted mixture as the mixture rows the filters take (docs/design.md:
(w, sigma_x, sigma_y, rho), car frame, every component zero-mean around the fix): component k
becomes the zero-mean Gaussian with covariance ``Sigma_k + d_k d_k^T``, d_k = mu_k - fix, i.e.
its second moment about the fix (exact for the component the fix is the mean of), rotated into
the car frame of ``heading``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FittedGmm", "fit_gmm", "params_about"]

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass
class FittedGmm:
    """N fitted mixtures: weights (N, K) summing to one, means (N, K, 2), covs (N, K, 2, 2)
    (inertial frame, the samples' frame), the responsibilities (N, S, K) of the last E step and
    the mean log-likelihood per sample set (N,)."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    resp: np.ndarray
    loglik: np.ndarray


def _floor(covs: np.ndarray, floor_var: float) -> np.ndarray:
    """Symmetrise and raise every eigenvalue below floor_var to it."""
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    lam, vec = np.linalg.eigh(covs)
    lam = np.maximum(lam, floor_var)
    return np.einsum("...ij,...j,...kj->...ik", vec, lam, vec)


def _log_gauss(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """log N(x_s | mu_k, Sigma_k): x (N, S, 2), means (N, K, 2), covs (N, K, 2, 2) -> (N, S, K)."""
    a, b, c = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]  # (N, K)
    det = a * c - b * b
    d = x[:, :, None, :] - means[:, None, :, :]  # (N, S, K, 2)
    dx, dy = d[..., 0], d[..., 1]
    m2 = (c[:, None] * dx * dx - 2.0 * b[:, None] * dx * dy + a[:, None] * dy * dy) / det[:, None]
    return -0.5 * (m2 + np.log(det)[:, None]) - _LOG_2PI


def _kmeanspp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeds (N, K, 2) of every sample set, drawn with rng (deterministic)."""
    n, s, _ = x.shape
    rows = np.arange(n)
    first = rng.integers(0, s, n)
    centres = [x[rows, first]]
    d2 = np.sum((x - centres[0][:, None]) ** 2, axis=2)  # (N, S)
    for _ in range(1, k):
        total = d2.sum(axis=1)
        u = rng.random(n) * total
        pick = np.argmax(np.cumsum(d2, axis=1) > u[:, None], axis=1)
        # identical samples (total 0): any sample is as good as another
        pick = np.where(total > 0, pick, rng.integers(0, s, n))
        centres.append(x[rows, pick])
        d2 = np.minimum(d2, np.sum((x - centres[-1][:, None]) ** 2, axis=2))
    return np.stack(centres, axis=1)


def _check_fit_args(samples: np.ndarray, k: int, floor_sigma: float, iters: int) -> None:
    if samples.ndim != 3 or samples.shape[2] != 2:
        raise ValueError(f"samples: must have shape (N, S, 2), got {samples.shape}")
    if samples.shape[0] < 1:
        raise ValueError("samples: must hold at least one sample set, got N = 0")
    if not np.all(np.isfinite(samples)):
        raise ValueError("samples: must be finite")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k: must be a positive integer, got {k!r}")
    if samples.shape[1] < k:
        raise ValueError(f"samples: need at least k = {k} samples per set, got {samples.shape[1]}")
    if not (np.isfinite(floor_sigma) and floor_sigma > 0):
        raise ValueError(f"floor_sigma: must be a positive number of metres, got {floor_sigma!r}")
    if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)) or iters < 1:
        raise ValueError(f"iters: must be a positive integer, got {iters!r}")


def fit_gmm(
    samples: np.ndarray,
    k: int = 3,
    floor_sigma: float = 1.0,
    iters: int = 100,
    tol: float = 1e-6,
    seed: int = 0,
) -> FittedGmm:
    """Fit a K-component full-covariance Gaussian mixture to each of N sample sets (N, S, 2) by
    EM (see the module doc). Deterministic for a given seed; ValueError naming the argument for
    bad input."""
    x = np.asarray(samples, np.float64)
    _check_fit_args(x, k, floor_sigma, iters)
    n, s, _ = x.shape
    floor_var = float(floor_sigma) ** 2
    rng = np.random.default_rng(seed)
    means = _kmeanspp(x, k, rng)
    # first E step: hard assignment to the nearest seed (ties to the lower index)
    lab = np.argmin(np.sum((x[:, :, None] - means[:, None]) ** 2, axis=3), axis=2)
    resp = np.eye(k)[lab]  # (N, S, K)
    weights = np.full((n, k), 1.0 / k)
    covs = np.broadcast_to(np.eye(2) * floor_var, (n, k, 2, 2)).copy()
    prev = np.full(n, -np.inf)
    loglik = prev
    for _ in range(int(iters)):
        # M step
        nk = resp.sum(axis=1)  # (N, K)
        alive = nk > 1e-9
        safe = np.where(alive, nk, 1.0)
        new_means = np.einsum("nsk,nsi->nki", resp, x) / safe[..., None]
        means = np.where(alive[..., None], new_means, means)
        d = x[:, :, None, :] - means[:, None, :, :]
        new_covs = np.einsum("nsk,nski,nskj->nkij", resp, d, d) / safe[..., None, None]
        covs = _floor(np.where(alive[..., None, None], new_covs, covs), floor_var)
        weights = np.maximum(nk / s, 1e-12)
        weights /= weights.sum(axis=1, keepdims=True)
        # E step
        logp = np.log(weights)[:, None, :] + _log_gauss(x, means, covs)
        top = logp.max(axis=2, keepdims=True)
        lse = top[..., 0] + np.log(np.exp(logp - top).sum(axis=2))
        resp = np.exp(logp - lse[..., None])
        loglik = lse.mean(axis=1)
        if np.all(np.abs(loglik - prev) <= tol * np.maximum(1.0, np.abs(loglik))):
            break
        prev = loglik
    return FittedGmm(weights, means, covs, resp, loglik)


def params_about(
    weights: np.ndarray,
    means: np.ndarray,
    covs: np.ndarray,
    fix: np.ndarray,
    heading: np.ndarray,
) -> np.ndarray:
    """(N, K, 4) mixture rows (w, sigma_x, sigma_y, rho) in the car frame of ``heading`` (N,)
    of N inertial mixtures re-expressed as zero-mean components about ``fix`` (N, 2): component
    k gets covariance Sigma_k + (mu_k - fix)(mu_k - fix)^T (see the module doc)."""
    w = np.asarray(weights, np.float64)
    mu = np.asarray(means, np.float64)
    cv = np.asarray(covs, np.float64)
    fix = np.asarray(fix, np.float64)
    th = np.asarray(heading, np.float64)
    n, k = w.shape if w.ndim == 2 else (-1, -1)
    if w.ndim != 2 or mu.shape != (n, k, 2) or cv.shape != (n, k, 2, 2):
        raise ValueError(
            f"weights, means, covs: must have shapes (N, K), (N, K, 2), (N, K, 2, 2), got "
            f"{w.shape}, {mu.shape}, {cv.shape}"
        )
    if fix.shape != (n, 2):
        raise ValueError(f"fix: must have shape ({n}, 2), got {fix.shape}")
    if th.shape != (n,):
        raise ValueError(f"heading: must have shape ({n},), got {th.shape}")
    d = mu - fix[:, None, :]
    c_in = cv + d[..., :, None] * d[..., None, :]
    s, c = np.sin(th), np.cos(th)
    m = np.stack([np.stack([s, c], -1), np.stack([-c, s], -1)], -2)  # (N, 2, 2): inertial = M car
    r = np.einsum("nji,nkjl,nlm->nkim", m, c_in, m)  # M^T C M
    sx, sy = np.sqrt(r[..., 0, 0]), np.sqrt(r[..., 1, 1])
    rho = np.clip(r[..., 0, 1] / (sx * sy), -1.0 + 1e-9, 1.0 - 1e-9)
    return np.stack([w / w.sum(axis=1, keepdims=True), sx, sy, rho], axis=-1)
