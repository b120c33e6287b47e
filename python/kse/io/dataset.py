# SPDX-License-Identifier: Apache-2.0
"""The kse dataset format: what the simulator and the image front end write, and what
``kse train`` / ``kse experiment`` read. See docs/dataset-format.md for the full description.

A dataset is a folder::

    manifest.json          {"format": "kse-dataset", "version": 1, "traversals": [...], ...}
    <traversal name>.h5    one HDF5 file per traversal (reference or query)

Raw keypoint matches are stored (CSR layout), not D_kpm: D_kpm is built from them by the C++
builder (``kse.build_dkpm_batch``) with whatever ``Len`` the model wants.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from kse.io.atomic import atomic_write, write_json_atomic

FORMAT = "kse-dataset"
VERSION = 1  # of manifest.json
# of a traversal file: 2 when it has per-frame image sizes (``image_sizes``), written only then,
# so that a kse reading version 1 refuses such a file instead of using one size for all frames
TRAVERSAL_VERSION = 2
# of the optional retrieval fields (cand_xy's distances ``retrieval_dist``): an HDF5 attribute
# ``retrieval_version`` of the file that holds them; a kse that knows only version 1 of the
# traversal file ignores them (they are additive), a newer retrieval version is refused
RETRIEVAL_VERSION = 1
CLASS_TABLE = "cityscapes-19"
ROLES = ("reference", "query")
SPLITS = ("db", "train", "val", "eval")


def car_from_inertial(v: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(N, 2) inertial vectors in the car frame of each heading (x lateral right, y forward;
    docs/design.md): inertial = M car with M = [[s, c], [-c, s]], so car = M^T inertial."""
    s, c = np.sin(heading), np.cos(heading)
    return np.stack([s * v[:, 0] - c * v[:, 1], c * v[:, 0] + s * v[:, 1]], axis=1)


