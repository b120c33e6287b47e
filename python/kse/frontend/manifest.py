# SPDX-License-Identifier: Apache-2.0
"""The image manifest: a CSV that lists a user's images with time stamps and positions.

Columns (header row required, names case-insensitive, any order, extra columns ignored):

==============  ==========  ================================================================
column          required    meaning
==============  ==========  ================================================================
path            yes         image path relative to the image root (or absolute)
timestamp       yes         seconds (any epoch), strictly increasing within a traversal
lat, lon        one pair    WGS84 degrees; mapped to local metres (see kse.frontend.geodesy)
x, y            of these    local metres, x east, y north (already in the kse frame)
heading         no          radians CCW from east; or ``heading_deg`` (degrees CCW from east);
                            or ``bearing_deg`` (compass degrees, clockwise from north)
traversal       no          traversal id (default: the CSV file's stem)
condition       no          free text, e.g. sunny / night / snowy (default ``unknown``)
role            no          ``reference`` or ``query`` (default: decided by the command)
gps_sigma       no          metres > 0: the stated accuracy of the image's GPS position, the
                            standard deviation of each horizontal coordinate; an empty cell
                            is unknown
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

from kse.frontend.geodesy import LocalFrame, heading_from_track, latlon_problem

__all__ = ["ManifestTraversal", "Manifest", "read_manifest", "write_manifest"]

_ALIASES = {
    "timestamp": ("timestamp", "t", "time", "stamp"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "lng", "long", "longitude"),
}


@dataclass
class ManifestTraversal:
    """The images of one traversal, in time order; positions in the local frame (x east, y
    north, metres)."""

    name: str
    condition: str
    role: str | None
    paths: list[str]
    t: np.ndarray  # (N,) float64 seconds
    xy: np.ndarray  # (N, 2) float64 metres, x east, y north
    heading: np.ndarray  # (N,) float64 radians CCW from east
    heading_source: str  # "manifest" | "track"
    # (N,) float64 metres: each image's stated GPS accuracy (1-sigma per horizontal coordinate),
    # NaN where unknown; None when the source states none at all
    gps_sigma: np.ndarray | None = None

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


_KEYS = (
    "path", "timestamp", "lat", "lon", "x", "y", "heading", "heading_deg", "bearing_deg",
    "traversal", "condition", "role", "gps_sigma",
)  # fmt: skip
_Rows = list[tuple[int, list[str]]]  # (line number, cells) of one traversal, in file order


@dataclass
class _Table:
    """A manifest's header: the file's name, the header cells and the column of each key (None
    when absent). Values read through it are checked with errors that name the file, the line,
    the column (number and header) and the value."""

    src: str
    names: list[str]
    cols: dict[str, int | None]

    @classmethod
    def parse(cls, src: str, header_row: list[str]) -> _Table:
        header = {h.strip().lower(): i for i, h in enumerate(header_row)}
        cols: dict[str, int | None] = {}
        for key in _KEYS:
            cols[key] = next((header[a] for a in _ALIASES.get(key, (key,)) if a in header), None)
        return cls(src, [h.strip() for h in header_row], cols)

    def has(self, *keys: str) -> bool:
        return all(self.cols[k] is not None for k in keys)

    def at(self, line: int, key: str) -> str:
        c = self.cols[key]
        assert c is not None
        return f"{self.src}:{line}: column {c + 1} {self.names[c]!r}"

    def text(self, r: list[str], key: str) -> str:
        c = self.cols[key]
        assert c is not None
        return r[c].strip()

    def number(self, r: list[str], line: int, key: str) -> float:
        value = self.text(r, key)
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"{self.at(line, key)}: must be a number, got {value!r}") from None
        if not np.isfinite(v):
            raise ValueError(f"{self.at(line, key)}: must be finite, got {value!r}")
        return v

    def degrees(self, r: list[str], line: int, key: str) -> float:
        """A latitude (key 'lat') or longitude ('lon'), range-checked as LocalFrame does."""
        v = self.number(r, line, key)
        problem = latlon_problem(v, 0.0) if key == "lat" else latlon_problem(0.0, v)
        if problem is not None:
            raise ValueError(f"{self.at(line, key)}: {problem}")
        return v


def _role(items: _Rows, tab: _Table, name: str) -> str | None:
    if not tab.has("role"):
        return None
    first = tab.text(items[0][1], "role").lower()
    for line, r in items:
        v = tab.text(r, "role").lower()
        if v not in ("reference", "query"):
            raise ValueError(f"{tab.at(line, 'role')}: must be 'reference' or 'query', got {v!r}")
        if v != first:
            raise ValueError(
                f"{tab.at(line, 'role')}: traversal {name!r} must have one role, got {v!r} "
                f"here and {first!r} on line {items[0][0]}"
            )
    return first


def _heading_column(items: _Rows, tab: _Table) -> np.ndarray | None:
    """Headings (rad, CCW from east) from the first heading column present, else None."""
    for key in ("heading", "heading_deg", "bearing_deg"):
        if not tab.has(key):
            continue
        v = np.array([tab.number(r, ln, key) for ln, r in items])
        if key == "heading":
            heading = v
        elif key == "heading_deg":
            heading = np.deg2rad(v)
        else:  # compass bearing: clockwise from north
            heading = np.deg2rad(90.0 - v)
        return np.arctan2(np.sin(heading), np.cos(heading))
    return None


def _gps_sigma_column(items: _Rows, tab: _Table) -> np.ndarray | None:
    """Stated GPS accuracies (metres > 0; an empty cell: NaN, unknown), else None."""
    if not tab.has("gps_sigma"):
        return None
    out = np.full(len(items), np.nan)
    for i, (ln, r) in enumerate(items):
        if not tab.text(r, "gps_sigma"):
            continue
        v = tab.number(r, ln, "gps_sigma")
        if not v > 0:
            raise ValueError(
                f"{tab.at(ln, 'gps_sigma')}: must be metres > 0 (or empty: unknown), got {v!r}"
            )
        out[i] = v
    return out


def _group_rows(body: list[list[str]], tab: _Table, stem: str) -> dict[str, _Rows]:
    """Traversal id -> its (line number, row) pairs, in file order."""
    groups: dict[str, _Rows] = {}
    n_cols = len(tab.names)
    for line, r in enumerate(body, start=2):
        if len(r) < n_cols:
            raise ValueError(f"{tab.src}:{line}: expected {n_cols} columns, got {len(r)}")
        name = tab.text(r, "traversal") if tab.has("traversal") else stem
        if not name:
            raise ValueError(f"{tab.at(line, 'traversal')}: empty traversal id")
        groups.setdefault(name, []).append((line, r))
    return groups


def _positions(items: _Rows, tab: _Table, frame: LocalFrame | None, name: str) -> np.ndarray:
    """(N, 2) x/y of the rows in file order: lat/lon mapped with the frame, else x/y."""
    if frame is not None:
        lat = np.array([tab.degrees(r, ln, "lat") for ln, r in items])
        lon = np.array([tab.degrees(r, ln, "lon") for ln, r in items])
        xy = frame.to_xy(lat, lon)
        frame.check_extent(xy, f"{tab.src}: traversal {name!r}")
        return xy
    return np.array([[tab.number(r, ln, "x"), tab.number(r, ln, "y")] for ln, r in items])


def _traversal(
    name: str,
    items: _Rows,
    tab: _Table,
    frame: LocalFrame | None,
    role: str | None,
    heading_baseline: float,
) -> ManifestTraversal:
    """One traversal of the manifest, rows sorted by time."""
    lines = [ln for ln, _ in items]
    t = np.array([tab.number(r, ln, "timestamp") for ln, r in items])
    order = np.argsort(t, kind="stable")
    if len(t) > 1 and np.any(np.diff(t[order]) <= 0):
        k = int(np.flatnonzero(np.diff(t[order]) <= 0)[0])
        raise ValueError(
            f"{tab.at(lines[order[k + 1]], 'timestamp')}: traversal {name!r}: timestamps must "
            f"be distinct, lines {lines[order[k]]} and {lines[order[k + 1]]} share "
            f"{float(t[order[k]])!r}"
        )
    xy = _positions(items, tab, frame, name)[order]
    heading = _heading_column(items, tab)
    sigma = _gps_sigma_column(items, tab)
    for i in order:
        if not tab.text(items[i][1], "path"):
            raise ValueError(f"{tab.at(lines[i], 'path')}: empty image path")
    paths = [tab.text(items[i][1], "path") for i in order]
    if heading is None:
        try:
            h = heading_from_track(xy, heading_baseline)
        except ValueError as exc:
            raise ValueError(
                f"{tab.src}: traversal {name!r} has no heading column and {exc}; "
                "add a 'heading' column"
            ) from None
        source = "track"
    else:
        h = heading[order]
        source = "manifest"
    conds = {tab.text(items[i][1], "condition") for i in order} if tab.has("condition") else set()
    cond = conds.pop() if len(conds) == 1 else ("unknown" if not conds else "mixed")
    return ManifestTraversal(
        name,
        cond or "unknown",
        role,
        paths,
        t[order],
        xy,
        h,
        source,
        gps_sigma=None if sigma is None else sigma[order],
    )


def read_manifest(
    csv_path: str | os.PathLike[str],
    image_root: str | os.PathLike[str] | None = None,
    frame: LocalFrame | None = None,
    heading_baseline: float = 2.0,
) -> Manifest:
    """Read a manifest CSV. ``image_root`` defaults to the CSV's folder. Latitudes/longitudes go
    to ``frame`` if given, else to a new frame at the first row of the first traversal whose
    role is ``reference`` (or the first row, without a role column). Errors name the file, the
    line, the column and the value; points farther than geodesy.SAFE_EXTENT_M from the origin
    give a FrameExtentWarning."""
    csv_path = Path(csv_path)
    src = str(csv_path)
    if not csv_path.is_file():
        raise FileNotFoundError(f"manifest not found: {csv_path}")
    with csv_path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{src}: empty manifest (a header row is required)")
    tab = _Table.parse(src, rows[0])
    body = rows[1:]
    if not body:
        raise ValueError(f"{src}: the manifest lists no images")
    missing = [k for k in ("path", "timestamp") if not tab.has(k)]
    geodetic = tab.has("lat", "lon")
    if not geodetic and not tab.has("x", "y"):
        missing.append("lat+lon or x+y")
    if missing:
        found = ", ".join(n.lower() for n in tab.names) or "none"
        raise ValueError(
            f"{src}: missing manifest column(s): {', '.join(missing)} (found: {found})"
        )
    groups = _group_rows(body, tab, csv_path.stem)
    roles = {name: _role(items, tab, name) for name, items in groups.items()}
    if geodetic and frame is None:
        first = next((n for n, rr in roles.items() if rr == "reference"), next(iter(groups)))
        line, r = groups[first][0]
        frame = LocalFrame(tab.degrees(r, line, "lat"), tab.degrees(r, line, "lon"))
    out = [
        _traversal(name, items, tab, frame if geodetic else None, roles[name], heading_baseline)
        for name, items in groups.items()
    ]
    root = Path(image_root) if image_root is not None else csv_path.parent
    return Manifest(root=root, traversals=out, frame=frame, source=src)


def write_manifest(
    csv_path: str | os.PathLike[str],
    traversals: list[ManifestTraversal],
    frame: LocalFrame | None = None,
) -> None:
    """Write traversals as a manifest CSV (lat/lon when a frame is given, else x/y), with a
    ``gps_sigma`` column (empty cells where unknown) when any traversal states accuracies."""
    from kse.io.atomic import atomic_write

    for tr in traversals:
        _check_gps_sigma(tr, str(csv_path))
    with atomic_write(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        pos = ["lat", "lon"] if frame is not None else ["x", "y"]
        with_role = all(tr.role is not None for tr in traversals)
        with_sigma = any(tr.gps_sigma is not None for tr in traversals)
        cols = ["path", "timestamp", *pos, "heading", "traversal", "condition"]
        cols += ["role"] if with_role else []
        w.writerow([*cols, "gps_sigma"] if with_sigma else cols)
        for tr in traversals:
            p = frame.to_latlon(tr.xy) if frame is not None else tr.xy
            sig = tr.gps_sigma if tr.gps_sigma is not None else np.full(len(tr), np.nan)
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
                        *([_sigma_cell(sig[i])] if with_sigma else []),
                    ]
                )


def _check_gps_sigma(tr: ManifestTraversal, where: str) -> None:
    if tr.gps_sigma is None:
        return
    sig = np.asarray(tr.gps_sigma, np.float64)
    if sig.shape != (len(tr),):
        raise ValueError(
            f"{where}: traversal {tr.name!r}: gps_sigma must have one value per image "
            f"({len(tr)},), got shape {sig.shape}"
        )
    bad = ~(np.isnan(sig) | (np.isfinite(sig) & (sig > 0)))
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{where}: traversal {tr.name!r}: gps_sigma of {tr.paths[k]} must be metres > 0 or "
            f"NaN (unknown), got {float(sig[k])!r}"
        )


def _sigma_cell(v: float) -> str:
    return repr(float(v)) if np.isfinite(v) else ""
