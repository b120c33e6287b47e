# SPDX-License-Identifier: Apache-2.0
"""Read and write hloc's files (github.com/cvg/Hierarchical-Localization), so its outputs become
kse matches and datasets, and ours can be read by hloc tools.

Layout (hloc's, as documented in docs/frontend.md):

- ``features.h5``: a group per image named by its path relative to the image root (a ``/`` in
  the path nests groups) with ``keypoints`` (N, 2) pixels (origin at the top-left pixel centre,
  like kse), ``scores`` (N,), ``descriptors`` (D, N) and ``image_size`` (W, H); floats are often
  float16. Extra datasets are ignored by hloc; kse adds ``semantic_class`` (N,) uint8.
- global descriptors: the same grouping with one dataset ``global_descriptor`` (D,).
- ``matches.h5``: a group per pair named ``name0.replace('/', '-') + '/' + name1.replace('/',
  '-')`` (older files: ``_`` as the separator) with ``matches0`` (N0,) int (index into image 1's
  keypoints, or -1) and ``matching_scores0`` (N0,); a pair may be stored in either order.
- pairs ``.txt``: one ``name0 name1`` pair per line, optionally with a third column (a score
  or distance: accepted, and returned by ``read_pairs_with_scores``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import h5py
import numpy as np

from kse.frontend.features import Features
from kse.frontend.matching import Matches

__all__ = [
    "names_to_pair",
    "names_to_pair_old",
    "list_h5_names",
    "read_features",
    "write_features",
    "read_global_descriptors",
    "write_global_descriptors",
    "read_matches",
    "write_matches",
    "read_pairs",
    "read_pairs_with_scores",
    "write_pairs",
]


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: ``'/'`` in image names becomes ``'-'``; the two joined by separator."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """The pair key of older hloc files (``_`` as the separator)."""
    return names_to_pair(name0, name1, separator="_")


def list_h5_names(path: str | os.PathLike[str], dataset: str = "keypoints") -> list[str]:
    """Image names in an hloc features / global-descriptor file: every group that holds
    ``dataset``, as its path relative to the file root."""
    names: list[str] = []
    with _open(path, "r") as f:

        def visit(name: str, obj: h5py.HLObject) -> None:
            if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == dataset:
                names.append(name.rsplit("/", 1)[0] if "/" in name else "")

        f.visititems(visit)
    return sorted(set(names))


def _open(path: str | os.PathLike[str], mode: str) -> h5py.File:
    p = Path(path)
    if mode == "r" and not p.is_file():
        raise FileNotFoundError(f"hloc file not found: {p}")
    try:
        return h5py.File(p, mode)
    except OSError as exc:
        raise ValueError(f"{p}: not a readable HDF5 file ({exc})") from None


def features_of(g: h5py.Group, name: str, src: str) -> Features:
    for key in ("keypoints", "descriptors"):
        if key not in g:
            raise ValueError(f"{src}: image {name!r} has no dataset {key!r}")
    kp = np.asarray(g["keypoints"][()], np.float32)
    desc = np.asarray(g["descriptors"][()], np.float32)
    if kp.ndim != 2 or kp.shape[1] != 2:
        raise ValueError(f"{src}: {name}/keypoints must be (N, 2), got {kp.shape}")
    n = len(kp)
    if desc.ndim != 2 or desc.shape[1] != n:
        raise ValueError(
            f"{src}: {name}/descriptors must be (D, {n}) as hloc stores them, got {desc.shape}"
        )
    scores = np.asarray(g["scores"][()], np.float32) if "scores" in g else np.ones(n, np.float32)
    if "image_size" in g:
        size = tuple(int(v) for v in np.asarray(g["image_size"][()]).reshape(-1)[:2])
    else:
        raise ValueError(f"{src}: image {name!r} has no dataset 'image_size'")
    classes = np.asarray(g["semantic_class"][()], np.uint8) if "semantic_class" in g else None
    return Features(kp, scores, desc.T, (size[0], size[1]), classes)


def read_features(
    path: str | os.PathLike[str], names: Iterable[str] | None = None
) -> dict[str, Features]:
    """Features of the given images (default: all) from an hloc ``features.h5``."""
    out: dict[str, Features] = {}
    wanted = list(names) if names is not None else list_h5_names(path)
    with _open(path, "r") as f:
        for name in wanted:
            if name not in f:
                raise ValueError(f"{path}: no features for image {name!r}")
            out[name] = features_of(f[name], name, str(path))
    return out


def write_features(
    path: str | os.PathLike[str],
    features: Mapping[str, Features],
    float16: bool = True,
    mode: str = "a",
    descriptor_dtype: str | None = None,
) -> None:
    """Write features in hloc's layout (descriptors transposed to (D, N); keypoints float32;
    descriptors and scores float16 unless ``float16=False``; ``descriptor_dtype`` ("float16" or
    "float32"), when given, sets the descriptors' alone). Existing groups are replaced."""
    ft = np.float16 if float16 else np.float32
    dt = np.dtype(descriptor_dtype) if descriptor_dtype is not None else ft
    with _open(path, mode) as f:
        for name, feat in features.items():
            if name in f:
                del f[name]
            g = f.create_group(name)
            g.create_dataset("keypoints", data=feat.keypoints.astype(np.float32))
            g.create_dataset("scores", data=feat.scores.astype(ft))
            g.create_dataset(
                "descriptors", data=np.ascontiguousarray(feat.descriptors.T.astype(dt))
            )
            g.create_dataset("image_size", data=np.asarray(feat.image_size, np.int64))
            if feat.classes is not None:
                g.create_dataset("semantic_class", data=feat.classes.astype(np.uint8))