@dataclass
class Traversal:
    """One drive. Frames: ENU metres (x east, y north); heading CCW from east (radians).

    Every traversal has poses; a query traversal also has, per frame, the fix (the GPS label of
    the closest reference), which reference it was, and the keypoint matches of that pair.
    """

    name: str
    role: str  # "reference" | "query"
    condition: str  # "sunny" | "night" | "snowy" | anything a user names
    split: str  # "db" for references; "train" | "val" | "eval" for queries
    t: np.ndarray  # (N,) float64 seconds, strictly increasing
    gt_xy: np.ndarray  # (N, 2) float64 ground-truth position
    gt_heading: np.ndarray  # (N,) float64 ground-truth heading
    image_size: tuple[int, int] = (960, 600)  # (W, H) pixels of this traversal's images
    # Reference traversals: the (noisy) GPS label of each image; this is what a fix reports.
    gps_xy: np.ndarray | None = None  # (N, 2) float64
    # Query traversals:
    fix_xy: np.ndarray | None = None  # (N, 2) float64 r_hat; NaN rows = no fix
    ref_traversal: np.ndarray | None = None  # (N,) int32 index into Dataset.references(); -1
    ref_index: np.ndarray | None = None  # (N,) int64 frame index in that reference; -1
    match_offsets: np.ndarray | None = None  # (N+1,) int64; frame i owns rows [o[i], o[i+1])
    kp_q: np.ndarray | None = None  # (M, 2) float32 query keypoints, pixels
    kp_r: np.ndarray | None = None  # (M, 2) float32 reference keypoints, pixels
    scores: np.ndarray | None = None  # (M,) float32 match scores in [0, 1]
    class_q: np.ndarray | None = None  # (M,) uint8 Cityscapes trainId, 255 unknown
    class_r: np.ndarray | None = None  # (M,) uint8
    images: list[str] | None = None  # optional image paths (real data)
    attrs: dict[str, Any] = field(default_factory=dict)
    # (N, 2) int32 (W, H) of each frame's image when they differ (phone photos in portrait and
    # landscape); None: every frame is image_size. frame_sizes() gives the (N, 2) either way.
    image_sizes: np.ndarray | None = None
    # Optional, query traversals from kse match (absent in older files and the simulator's):
    n_inliers: np.ndarray | None = None  # (N,) int64 verified inliers of the best candidate
    inlier_ratio: np.ndarray | None = None  # (N,) float32 their share of its raw matches
    # the verified inliers of the best candidate of another place (the fix rule's statistic,
    # kse.frontend.verify.decide_fix): 0 where none, -1 where not computed
    other_inliers: np.ndarray | None = None  # (N,) int64
    # the stated GPS accuracy (metres, per horizontal coordinate) of the reference image that
    # gave each fix, the noise of the fix's label; NaN where no fix or none stated
    fix_gps_sigma: np.ndarray | None = None  # (N,) float64
    # Optional, query traversals: positions (the references' labels, metres) of the global
    # retrieval's top-n candidates in ranked order, NaN where fewer (Recall@N; the simulator's)
    cand_xy: np.ndarray | None = None  # (N, n, 2) float64
    # Optional, query traversals (retrieval version 1): the Euclidean distances between the
    # L2-normalised global descriptors of the query and of those candidates, sqrt(2 - 2 cos),
    # ascending, NaN where fewer (the confidence scores of kse.eval: L2, PA, SUE)
    retrieval_dist: np.ndarray | None = None  # (N, n) float32

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_kpm(self) -> np.ndarray:
        """Number of keypoint matches per frame (N,)."""
        if self.match_offsets is None:
            raise ValueError(f"traversal {self.name!r}: not a query traversal (no matches)")
        return np.diff(self.match_offsets)

    def matches(self, i: int) -> dict[str, np.ndarray]:
        """The matches of frame i: kp_q, kp_r, scores, class_q, class_r."""
        if self.match_offsets is None:
            raise ValueError(f"traversal {self.name!r}: not a query traversal (no matches)")
        a, b = int(self.match_offsets[i]), int(self.match_offsets[i + 1])
        return {k: getattr(self, k)[a:b] for k in ("kp_q", "kp_r", "scores", "class_q", "class_r")}

    def frame_sizes(self) -> np.ndarray:
        """(N, 2) int32 image size (W, H) of every frame: image_sizes, else image_size."""
        if self.image_sizes is not None:
            return np.asarray(self.image_sizes, np.int32).reshape(-1, 2)
        return np.tile(np.asarray(self.image_size, np.int32), (len(self), 1))

    def fix_references(self, names: Sequence[str]) -> np.ndarray:
        """(N,) str (object) array: the name of the reference traversal whose frame gave each
        fix, from ``names`` (Dataset.references()); "" where there is no fix."""
        if self.ref_traversal is None:
            raise ValueError(f"traversal {self.name!r}: not a query traversal (no ref_traversal)")
        ref = np.asarray(self.ref_traversal, np.int64)
        if ref.size and ref.max() >= len(names):
            raise ValueError(
                f"traversal {self.name!r}: ref_traversal {int(ref.max())} but names has "
                f"{len(names)} references"
            )
        table = np.array([str(v) for v in names] + [""], dtype=object)
        return table[np.where(ref >= 0, ref, len(names))]

    def error_car(self) -> np.ndarray:
        """e = r_gt - r_hat (eq. 1) in the query's car frame (x lateral right, y forward),
        with the ground-truth heading (docs/design.md). NaN rows where there is no fix."""
        if self.fix_xy is None:
            raise ValueError(f"traversal {self.name!r}: not a query traversal (no fixes)")
        return car_from_inertial(self.gt_xy - self.fix_xy, self.gt_heading)

    def validate(self) -> None:
        """Check shapes, dtypes and rules; raises ValueError naming the field."""
        n = len(self)
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {self.role!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        _shape("t", self.t, (n,))
        if n > 1 and not np.all(np.diff(self.t) > 0):
            raise ValueError("t must be strictly increasing")
        _shape("gt_xy", self.gt_xy, (n, 2))
        _shape("gt_heading", self.gt_heading, (n,))
        for name in ("t", "gt_xy", "gt_heading"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite")
        if self.image_sizes is not None:
            _shape("image_sizes", self.image_sizes, (n, 2))
            if not np.all(np.asarray(self.image_sizes) >= 1):
                raise ValueError("image_sizes must be positive (W, H) per frame")
        if self.role == "reference":
            if self.gps_xy is None:
                raise ValueError("gps_xy is required for a reference traversal")
            _shape("gps_xy", self.gps_xy, (n, 2))
            return
        for name in (
            "fix_xy",
            "ref_traversal",
            "ref_index",
            "match_offsets",
            "kp_q",
            "kp_r",
            "scores",
            "class_q",
            "class_r",
        ):
            if getattr(self, name) is None:
                raise ValueError(f"{name} is required for a query traversal")
        assert self.match_offsets is not None and self.scores is not None
        for name in ("n_inliers", "inlier_ratio", "other_inliers", "fix_gps_sigma"):
            if getattr(self, name) is not None:
                _shape(name, getattr(self, name), (n,))
        if self.other_inliers is not None and np.any(np.asarray(self.other_inliers) < -1):
            raise ValueError("other_inliers must be >= 0 (or -1: not computed)")
        if self.fix_gps_sigma is not None:
            sig = np.asarray(self.fix_gps_sigma, np.float64)
            if not np.all(np.isnan(sig) | (sig > 0)):
                raise ValueError("fix_gps_sigma must be metres > 0 (or NaN: unknown)")
        if self.cand_xy is not None:
            c = np.asarray(self.cand_xy)
            if c.ndim != 3 or c.shape[0] != n or c.shape[2] != 2 or c.shape[1] < 1:
                raise ValueError(f"cand_xy must have shape ({n}, n >= 1, 2), got {c.shape}")
        if self.retrieval_dist is not None:
            _check_retrieval_dist(self.retrieval_dist, n, self.cand_xy)
        _shape("fix_xy", self.fix_xy, (n, 2))
        _shape("ref_traversal", self.ref_traversal, (n,))
        _shape("ref_index", self.ref_index, (n,))
        _shape("match_offsets", self.match_offsets, (n + 1,))
        o = self.match_offsets
        if o[0] != 0 or np.any(np.diff(o) < 0):
            raise ValueError("match_offsets must start at 0 and be non-decreasing")
        m = int(o[-1])
        _shape("kp_q", self.kp_q, (m, 2))
        _shape("kp_r", self.kp_r, (m, 2))
        _shape("scores", self.scores, (m,))
        _shape("class_q", self.class_q, (m,))
        _shape("class_r", self.class_r, (m,))
        if m and not (np.all(self.scores >= 0) and np.all(self.scores <= 1)):
            raise ValueError("scores must lie in [0, 1]")


def _shape(name: str, a: np.ndarray | None, shape: tuple[int, ...]) -> None:
    if a is None or tuple(a.shape) != shape:
        got = None if a is None else tuple(a.shape)
        raise ValueError(f"{name} must have shape {shape}, got {got}")


def _check_retrieval_dist(d: np.ndarray, n: int, cand_xy: np.ndarray | None) -> None:
    d = np.asarray(d)
    want = f"({n}, {cand_xy.shape[1]})" if cand_xy is not None else f"({n}, n >= 1)"
    if d.ndim != 2 or d.shape[0] != n or d.shape[1] < 1:
        raise ValueError(f"retrieval_dist must have shape {want}, got {d.shape}")
    if cand_xy is not None and d.shape[1] != np.asarray(cand_xy).shape[1]:
        raise ValueError(f"retrieval_dist must have shape {want} (as cand_xy), got {d.shape}")
    ok = d[np.isfinite(d)]
    if np.any(np.isinf(d)) or np.any(ok < 0):
        raise ValueError("retrieval_dist must be >= 0 (NaN where there is no candidate)")


def retrieval_dist_from_cosine(sim: np.ndarray) -> np.ndarray:
    """``retrieval_dist`` of cosine similarities of unit descriptors: sqrt(max(0, 2 - 2 cos)),
    float32, NaN kept (no candidate)."""
    s = np.asarray(sim, np.float64)
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.maximum(0.0, 2.0 - 2.0 * s)).astype(np.float32)


_ARRAYS = {
    "t": np.float64,
    "gt_xy": np.float64,
    "gt_heading": np.float64,
    "gps_xy": np.float64,
    "fix_xy": np.float64,
    "ref_traversal": np.int32,
    "ref_index": np.int64,
    "match_offsets": np.int64,
    "kp_q": np.float32,
    "kp_r": np.float32,
    "scores": np.float32,
    "class_q": np.uint8,
    "class_r": np.uint8,
    "image_sizes": np.int32,
    "n_inliers": np.int64,
    "inlier_ratio": np.float32,
    "other_inliers": np.int64,
    "fix_gps_sigma": np.float64,
    "cand_xy": np.float64,
    "retrieval_dist": np.float32,
}


def write_traversal(path: str | os.PathLike[str], tr: Traversal) -> None:
    """Write one traversal to an HDF5 file, atomically (temp file + rename)."""
    tr.validate()
    with atomic_write(path, "path") as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update(
            {
                "format": FORMAT,
                "version": TRAVERSAL_VERSION if tr.image_sizes is not None else 1,
                "name": tr.name,
                "role": tr.role,
                "condition": tr.condition,
                "split": tr.split,
                "image_size": np.asarray(tr.image_size, np.int32),
                "attrs_json": json.dumps(tr.attrs),
            }
        )
        if tr.retrieval_dist is not None:
            f.attrs["retrieval_version"] = RETRIEVAL_VERSION
        for key, dtype in _ARRAYS.items():
            a = getattr(tr, key)
            if a is not None:
                f.create_dataset(
                    key,
                    data=np.asarray(a, dtype=dtype),
                    compression="gzip" if a.size > 4096 else None,
                )
        if tr.images is not None:
            f.create_dataset("images", data=np.array(tr.images, dtype=h5py.string_dtype()))


def read_traversal(path: str | os.PathLike[str]) -> Traversal:
    """Read a traversal written by write_traversal; ValueError for a file of another kind."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"traversal file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path}: not a readable HDF5 file ({exc})") from exc
    with f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} traversal file")
        try:
            version = int(f.attrs["version"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: version: must be an integer attribute") from exc
        if version > TRAVERSAL_VERSION:
            raise ValueError(f"{path}: format version {version} is newer than {TRAVERSAL_VERSION}")
        rv = f.attrs.get("retrieval_version", RETRIEVAL_VERSION)
        if not np.issubdtype(np.asarray(rv).dtype, np.integer) or not 1 <= rv <= RETRIEVAL_VERSION:
            raise ValueError(
                f"{path}: attribute 'retrieval_version': must be an integer in "
                f"[1, {RETRIEVAL_VERSION}], got {rv!r}"
            )
        tr = _read_fields(path, f)
    try:
        tr.validate()
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return tr


def _read_fields(path: Path, f: h5py.File) -> Traversal:
    """The traversal in an open file; ValueError naming the field for a missing attribute, a
    dataset that cannot be read (a corrupt chunk) or malformed attributes."""
    kw: dict[str, Any] = {}
    for key in [*_ARRAYS, "images"]:
        if key not in f:
            continue
        try:
            kw[key] = f[key][()]
        except (OSError, RuntimeError, TypeError, KeyError) as exc:
            msg = " ".join(str(exc).split())
            raise ValueError(f"{path}: {key}: cannot read the data (corrupt file?): {msg}") from exc
    if "images" in kw:
        kw["images"] = [s.decode() if isinstance(s, bytes) else str(s) for s in kw["images"]]
    attrs: dict[str, Any] = {}
    for key in ("name", "role", "condition", "split", "image_size", "attrs_json"):
        if key not in f.attrs:
            raise ValueError(f"{path}: attribute {key!r}: missing")
        attrs[key] = f.attrs[key]
    try:
        image_size = tuple(int(v) for v in attrs["image_size"])
        if len(image_size) != 2:
            raise ValueError(f"two values expected, got {len(image_size)}")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: attribute 'image_size': must be (W, H) ({exc})") from exc
    try:
        extra = json.loads(str(attrs["attrs_json"]))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: attribute 'attrs_json': must be JSON ({exc})") from exc
    return Traversal(
        name=str(attrs["name"]),
        role=str(attrs["role"]),
        condition=str(attrs["condition"]),
        split=str(attrs["split"]),
        image_size=image_size,  # type: ignore[arg-type]
        attrs=extra,
        **kw,
    )


_ENTRY_KEYS = ("name", "role", "condition", "split", "file")


def check_manifest(path: str | os.PathLike[str], manifest: Any) -> None:
    """The manifest rules of docs/dataset-format.md; ValueError naming the file and the field."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} manifest (format must be {FORMAT!r})")
    version = manifest.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{path}: version: must be a positive integer, got {version!r}")
    if version > VERSION:
        raise ValueError(f"{path}: version: must be <= {VERSION} (newer than this kse), got "
                         f"{version}")  # fmt: skip
    if "class_table" in manifest and manifest["class_table"] != CLASS_TABLE:
        raise ValueError(
            f"{path}: class_table: must be {CLASS_TABLE!r}, got {manifest['class_table']!r}"
        )
    if "meta" in manifest and not isinstance(manifest["meta"], dict):
        raise ValueError(f"{path}: meta: must be an object, got {manifest['meta']!r}")
    if "traversals" not in manifest:
        raise ValueError(f"{path}: traversals: missing (must be a list of traversal entries)")
    entries = manifest["traversals"]
    if not isinstance(entries, list):
        raise ValueError(f"{path}: traversals: must be a list, got {entries!r}")
    seen: set[str] = set()
    for i, e in enumerate(entries):
        where = f"{path}: traversals[{i}]"
        if not isinstance(e, dict):
            raise ValueError(f"{where}: must be an object, got {e!r}")
        for key in _ENTRY_KEYS:
            if key not in e:
                raise ValueError(f"{where}.{key}: missing")
            if not isinstance(e[key], str) or not e[key]:
                raise ValueError(f"{where}.{key}: must be a non-empty string, got {e[key]!r}")
        if e["role"] not in ROLES:
            raise ValueError(f"{where}.role: must be one of {ROLES}, got {e['role']!r}")
        if e["split"] not in SPLITS:
            raise ValueError(f"{where}.split: must be one of {SPLITS}, got {e['split']!r}")
        count = e.get("count", 0)
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"{where}.count: must be a non-negative integer, got {count!r}")
        if e["name"] in seen:
            raise ValueError(f"{where}.name: must be unique, got {e['name']!r} again")
        seen.add(e["name"])


