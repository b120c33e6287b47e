# SPDX-License-Identifier: Apache-2.0
"""Inner products that float32 computes exactly, so that no BLAS setting can change them.

Why: a float32 matrix product is a sum of rounded partial sums, and its order depends on the
BLAS library's blocking, on its thread count, on the CPU's SIMD width and on whether FMA is
used. The same descriptors then give distances that differ in the last bits from one machine,
thread count or batch to the next, and a near tie in a ratio test or an argmin can flip.

The rule (a fact of binary floating point, e.g. Higham, *Accuracy and Stability of Numerical
Algorithms*, 2nd ed., sec. 2.1): float32 holds every integer multiple of 2^-2b up to 2^24 such
units exactly. If every operand is an integer multiple of 2^-b (it lies *on the grid* 2^-b),
every product a_k b_k is a multiple of 2^-2b, and so is every partial sum, in any order. If the
sum of the absolute products stays at most 2^24 units, no partial sum is ever rounded: the
product is exact, whatever the BLAS does. By Cauchy-Schwarz, sum_k |a_k b_k| <= |a| |b|, so
bounds on the rows' L2 norms bound every partial sum. With FMA the same holds (the exact result
is representable, so its one rounding is none).

kse puts what it multiplies on such grids (docs/design.md, "Determinism"):

- local descriptors (unit rows, RootSIFT): ``LOCAL_BITS`` = 9. The squared distance
  |a|^2 + |b|^2 - 2 a.b has every term and partial sum within 2 (|a|^2 + |b|^2) <= 2^24
  units (2^-18) for rows of norm up to 4 (:func:`sq_dists_exact`);
- VLAD centres on the same grid (the assignment's distances are then exact), the raw VLAD and
  the PCA mean on ``RAW_BITS`` = 12 and the PCA components on ``COMPONENT_BITS`` = 10: the
  projection's sums stay within |raw - mean| |component| 2^22 <= 2^23 units;
- global descriptors (unit rows) on ``GLOBAL_BITS`` = 11: similarities within 2^22 units.

Rounding to the grid moves each value by at most half a step (2^-10 for local descriptors): a
fixed, documented quantisation that is the same on every machine, in place of a rounding error
that is not.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "LOCAL_BITS",
    "GLOBAL_BITS",
    "RAW_BITS",
    "COMPONENT_BITS",
    "to_grid",
    "on_grid",
    "max_sq_norm",
    "dists_exact_ok",
    "dots_exact_ok",
]

LOCAL_BITS = 9
GLOBAL_BITS = 11
RAW_BITS = 12
COMPONENT_BITS = 10
_UNITS = float(2**24)  # float32 holds every integer up to 2^24 exactly


def to_grid(x: np.ndarray, bits: int) -> np.ndarray:
    """x rounded to the nearest multiple of 2^-bits (ties to even), as float32. Scaling by a
    power of two and rounding to an integer are exact operations, so the result is the same on
    every machine; values already on the grid are unchanged."""
    s = np.float32(2.0**bits)
    y = np.asarray(x, np.float32) * s
    return np.rint(y, out=y) * np.float32(1.0 / s)


def on_grid(x: np.ndarray, bits: int) -> bool:
    """Whether every value of x is a finite integer multiple of 2^-bits."""
    y = np.asarray(x, np.float32) * np.float32(2.0**bits)
    return bool(np.array_equal(y, np.rint(y)) and np.isfinite(y).all())  # NaN != NaN


def max_sq_norm(x: np.ndarray) -> float:
    """The largest squared L2 norm of x's rows (0 for no rows), in float64."""
    x = np.asarray(x)
    if x.size == 0:
        return 0.0
    x64 = x.reshape(len(x), -1).astype(np.float64)
    return float(np.einsum("ij,ij->i", x64, x64).max())


def dists_exact_ok(sq_norm_a: float, sq_norm_b: float, bits: int) -> bool:
    """Whether |a|^2 + |b|^2 - 2 a.b is exact in float32 for rows on the grid 2^-bits with
    squared norms at most these: every term and partial sum stays within
    2 (|a|^2 + |b|^2) <= 2^24 units of 2^-2bits."""
    return 2.0 * (sq_norm_a + sq_norm_b) * 4.0**bits <= _UNITS


def dots_exact_ok(sq_norm_a: float, sq_norm_b: float, bits_a: int, bits_b: int) -> bool:
    """Whether a.b is exact in float32 for a on the grid 2^-bits_a and b on 2^-bits_b with
    squared row norms at most these (Cauchy-Schwarz: the partial sums stay within |a| |b|)."""
    return float(np.sqrt(sq_norm_a * sq_norm_b)) * 2.0 ** (bits_a + bits_b) <= _UNITS