def read_global_descriptors(
    path: str | os.PathLike[str], names: Iterable[str] | None = None
) -> tuple[list[str], np.ndarray]:
    """(names, (M, D) float32) from an hloc global-descriptor file."""
    wanted = list(names) if names is not None else list_h5_names(path, "global_descriptor")
    rows = []
    with _open(path, "r") as f:
        for name in wanted:
            if name not in f or "global_descriptor" not in f[name]:
                raise ValueError(f"{path}: no global_descriptor for image {name!r}")
            rows.append(np.asarray(f[name]["global_descriptor"][()], np.float32).reshape(-1))
    dims = {len(r) for r in rows}
    if len(dims) > 1:
        raise ValueError(f"{path}: global descriptors have different sizes {sorted(dims)}")
    if not rows:
        raise ValueError(f"{path}: no global descriptors")
    return wanted, np.stack(rows)


def write_global_descriptors(
    path: str | os.PathLike[str], names: list[str], descriptors: np.ndarray, float16: bool = True
) -> None:
    d = np.asarray(descriptors)
    if d.ndim != 2 or len(d) != len(names):
        raise ValueError(f"descriptors must be ({len(names)}, D), got {d.shape}")
    with _open(path, "a") as f:
        for name, row in zip(names, d, strict=True):
            if name in f:
                del f[name]
            f.create_group(name).create_dataset(
                "global_descriptor", data=row.astype(np.float16 if float16 else np.float32)
            )


def _find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    for key, rev in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        if key in f and isinstance(f[key], h5py.Group) and "matches0" in f[key]:
            return key, rev
    return None