@dataclass
class Dataset:
    """A dataset folder: references (the database) and query traversals."""

    root: Path
    manifest: dict[str, Any]

    @classmethod
    def open(cls, root: str | os.PathLike[str]) -> Dataset:
        root = Path(root)
        mf = root / "manifest.json"
        if not mf.is_file():
            raise FileNotFoundError(f"dataset manifest not found: {mf}")
        try:
            manifest = json.loads(mf.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{mf}: not valid JSON ({exc})") from exc
        check_manifest(mf, manifest)
        return cls(root, manifest)

    @classmethod
    def create(cls, root: str | os.PathLike[str], meta: dict[str, Any] | None = None) -> Dataset:
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        ds = cls(
            root,
            {
                "format": FORMAT,
                "version": VERSION,
                "class_table": CLASS_TABLE,
                "traversals": [],
                "meta": meta or {},
            },
        )
        ds._save()
        return ds

    def _save(self) -> None:
        write_json_atomic(self.root / "manifest.json", self.manifest)

    def add(self, tr: Traversal) -> None:
        """Write tr and list it in the manifest (replacing an entry of the same name)."""
        fname = f"{tr.name}.h5"
        write_traversal(self.root / fname, tr)
        entries = [e for e in self.manifest["traversals"] if e["name"] != tr.name]
        entries.append(
            {
                "name": tr.name,
                "role": tr.role,
                "condition": tr.condition,
                "split": tr.split,
                "file": fname,
                "count": len(tr),
            }
        )
        self.manifest["traversals"] = entries
        self._save()

    def entries(
        self, role: str | None = None, split: str | None = None, condition: str | None = None
    ) -> list[dict[str, Any]]:
        return [
            e
            for e in self.manifest["traversals"]
            if (role is None or e["role"] == role)
            and (split is None or e["split"] == split)
            and (condition is None or e["condition"] == condition)
        ]

    def names(self, **kw: str | None) -> list[str]:
        return [e["name"] for e in self.entries(**kw)]

    def load(self, name: str) -> Traversal:
        for e in self.manifest["traversals"]:
            if e["name"] == name:
                return read_traversal(self.root / e["file"])
        raise ValueError(f"traversal {name!r} is not in {self.root / 'manifest.json'}")

    def references(self) -> list[str]:
        """Reference traversal names in manifest order: ref_traversal indexes this list."""
        return self.names(role="reference")

    def queries(self, split: str | None = None) -> Iterator[Traversal]:
        for name in self.names(role="query", split=split):
            yield self.load(name)
