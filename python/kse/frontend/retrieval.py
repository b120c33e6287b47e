# SPDX-License-Identifier: Apache-2.0
"""Global retrieval: VLAD image descriptors and a cosine top-n index.

VLAD (Jégou et al. 2010) with intra-normalisation (Arandjelović & Zisserman, "All about VLAD",
2013): a codebook of K centres is learnt by k-means on (a sample of) the reference images' local
descriptors; an image's descriptor is, per centre, the sum of residuals of the local descriptors
assigned to it, each block L2-normalised, then the whole vector L2-normalised. An optional PCA
(fitted on the reference VLADs) reduces it to ``pca_dim`` and is followed by another L2
normalisation, so that cosine similarity is a dot product. The index searches exactly by cosine,
with numpy (chunked matrix products) or, where installed, faiss (``IndexFlatIP``).

Every product here is exact in float32 (kse.frontend.exact): the centres lie on the local
descriptors' grid 2^-9, the raw VLAD and the PCA mean on 2^-12, the PCA components on 2^-10 and
the global descriptors (unit rows) on 2^-11. Assignments, projections and similarities are then
the same bits for one image or a batch, at any BLAS thread count and on any machine.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from kse.frontend.exact import (
    COMPONENT_BITS,
    GLOBAL_BITS,
    LOCAL_BITS,
    RAW_BITS,
    max_sq_norm,
    on_grid,
    to_grid,
)

__all__ = [
    "VladConfig",
    "Vlad",
    "VladPcaWarning",
    "DescriptorDatabase",
    "GlobalIndex",
    "check_queries",
    "l2_normalize",
    "unit_grid",
    "faiss_available",
]


class VladPcaWarning(UserWarning):
    """The VLAD PCA got fewer dimensions than asked (or none): too few reference images."""


def check_queries(queries: Any, n: int, dim: int, size: int) -> tuple[np.ndarray, int]:
    """The (M, dim) queries of a search (one (dim,) query too), checked and L2-normalised as
    contiguous float32, and n (>= 1) capped at the database size; for every index backend."""
    q = np.asarray(queries, np.float32)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != dim:
        raise ValueError(f"queries must have shape (M, {dim}), got {q.shape}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not np.all(np.isfinite(q)):
        raise ValueError("queries must be finite")
    return np.ascontiguousarray(unit_grid(q)), min(int(n), size)


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(n, 1e-12)


_UNIT_TOL = 1e-2  # |norm^2 - 1| of a unit row after rounding to 2^-11 is ~3e-4 (sd)


def unit_grid(x: np.ndarray) -> np.ndarray:
    """Rows of x (..., D) L2-normalised and rounded to the grid 2^-GLOBAL_BITS, as float32: the
    global descriptors every index stores and searches. Rows already so (on the grid, squared
    norm within 1e-2 of 1) are kept as they are, so that the function is idempotent."""
    x = np.asarray(x, np.float32)
    flat = x.reshape(-1, x.shape[-1]) if x.ndim else x.reshape(1, 1)
    if on_grid(flat, GLOBAL_BITS):
        n2 = np.einsum("ij,ij->i", flat.astype(np.float64), flat.astype(np.float64))
        if np.all(np.abs(n2 - 1.0) <= _UNIT_TOL):
            return x
    return to_grid(l2_normalize(x), GLOBAL_BITS)


@dataclass
class VladConfig:
    """Settings of the VLAD encoder (defaults suit SIFT at ~2000 keypoints per image)."""

    n_clusters: int = 64
    pca_dim: int | None = 256  # None: no PCA
    max_train_descriptors: int = 100_000  # k-means sample
    max_pca_images: int = 2000  # PCA sample
    kmeans_iters: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_clusters < 1:
            raise ValueError(f"n_clusters must be >= 1, got {self.n_clusters}")
        if self.pca_dim is not None and self.pca_dim < 1:
            raise ValueError(f"pca_dim must be >= 1 or None, got {self.pca_dim}")


class Vlad:
    """A fitted VLAD encoder: centres (K, D) and an optional PCA (mean, components)."""

    def __init__(
        self,
        centers: np.ndarray,
        pca_mean: np.ndarray | None = None,
        pca_components: np.ndarray | None = None,
        config: VladConfig | None = None,
    ) -> None:
        # on their grids (kse.frontend.exact; values already there are unchanged)
        self.centers = np.ascontiguousarray(to_grid(centers, LOCAL_BITS))
        self.pca_mean = None if pca_mean is None else to_grid(pca_mean, RAW_BITS)
        self.pca_components = (
            None if pca_components is None else to_grid(pca_components, COMPONENT_BITS)
        )
        self.config = config or VladConfig(n_clusters=len(self.centers))

    @property
    def dim(self) -> int:
        if self.pca_components is not None:
            return int(self.pca_components.shape[0])
        return int(self.centers.size)

    @staticmethod
    def fit_codebook(descriptor_sets: Iterable[np.ndarray], config: VladConfig) -> np.ndarray:
        """k-means (scipy kmeans2, k-means++ start, seeded) on a sample of the descriptors."""
        from scipy.cluster.vq import kmeans2

        sets = [np.asarray(d, np.float32) for d in descriptor_sets if len(d)]
        if not sets:
            raise ValueError("VLAD codebook: the reference images have no local descriptors")
        allx = np.concatenate(sets)
        if len(allx) < config.n_clusters:
            raise ValueError(
                f"VLAD codebook: need at least n_clusters={config.n_clusters} descriptors, "
                f"the references have {len(allx)}"
            )
        rng = np.random.default_rng(config.seed)
        if len(allx) > config.max_train_descriptors:
            allx = allx[rng.choice(len(allx), config.max_train_descriptors, replace=False)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "one of the clusters is empty": harmless here
            centers, _ = kmeans2(
                allx.astype(np.float64),
                config.n_clusters,
                iter=config.kmeans_iters,
                minit="++",
                seed=config.seed,
            )
        return centers.astype(np.float32)

    def encode_raw(self, descriptors: np.ndarray) -> np.ndarray:
        """Intra-normalised, L2-normalised VLAD (K*D,) of one image's descriptors (N, D)."""
        x = np.asarray(descriptors, np.float32)
        k, d = self.centers.shape
        if x.ndim != 2 or (len(x) and x.shape[1] != d):
            raise ValueError(f"descriptors must have shape (N, {d}), got {x.shape}")
        if not on_grid(x, LOCAL_BITS) and max_sq_norm(x) <= 16.0:
            x = to_grid(x, LOCAL_BITS)  # unit rows: exact distances to the centres
        v = np.zeros((k, d), np.float32)
        if len(x):
            d2 = (
                (x * x).sum(1)[:, None]
                + (self.centers * self.centers).sum(1)[None, :]
                - 2.0 * x @ self.centers.T
            )
            a = np.argmin(d2, axis=1)
            np.add.at(v, a, x - self.centers[a])
        v = l2_normalize(v, axis=1)  # intra-normalisation; empty blocks stay 0
        return to_grid(l2_normalize(v.reshape(-1)), RAW_BITS)

    def project(self, raw: np.ndarray) -> np.ndarray:
        """Apply the PCA (if any) to raw VLADs (..., K*D) and L2-normalise."""
        if self.pca_components is None:
            return unit_grid(raw)
        assert self.pca_mean is not None
        x = to_grid(raw, RAW_BITS)  # exact: (x - mean) and its projection (module docstring)
        return unit_grid((x - self.pca_mean) @ self.pca_components.T)

    def encode(self, descriptors: np.ndarray) -> np.ndarray:
        return self.project(self.encode_raw(descriptors))

    @classmethod
    def fit(cls, descriptor_sets: list[np.ndarray], config: VladConfig | None = None) -> Vlad:
        """Codebook on the reference descriptors, then PCA on (a sample of) their VLADs."""
        config = config or VladConfig()
        vlad = cls(cls.fit_codebook(descriptor_sets, config), config=config)
        if config.pca_dim is not None and config.pca_dim < vlad.centers.size:
            rng = np.random.default_rng(config.seed + 1)
            idx = np.arange(len(descriptor_sets))
            if len(idx) > config.max_pca_images:
                idx = np.sort(rng.choice(idx, config.max_pca_images, replace=False))
            raw = np.stack([vlad.encode_raw(descriptor_sets[i]) for i in idx])
            vlad.fit_pca(raw)
        return vlad

    def fit_pca(self, raw: np.ndarray) -> None:
        """Fit the PCA of ``config.pca_dim`` on raw VLADs (m, K*D) of m reference images. The
        centred VLADs of m images span at most m - 1 dimensions, so the dimension is capped
        there with a VladPcaWarning ("pca_dim 256 reduced to 10: only 11 reference images");
        with fewer than 2 images, or all VLADs identical, there is no PCA (also a warning)."""
        want = self.config.pca_dim
        assert want is not None
        m = len(raw)
        if m < 2:
            warnings.warn(
                f"VLAD: pca_dim {want} not applied (no PCA): only {m} reference image, a PCA "
                "needs at least 2",
                VladPcaWarning,
                stacklevel=2,
            )
            return
        cap = min(want, m - 1)
        if cap < want:
            warnings.warn(
                f"VLAD: pca_dim {want} reduced to {cap}: only {m} reference images (the VLADs "
                f"of n images span at most n - 1 dimensions)",
                VladPcaWarning,
                stacklevel=2,
            )
        try:
            mean, comps = fit_pca(raw, cap)
        except ValueError:
            warnings.warn(
                f"VLAD: pca_dim {want} not applied (no PCA): the {m} reference VLADs are all "
                "identical",
                VladPcaWarning,
                stacklevel=2,
            )
            return
        if len(comps) < cap:
            warnings.warn(
                f"VLAD: pca_dim {want} reduced to {len(comps)}: the {m} reference VLADs span "
                f"only {len(comps)} dimensions",
                VladPcaWarning,
                stacklevel=2,
            )
        self.pca_mean = to_grid(mean, RAW_BITS)  # on their grids, as in __init__
        self.pca_components = to_grid(comps, COMPONENT_BITS)

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {"centers": self.centers}
        if self.pca_components is not None:
            assert self.pca_mean is not None
            out["pca_mean"] = self.pca_mean
            out["pca_components"] = self.pca_components
        return out

    @classmethod
    def from_arrays(cls, arrays: Any, config: dict[str, Any] | None = None) -> Vlad:
        return cls(
            arrays["centers"],
            arrays["pca_mean"] if "pca_mean" in arrays else None,
            arrays["pca_components"] if "pca_components" in arrays else None,
            VladConfig(**config) if config else None,
        )

    def config_json(self) -> dict[str, Any]:
        return asdict(self.config)


