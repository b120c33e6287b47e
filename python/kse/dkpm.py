# SPDX-License-Identifier: Apache-2.0
"""D_kpm (eq. 2): the keypoint-match matrix KSE-Net reads, built by the C++ core.

Rows ``[xq, yq, xr, yr, ms, class_q, class_r]`` (float32) sorted by score descending (stable),
cropped or zero-padded to ``Len`` rows. Pixel coordinates are normalised as ``x / (W - 1)`` and
``y / (H - 1)`` with each image's own size (so they lie in [0, 1]); classes stay trainIds
(0..18, 255 unknown). This module does not import torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from kse import _core
from kse._core import DKPM_COLUMNS, LookupOptions, cityscapes_classes

if TYPE_CHECKING:
    from kse.io.dataset import Traversal

DEFAULT_LEN: int = _core.DEFAULT_DKPM_LEN

__all__ = [
    "DEFAULT_LEN",
    "DKPM_COLUMNS",
    "LookupOptions",
    "build_dkpm",
    "build_dkpm_batch",
    "cityscapes_classes",
    "dkpm_for_traversal",
    "lookup_classes",
]


def _classes(a: object, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if arr.size == 0:
        return arr.astype(np.uint8)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integer trainIds, got dtype {arr.dtype}")
    bad = ~(((arr >= 0) & (arr <= 18)) | (arr == 255))
    if np.any(bad):
        raise ValueError(f"{name} must be trainIds 0..18 or 255, got {arr[bad].flat[0]}")
    return arr.astype(np.uint8)


def _labels(a: object, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype != np.uint8 or arr.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) uint8 trainId map, got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr)


_INT32_MAX = 2**31 - 1


def _int_array(a: object, name: str, lo: int, hi: int) -> np.ndarray:
    """An integer array with every value in [lo, hi], as int64; floats, bools, complex numbers
    and values that would wrap around in a narrower type are a ValueError naming ``name``."""
    arr = np.asarray(a)
    if arr.size == 0:
        return arr.astype(np.int64)
    if arr.dtype == object:  # Python ints beyond int64
        try:
            arr = np.asarray(a, dtype=np.int64)
        except (OverflowError, TypeError, ValueError):
            raise ValueError(f"{name}: must hold integers in [{lo}, {hi}], got {a!r}") from None
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: must hold integers, got dtype {arr.dtype}")
    if arr.min() < lo or arr.max() > hi:
        bad = arr[(arr < lo) | (arr > hi)].flat[0]
        raise ValueError(f"{name}: must hold integers in [{lo}, {hi}], got {bad}")
    return np.ascontiguousarray(arr.astype(np.int64, copy=False))


def _real_array(a: object, name: str) -> np.ndarray:
    """A float32 array of real, finite-in-float32 numbers (complex or out-of-range: ValueError)."""
    arr = np.asarray(a)
    if arr.dtype == np.float32:  # no copy and no pass: NaN and inf are the C++ checks'
        return np.ascontiguousarray(arr)
    if np.iscomplexobj(arr) or arr.dtype == object or arr.dtype.kind in "SUV":
        raise ValueError(f"{name}: must hold real numbers, got dtype {arr.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(np.float32)
        overflow = np.isinf(out) & np.isfinite(arr)  # NaN / inf themselves: the C++ checks
    if overflow.any():
        bad = arr[overflow].flat[0]
        raise ValueError(f"{name}: must fit in float32 (|x| <= 3.4e38), got {bad}")
    return out


def _size(s: Sequence[int] | np.ndarray, name: str) -> tuple[int, int]:
    t = tuple(int(v) for v in _int_array(s, name, 1, _INT32_MAX).reshape(-1))
    if len(t) != 2:
        raise ValueError(f"{name}: must be (W, H), got {s!r}")
    return t[0], t[1]


def _len(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= int(n) <= 1 << 20:
        raise ValueError(f"len: must be an integer in [1, {1 << 20}], got {n!r}")
    return int(n)


def lookup_classes(
    labels: np.ndarray,
    keypoints: np.ndarray,
    image_size: Sequence[int],
    lookup: LookupOptions | None = None,
) -> np.ndarray:
    """Class (uint8 trainId, 255 unknown) of each keypoint (n, 2), given in pixels of an image of
    size (W, H), in the (H', W') uint8 label map (which may have another resolution): the pixel
    nearest to (x (W'-1)/(W-1), y (H'-1)/(H-1)), or a majority vote (``LookupOptions``)."""
    kp = _real_array(keypoints, "keypoints").reshape(-1, 2)
    opts = lookup if lookup is not None else LookupOptions()
    size = _size(image_size, "image_size")
    return _core.lookup_classes(_labels(labels, "labels"), kp, size, opts)


def build_dkpm(
    kp_q: np.ndarray,
    kp_r: np.ndarray,
    scores: np.ndarray,
    image_size_q: Sequence[int],
    image_size_r: Sequence[int],
    *,
    class_q: np.ndarray | None = None,
    class_r: np.ndarray | None = None,
    labels_q: np.ndarray | None = None,
    labels_r: np.ndarray | None = None,
    len: int = DEFAULT_LEN,  # noqa: A002 - the paper's name
    lookup: LookupOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """D_kpm of one image pair: ``(rows (len, 7) float32, mask (len,) bool, n_kpm)``.

    Give either both class arrays (n,) or both label maps (H, W) uint8 (nearest pixel, or a
    majority vote with ``lookup=LookupOptions(window=3)``); the maps may have another resolution
    than the images. ``n_kpm`` is the number of matches before cropping. ValueError on bad input.
    """
    sq, sr = _size(image_size_q, "image_size_q"), _size(image_size_r, "image_size_r")
    kq = _real_array(kp_q, "kp_q")
    kr = _real_array(kp_r, "kp_r")
    kq = kq.reshape(-1, 2) if kq.size == 0 else kq
    kr = kr.reshape(-1, 2) if kr.size == 0 else kr
    s = _real_array(scores, "scores").reshape(-1)
    len = _len(len)  # noqa: A001
    has_classes = class_q is not None or class_r is not None
    has_labels = labels_q is not None or labels_r is not None
    if has_classes == has_labels:
        raise ValueError("give either class_q and class_r, or labels_q and labels_r")
    if has_classes:
        if class_q is None or class_r is None:
            raise ValueError("class_q and class_r must both be given")
        cq = _classes(class_q, "class_q").reshape(-1)
        cr = _classes(class_r, "class_r").reshape(-1)
        return _core._build_dkpm_classes(kq, kr, s, sq, sr, cq, cr, len)  # type: ignore[no-any-return]
    if labels_q is None or labels_r is None:
        raise ValueError("labels_q and labels_r must both be given")
    lq, lr = _labels(labels_q, "labels_q"), _labels(labels_r, "labels_r")
    opts = lookup if lookup is not None else LookupOptions()
    return _core._build_dkpm_labels(kq, kr, s, sq, sr, lq, lr, len, opts)  # type: ignore[no-any-return]


def build_dkpm_batch(
    match_offsets: np.ndarray,
    kp_q: np.ndarray,
    kp_r: np.ndarray,
    scores: np.ndarray,
    class_q: np.ndarray,
    class_r: np.ndarray,
    image_size_q: Sequence[int] | np.ndarray,
    image_size_r: Sequence[int] | np.ndarray,
    len: int = DEFAULT_LEN,  # noqa: A002
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """D_kpm of B pairs in the CSR layout of kse.io.dataset (pair b owns rows
    ``[match_offsets[b], match_offsets[b+1])``), in one call with the GIL released.

    Image sizes are ``(W, H)`` for all pairs or ``(B, 2)`` per pair. Returns
    ``(rows (B, len, 7) float32, mask (B, len) bool, n_kpm (B,) int64)``.
    """
    o = _int_array(match_offsets, "match_offsets", 0, np.iinfo(np.int64).max).reshape(-1)
    kq = _real_array(kp_q, "kp_q").reshape(-1, 2)
    kr = _real_array(kp_r, "kp_r").reshape(-1, 2)
    s = _real_array(scores, "scores").reshape(-1)
    cq = _classes(class_q, "class_q").reshape(-1)
    cr = _classes(class_r, "class_r").reshape(-1)
    sq = _int_array(image_size_q, "image_size_q", 1, _INT32_MAX).astype(np.int32)
    sr = _int_array(image_size_r, "image_size_r", 1, _INT32_MAX).astype(np.int32)
    n = _len(len)
    return _core._build_dkpm_batch(o, kq, kr, s, cq, cr, sq, sr, n)  # type: ignore[no-any-return]


def dkpm_for_traversal(
    tr: Traversal,
    len: int = DEFAULT_LEN,  # noqa: A002
    reference_sizes: Sequence[Sequence[int] | np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """D_kpm of every frame of a query traversal (one C++ call), each frame's keypoints divided
    by its own image's size (``tr.frame_sizes()``). ``reference_sizes[j]`` is the image size of
    reference traversal j (Dataset.references() order): one (W, H), or (N_j, 2) per frame
    (``Traversal.frame_sizes()``) when its images differ; default: the query frame's."""
    if tr.match_offsets is None:
        raise ValueError(f"traversal {tr.name!r}: not a query traversal (no matches)")
    size_q = tr.frame_sizes()
    size_r = _reference_frame_sizes(tr, size_q, reference_sizes)
    assert tr.kp_q is not None and tr.kp_r is not None and tr.scores is not None
    assert tr.class_q is not None and tr.class_r is not None
    return build_dkpm_batch(
        tr.match_offsets,
        tr.kp_q,
        tr.kp_r,
        tr.scores,
        tr.class_q,
        tr.class_r,
        np.ascontiguousarray(size_q),
        np.ascontiguousarray(size_r),
        len,
    )


def _reference_frame_sizes(
    tr: Traversal,
    size_q: np.ndarray,
    reference_sizes: Sequence[Sequence[int] | np.ndarray] | None,
) -> np.ndarray:
    """(N, 2) image size of the reference image each query frame was matched with."""
    if reference_sizes is None:
        return size_q
    assert tr.ref_traversal is not None and tr.ref_index is not None
    ref = np.asarray(tr.ref_traversal, np.int64)
    idx = np.asarray(tr.ref_index, np.int64)
    if np.any(ref >= len(reference_sizes)):
        raise ValueError(
            f"traversal {tr.name!r}: ref_traversal {int(ref.max())} but reference_sizes has "
            f"{len(reference_sizes)} entries"
        )
    out = size_q.copy()
    for j, entry in enumerate(reference_sizes):
        e = np.asarray(entry, np.int32)
        sel = ref == j
        if e.shape == (2,):
            out[sel] = e
            continue
        e = e.reshape(-1, 2)
        if np.any(idx[sel] >= len(e)) or np.any(idx[sel] < 0):
            raise ValueError(
                f"traversal {tr.name!r}: ref_index past the {len(e)} frames of reference_sizes[{j}]"
            )
        out[sel] = e[idx[sel]]
    return out
