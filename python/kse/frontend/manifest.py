# SPDX-License-Identifier: Apache-2.0
"""The image manifest: a CSV that lists a user's images with time stamps and positions.

Columns (header row required, names case-insensitive, any order, extra columns ignored):

==============  ==========  ================================================================
column          required    meaning
==============  ==========  ================================================================
path            yes         image path relative to the image root (or absolute)
timestamp       yes         seconds (any epoch), strictly increasing within a traversal
lat, lon        one pair    WGS84 degrees; mapped to local ENU metres (see kse.frontend.geodesy)
x, y            of these    local metres, x east, y north (already in the kse frame)
heading         no          radians CCW from east; or ``heading_deg`` (degrees CCW from east);
                            or ``bearing_deg`` (compass degrees, clockwise from north)
traversal       no          traversal id (default: the CSV file's stem)
condition       no          free text, e.g. sunny / night / snowy (default ``unknown``)
role            no          ``reference`` or ``query`` (default: decided by the command)
==============  ==========  ================================================================

Without a heading column the heading comes from the direction of travel of the GPS track
(:func:`kse.frontend.geodesy.heading_from_track`). Rows are sorted by time within a traversal.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kse.frontend.geodesy import LocalFrame, heading_from_track

__all__ = ["ManifestTraversal", "Manifest", "read_manifest", "write_manifest"]

_ALIASES = {
    "timestamp": ("timestamp", "t", "time", "stamp"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "lng", "long", "longitude"),
}


@dataclass
class ManifestTraversal:
    """The images of one traversal, in time order, with positions in the local ENU frame."""

    name: str
    condition: str
    role: str | None
    paths: list[str]
    t: np.ndarray  # (N,) float64 seconds
    xy: np.ndarray  # (N, 2) float64 metres, x east, y north
    heading: np.ndarray  # (N,) float64 radians CCW from east
    heading_source: str  # "manifest" | "track"

    def __len__(self) -> int:
        return len(self.paths)


@dataclass
class Manifest:
    """All traversals of one CSV; ``frame`` is the geodetic origin when lat/lon were given."""

    root: Path
    traversals: list[ManifestTraversal]
    frame: LocalFrame | None = None
    source: str = ""
    extra: dict[str, str] = field(default_factory=dict)

    def select(self, role: str) -> list[ManifestTraversal]:
        """Traversals of a role; traversals without a role column count as that role."""
        return [t for t in self.traversals if t.role in (None, role)]

    def resolve(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else self.root / p


def _column(header: dict[str, int], key: str) -> int | None:
    for alias in _ALIASES.get(key, (key,)):
        if alias in header:
            return header[alias]
    return None


def _float(value: str, column: str, line: int, src: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise ValueError(
            f"{src}:{line}: column {column!r} must be a number, got {value!r}"
        ) from None
    if not np.isfinite(v):
        raise ValueError(f"{src}:{line}: column {column!r} must be finite, got {value!r}")
    return v


def _role(items: list[tuple[int, list[str]]], c_role: int | None, src: str) -> str | None:
    if c_role is None:
        return None
    roles = {r[c_role].strip().lower() for _, r in items}
    if len(roles) != 1 or not roles <= {"reference", "query"}:
        raise ValueError(
            f"{src}: traversal role must be one 'reference' or 'query' per traversal, "
            f"got {sorted(roles)}"
        )
    return roles.pop()


def _heading_column(
    items: list[tuple[int, list[str]]], c_head: dict[str, int | None], src: str
) -> np.ndarray | None:
    """Headings (rad, CCW from east) from the first heading column present, else None."""
    for key, c in c_head.items():
        if c is None:
            continue
        v = np.array([_float(r[c], key, ln, src) for ln, r in items])
        if key == "heading":
            heading = v
        elif key == "heading_deg":
            heading = np.deg2rad(v)
        else:  # compass bearing: clockwise from north
            heading = np.deg2rad(90.0 - v)
        return np.arctan2(np.sin(heading), np.cos(heading))
    return None


def _group_rows(
    body: list[list[str]], n_cols: int, c_trav: int | None, stem: str, src: str
) -> dict[str, list[tuple[int, list[str]]]]:
    """Traversal id -> its (line number, row) pairs, in file order."""
    groups: dict[str, list[tuple[int, list[str]]]] = {}
    for line, r in enumerate(body, start=2):
        if len(r) < n_cols:
            raise ValueError(f"{src}:{line}: expected {n_cols} columns, got {len(r)}")
        name = r[c_trav].strip() if c_trav is not None else stem
        if not name:
            raise ValueError(f"{src}:{line}: empty traversal id")
        groups.setdefault(name, []).append((line, r))
    return groups


def read_manifest(
    csv_path: str | os.PathLike[str],
    image_root: str | os.PathLike[str] | None = None,
    frame: LocalFrame | None = None,
    heading_baseline: float = 2.0,
) -> Manifest:
    """Read a manifest CSV. ``image_root`` defaults to the CSV's folder. Latitudes/longitudes go
    to ``frame`` if given, else to a new frame at the first row of the first traversal whose
    role is ``reference`` (or the first row, without a role column). Errors name the file, the
    line and the column."""
    csv_path = Path(csv_path)
    src = str(csv_path)
    if not csv_path.is_file():
        raise FileNotFoundError(f"manifest not found: {csv_path}")
    with csv_path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{src}: empty manifest (a header row is required)")
    header = {h.strip().lower(): i for i, h in enumerate(rows[0])}
    body = rows[1:]
    if not body:
        raise ValueError(f"{src}: the manifest lists no images")
    c_path = _column(header, "path")
    c_t = _column(header, "timestamp")
    c_lat, c_lon = _column(header, "lat"), _column(header, "lon")
    c_x, c_y = _column(header, "x"), _column(header, "y")
    missing = [n for n, c in (("path", c_path), ("timestamp", c_t)) if c is None]
    geodetic = c_lat is not None and c_lon is not None
    local = c_x is not None and c_y is not None
    if not geodetic and not local:
        missing.append("lat+lon or x+y")
    if missing:
        raise ValueError(
            f"{src}: missing manifest column(s): {', '.join(missing)} "
            f"(found: {', '.join(header) or 'none'})"
        )
    assert c_path is not None and c_t is not None
    c_head = {k: header.get(k) for k in ("heading", "heading_deg", "bearing_deg")}
    c_trav, c_cond, c_role = header.get("traversal"), header.get("condition"), header.get("role")

    groups = _group_rows(body, len(rows[0]), c_trav, csv_path.stem, src)

    roles = {name: _role(items, c_role, src) for name, items in groups.items()}
    if geodetic and frame is None:
        first = next((n for n, rr in roles.items() if rr == "reference"), next(iter(groups)))
        line, r = groups[first][0]
        assert c_lat is not None and c_lon is not None
        frame = LocalFrame(_float(r[c_lat], "lat", line, src), _float(r[c_lon], "lon", line, src))

    out: list[ManifestTraversal] = []
    for name, items in groups.items():
        lines = [ln for ln, _ in items]
        t = np.array([_float(r[c_t], "timestamp", ln, src) for ln, r in items])
        order = np.argsort(t, kind="stable")
        if len(t) > 1 and np.any(np.diff(t[order]) <= 0):
            k = int(np.flatnonzero(np.diff(t[order]) <= 0)[0])
            raise ValueError(
                f"{src}: traversal {name!r}: timestamps must be distinct, lines "
                f"{lines[order[k]]} and {lines[order[k + 1]]} share {t[order[k]]}"
            )
        if geodetic:
            assert c_lat is not None and c_lon is not None and frame is not None
            lat = np.array([_float(r[c_lat], "lat", ln, src) for ln, r in items])
            lon = np.array([_float(r[c_lon], "lon", ln, src) for ln, r in items])
            xy = frame.to_xy(lat, lon)
        else:
            assert c_x is not None and c_y is not None
            xy = np.array(
                [[_float(r[c_x], "x", ln, src), _float(r[c_y], "y", ln, src)] for ln, r in items]
            )
        heading = _heading_column(items, c_head, src)
        paths = [items[i][1][c_path].strip() for i in order]
        if any(not p for p in paths):
            raise ValueError(f"{src}: traversal {name!r}: empty image path")
        xy = xy[order]
        if heading is None:
            try:
                h = heading_from_track(xy, heading_baseline)
            except ValueError as exc:
                raise ValueError(
                    f"{src}: traversal {name!r} has no heading column and {exc}; "
                    "add a 'heading' column"
                ) from None
            source = "track"
        else:
            h = heading[order]
            source = "manifest"
        conds = {items[i][1][c_cond].strip() for i in order} if c_cond is not None else set()
        cond = conds.pop() if len(conds) == 1 else ("unknown" if not conds else "mixed")
        out.append(
            ManifestTraversal(name, cond or "unknown", roles[name], paths, t[order], xy, h, source)
        )
    root = Path(image_root) if image_root is not None else csv_path.parent
    return Manifest(root=root, traversals=out, frame=frame, source=src)


def write_manifest(
    csv_path: str | os.PathLike[str],
    traversals: list[ManifestTraversal],
    frame: LocalFrame | None = None,
) -> None:
    """Write traversals as a manifest CSV (lat/lon when a frame is given, else x/y)."""
    from kse._io import atomic_write

    with atomic_write(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        pos = ["lat", "lon"] if frame is not None else ["x", "y"]
        with_role = all(tr.role is not None for tr in traversals)
        cols = ["path", "timestamp", *pos, "heading", "traversal", "condition"]
        w.writerow([*cols, "role"] if with_role else cols)
        for tr in traversals:
            p = frame.to_latlon(tr.xy) if frame is not None else tr.xy
            for i in range(len(tr)):
                w.writerow(
                    [
                        tr.paths[i],
                        repr(float(tr.t[i])),
                        repr(float(p[i, 0])),
                        repr(float(p[i, 1])),
                        repr(float(tr.heading[i])),
                        tr.name,
                        tr.condition,
                        *([tr.role] if with_role else []),
                    ]
                )