def fit_pca(x: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Principal axes of the rows of x (n, D), via the n x n Gram matrix (cheap for n << D).
    Returns (mean (D,), components (k, D)), k = min(dim, rank)."""
    x = np.asarray(x, np.float64)
    mean = x.mean(0)
    xc = x - mean
    g = xc @ xc.T
    w, u = np.linalg.eigh(g)
    order = np.argsort(w)[::-1]
    w, u = w[order], u[:, order]
    keep = w > max(w[0], 0.0) * 1e-10 if len(w) else np.zeros(0, bool)
    k = int(min(dim, keep.sum()))
    if k < 1:
        raise ValueError("PCA: the reference VLADs are all identical (rank 0)")
    comps = (xc.T @ u[:, :k]) / np.sqrt(w[:k])  # unit columns: right singular vectors
    return mean.astype(np.float32), comps.T.astype(np.float32)


def faiss_available() -> bool:
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True


class DescriptorDatabase:
    """The (N, D) unit-norm database rows that a global index searches: its size and width
    (shared by GlobalIndex and kse.frontend.ann.IvfIndex)."""

    db: np.ndarray

    def __len__(self) -> int:
        return int(self.db.shape[0])

    @property
    def dim(self) -> int:
        return int(self.db.shape[1])


class GlobalIndex(DescriptorDatabase):
    """Exact cosine top-n over N database descriptors (rows L2-normalised on entry).

    backend: ``"numpy"`` (chunked matrix products + argpartition), ``"faiss"`` (IndexFlatIP;
    needs faiss-cpu) or ``"auto"`` (faiss where installed, else numpy).
    """

    def __init__(self, descriptors: np.ndarray, backend: str = "auto") -> None:
        db = np.asarray(descriptors, np.float32)
        if db.ndim != 2 or db.shape[0] == 0:
            raise ValueError(f"descriptors must have shape (N >= 1, D), got {db.shape}")
        if not np.all(np.isfinite(db)):
            raise ValueError("descriptors must be finite")
        self.db = np.ascontiguousarray(unit_grid(db))
        if backend == "auto":
            backend = "faiss" if faiss_available() else "numpy"
        if backend not in ("numpy", "faiss"):
            raise ValueError(f"backend must be 'auto', 'numpy' or 'faiss', got {backend!r}")
        self.backend = backend
        self._faiss: Any = None
        if backend == "faiss":
            try:
                import faiss
            except ImportError:
                raise ImportError(
                    "backend 'faiss' needs the optional package faiss-cpu "
                    "(pip install faiss-cpu); use backend='numpy'"
                ) from None
            self._faiss = faiss.IndexFlatIP(self.db.shape[1])
            self._faiss.add(self.db)

    def search(self, queries: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-n by cosine for (M, D) queries: (indices (M, n) int64, similarities (M, n)),
        best first; n is capped at the database size. Ties go to the lower index."""
        q, n = check_queries(queries, n, self.dim, len(self))
        if self._faiss is not None:
            sims, idx = self._faiss.search(q, n)
            return idx.astype(np.int64), sims.astype(np.float32)
        out_i = np.empty((len(q), n), np.int64)
        out_s = np.empty((len(q), n), np.float32)
        step = max(1, int(2**26 // max(len(self), 1)))  # ~256 MB of similarities per chunk
        for a in range(0, len(q), step):
            s = q[a : a + step] @ self.db.T
            if n < s.shape[1]:
                part = np.argpartition(-s, n - 1, axis=1)[:, :n]
            else:
                part = np.broadcast_to(np.arange(s.shape[1]), s.shape).copy()
            ps = np.take_along_axis(s, part, axis=1)
            order = np.lexsort((part, -ps), axis=1)
            out_i[a : a + step] = np.take_along_axis(part, order, axis=1)
            out_s[a : a + step] = np.take_along_axis(ps, order, axis=1)
        return out_i, out_s