def read_matches(
    path: str | os.PathLike[str], name0: str, name1: str, n0: int | None = None
) -> Matches | None:
    """Matches of (name0, name1) as index pairs into image 0 and image 1 with scores, whichever
    order the file stored the pair in; None when the pair is absent. Scores are clipped to
    [0, 1] (hloc's matchers give probabilities; NaN becomes 0)."""
    with _open(path, "r") as f:
        hit = _find_pair(f, name0, name1)
        if hit is None:
            return None
        key, reverse = hit
        g = f[key]
        m0 = np.asarray(g["matches0"][()]).astype(np.int64).reshape(-1)
        s0 = (
            np.asarray(g["matching_scores0"][()], np.float32).reshape(-1)
            if "matching_scores0" in g
            else np.ones(len(m0), np.float32)
        )
    if s0.shape != m0.shape:
        raise ValueError(f"{path}: {key}: matching_scores0 and matches0 differ in length")
    ok = m0 > -1
    i0, i1, sc = np.flatnonzero(ok), m0[ok], np.nan_to_num(s0[ok], nan=0.0)
    if reverse:
        i0, i1 = i1, i0
        order = np.argsort(i0, kind="stable")
        i0, i1, sc = i0[order], i1[order], sc[order]
    if n0 is not None and len(i0) and (i0.max() >= n0):
        raise ValueError(f"{path}: {key}: a match indexes past the {n0} keypoints of {name0}")
    return Matches(i0.astype(np.int64), i1.astype(np.int64), np.clip(sc, 0, 1).astype(np.float32))


def write_matches(
    path: str | os.PathLike[str],
    pairs: Mapping[tuple[str, str], tuple[Matches, int]],
    float16: bool = True,
) -> None:
    """Write matches in hloc's layout: for each (name0, name1) -> (matches, n0 keypoints of
    image 0), ``matches0`` (n0,) int32 (-1 unmatched) and ``matching_scores0`` (n0,)."""
    with _open(path, "a") as f:
        for (name0, name1), (m, n0) in pairs.items():
            key = names_to_pair(name0, name1)
            if key in f:
                del f[key]
            m0 = np.full(int(n0), -1, np.int32)
            s0 = np.zeros(int(n0), np.float32)
            if len(m) and int(m.idx_q.max()) >= n0:
                raise ValueError(f"pair {key}: match index past n0={n0}")
            m0[m.idx_q] = m.idx_r
            s0[m.idx_q] = m.scores
            g = f.require_group(key)
            g.create_dataset("matches0", data=m0)
            g.create_dataset(
                "matching_scores0", data=s0.astype(np.float16 if float16 else np.float32)
            )


def read_pairs_with_scores(
    path: str | os.PathLike[str],
) -> tuple[list[tuple[str, str]], np.ndarray]:
    """Pairs and their third column from a pairs file: ``name0 name1`` or ``name0 name1 value``
    per line (a retrieval score or descriptor distance, as some hloc ``pairs-*.txt`` variants
    and VPR evaluation outputs write), blank lines and ``#`` comments skipped. The values are
    (P,) float64, NaN on lines without one; a third field that is not a number, or more than
    three fields, is a ValueError naming the line."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pairs file not found: {p}")
    out: list[tuple[str, str]] = []
    values: list[float] = []
    for ln, line in enumerate(p.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) not in (2, 3):
            raise ValueError(
                f"{p}:{ln}: expected 'name0 name1' or 'name0 name1 score', got {line!r}"
            )
        v = float("nan")
        if len(parts) == 3:
            try:
                v = float(parts[2])
            except ValueError:
                raise ValueError(
                    f"{p}:{ln}: the third column (score or distance) must be a number, got "
                    f"{parts[2]!r}"
                ) from None
        out.append((parts[0], parts[1]))
        values.append(v)
    return out, np.asarray(values, np.float64)


def read_pairs(path: str | os.PathLike[str]) -> list[tuple[str, str]]:
    """Pairs from an hloc pairs file (blank lines and ``#`` comments skipped); a third column
    (score or distance) is accepted and ignored (:func:`read_pairs_with_scores` returns it)."""
    return read_pairs_with_scores(path)[0]


def write_pairs(path: str | os.PathLike[str], pairs: Iterable[tuple[str, str]]) -> None:
    from kse.io.atomic import write_text_atomic

    write_text_atomic(path, "".join(f"{a} {b}\n" for a, b in pairs))
