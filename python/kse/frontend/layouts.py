# SPDX-License-Identifier: Apache-2.0
"""Place-recognition dataset layouts read as a kse :class:`~kse.frontend.manifest.Manifest`
(docs/frontend.md, "Dataset layouts"), so ``kse index`` / ``kse match`` / ``kse localize`` take
them as they are:

- ``vpr``: the VPR benchmark layout of VPR-datasets-downloader / VPR-methods-evaluation
  ("VG" format): ``<root>/images/<split>/database/`` and ``queries/`` with image names
  ``@UTM_east@UTM_north@UTM_zone_number@UTM_zone_letter@lat@lon@pano_id@tile_num@heading@pitch@
  roll@height@timestamp@note@.jpg`` (fields after the northing may be empty);
- ``sls``: Mapillary Street-level Sequences, ``<city>/{database,query}/raw.csv`` (``key, lon,
  lat, ca, captured_at, pano``) and ``postprocessed.csv`` (``key, easting, northing, ..., night,
  view_direction``), images ``images/<key>.jpg``;
- ``dbstruct``: the ``dbStruct`` ``.mat`` files of NetVLAD's Pittsburgh 30k/250k and Tokyo 24/7
  (``whichSet, dbImageFns, utmDb, qImageFns, utmQ, numImages, numQueries, posDistThr,
  posDistSqThr, nonTrivPosDistSqThr``); the UTM zone is not in the file (``utm_zone``);
- ``exif``: a folder of photos with EXIF GPS (:mod:`kse.frontend.exif`), times optional (the
  file order at ``fps`` stands in), with each photo's stated GPS accuracy as ``gps_sigma``;
- ``csv``: the kse manifest (:func:`~kse.frontend.manifest.read_manifest`).

Database images become ``reference`` traversals, query images ``query`` traversals. UTM
positions go to latitude/longitude through pyproj (EPSG 326zz north / 327zz south of the
equator, from the zone number and its latitude band letter), then to the kse frame like the
manifest's.
"""

from __future__ import annotations

import csv
import datetime as _dt
import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kse.frontend.geodesy import LocalFrame, check_latlon
from kse.frontend.groups import Group, assemble
from kse.frontend.manifest import Manifest, read_manifest

__all__ = [
    "LAYOUTS",
    "detect_layout",
    "parse_utm_zone",
    "parse_vpr_name",
    "read_dbstruct",
    "read_layout",
    "read_sls",
    "read_vpr",
    "utm_epsg",
    "utm_to_latlon",
]

LAYOUTS = ("auto", "csv", "vpr", "sls", "dbstruct", "exif")
VPR_SUFFIXES = (".jpg", ".jpeg", ".png")
_BANDS = "CDEFGHJKLMNPQRSTUVWX"  # UTM latitude bands, 8 degrees each from 80 S (X: 72-84 N)


# -- UTM ---------------------------------------------------------------------------------------


def _band_range(letter: str) -> tuple[float, float]:
    k = _BANDS.index(letter)
    lo = -80.0 + 8.0 * k
    return lo, (84.0 if letter == "X" else lo + 8.0)


def parse_utm_zone(text: str, where: str = "--utm-zone") -> tuple[int, str]:
    """``'17T'`` (or ``'17 T'``, ``'54s'``) -> (17, 'T'): the zone number 1..60 and the latitude
    band letter C..X (without I and O). ValueError naming ``where`` otherwise."""
    s = str(text).strip().upper().replace(" ", "")
    num, letter = s[:-1], s[-1:]
    if not (num.isdigit() and 1 <= int(num) <= 60 and letter and letter in _BANDS):
        raise ValueError(
            f"{where}: a UTM zone is its number 1..60 and its latitude band letter C..X "
            f"(not I, O), e.g. 17T for Pittsburgh or 54S for Tokyo, got {text!r}"
        )
    return int(num), letter


def utm_epsg(zone: int, letter: str) -> int:
    """EPSG code of WGS84 / UTM zone ``zone`` on the hemisphere of band ``letter`` (N..X north:
    326zz, C..M south: 327zz)."""
    return (32600 if letter >= "N" else 32700) + int(zone)


@functools.lru_cache(maxsize=32)
def _utm_transformer(epsg: int) -> Any:
    from pyproj import Transformer

    return Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)


def utm_to_latlon(
    easting: Any, northing: Any, zone: int, letter: str, where: str = "UTM"
) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 latitudes, longitudes (degrees) of UTM eastings/northings (metres) in one zone.
    Points whose latitude falls outside the band of ``letter`` (by more than half a degree) are
    a ValueError naming ``where``: the letter is the latitude band, not N/S for the hemisphere."""
    e = np.asarray(easting, np.float64).ravel()
    n = np.asarray(northing, np.float64).ravel()
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(n))):
        raise ValueError(f"{where}: UTM easting and northing must be finite numbers")
    lon, lat = _utm_transformer(utm_epsg(zone, letter)).transform(e, n)
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    lo, hi = _band_range(letter)
    out = ~((lat >= lo - 0.5) & (lat <= hi + 0.5))
    if np.any(out):
        k = int(np.flatnonzero(out)[0])
        raise ValueError(
            f"{where}: UTM ({e[k]!r}, {n[k]!r}) in zone {zone}{letter} lies at latitude "
            f"{float(lat[k]):.3f}, outside band {letter} ({lo:g}..{hi:g} degrees): the letter "
            "is the latitude band (e.g. 17T, 54S), not N/S for the hemisphere"
        )
    return check_latlon(lat, lon, where)


# -- VPR (VG format) ---------------------------------------------------------------------------


def _float_field(v: str) -> float | None:
    try:
        x = float(v)
    except ValueError:
        return None
    return x if np.isfinite(x) else None


def _vpr_time(stamp: str) -> float | None:
    """Seconds (UTC) of a full ``YYYYMMDD_hhmmss`` stamp; None for an empty or partial one."""
    try:
        d = _dt.datetime.strptime(stamp, "%Y%m%d_%H%M%S")
    except ValueError:
        return None
    return d.replace(tzinfo=_dt.UTC).timestamp()


def parse_vpr_name(name: str) -> dict[str, Any]:
    """The fields of a VG-format image name ``@east@north@zone@letter@lat@lon@pano_id@tile@
    heading@pitch@roll@height@timestamp@note@.ext``: ``east``, ``north`` (metres), ``zone``
    (int or None), ``letter``, ``lat``, ``lon`` (None when empty), ``heading`` (degrees or
    None), ``time`` (seconds or None). ValueError when the name has no UTM easting/northing."""
    base = Path(name).name
    f = base.split("@")
    if len(f) < 4 or f[0] != "":
        raise ValueError(f"not a VPR image name '@UTM_east@UTM_north@...@.jpg': {name}")
    data = f[1:-1] + [""] * 14  # the last field is the extension
    east, north = _float_field(data[0]), _float_field(data[1])
    if east is None or north is None:
        raise ValueError(f"VPR image name without a UTM easting/northing: {name}")
    zone = int(data[2]) if data[2].isdigit() and 1 <= int(data[2]) <= 60 else None
    letter = data[3].upper() if len(data[3]) == 1 and data[3].upper() in _BANDS else None
    return {
        "east": east,
        "north": north,
        "zone": zone if letter is not None else None,
        "letter": letter if zone is not None else None,
        "lat": _float_field(data[4]),
        "lon": _float_field(data[5]),
        "heading": _float_field(data[8]),
        "time": _vpr_time(data[12]),
    }


def _vpr_positions(fields: list[dict[str, Any]], paths: list[str], where: str) -> np.ndarray:
    """(N, 2) lat/lon: from the UTM fields (1 cm) where the zone is named, else from the name's
    lat/lon (5 decimals, about 1 m); the two must agree within 10 m where both are given."""
    out = np.full((len(fields), 2), np.nan)
    by_zone: dict[tuple[int, str], list[int]] = {}
    for i, f in enumerate(fields):
        if f["zone"] is not None:
            by_zone.setdefault((f["zone"], f["letter"]), []).append(i)
        elif f["lat"] is not None and f["lon"] is not None:
            out[i] = f["lat"], f["lon"]
        else:
            raise ValueError(
                f"{where}: {paths[i]}: neither a UTM zone nor lat/lon in the name: its UTM "
                "easting/northing cannot be placed"
            )
    for (zone, letter), rows in by_zone.items():
        e = [fields[i]["east"] for i in rows]
        n = [fields[i]["north"] for i in rows]
        la, lo = utm_to_latlon(e, n, zone, letter, f"{where}: {paths[rows[0]]}")
        out[rows, 0], out[rows, 1] = la, lo
    from pyproj import Geod

    both = [i for i, f in enumerate(fields) if f["zone"] is not None and f["lat"] is not None]
    if both:
        named = np.array([[fields[i]["lat"], fields[i]["lon"]] for i in both])
        check_latlon(named[:, 0], named[:, 1], where)
        _, _, d = Geod(ellps="WGS84").inv(out[both, 1], out[both, 0], named[:, 1], named[:, 0])
        bad = np.flatnonzero(np.asarray(d) > 10.0)
        if len(bad):
            i = both[int(bad[0])]
            raise ValueError(
                f"{where}: {paths[i]}: its UTM position (zone {fields[i]['zone']}"
                f"{fields[i]['letter']}) and its lat/lon are {float(np.asarray(d)[bad[0]]):.0f} m "
                "apart (more than 10 m): a wrong zone or a corrupt name"
            )
    return out


def _vpr_folder_images(folder: Path) -> list[str]:
    """Image files under ``folder`` (recursive, sorted), relative to it; or the list in
    ``<folder>_images_paths.txt`` when that file exists (VPR-methods-evaluation's shortcut)."""
    listing = folder.parent / f"{folder.name}_images_paths.txt"
    if listing.is_file():
        return [s.strip() for s in listing.read_text().splitlines() if s.strip()]
    return sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in VPR_SUFFIXES
    )


def _vpr_group(folder: Path, root: Path, name: str, role: str) -> Group:
    rel = _vpr_folder_images(folder)
    if not rel:
        raise ValueError(f"{folder}: no images ({', '.join(VPR_SUFFIXES)})")
    fields, paths, bad = [], [], []
    for r in rel:
        p = str((folder / r).relative_to(root))
        try:
            fields.append(parse_vpr_name(r))
            paths.append(p)
        except ValueError:
            bad.append(p)
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise ValueError(
            f"{folder}: {len(bad)} image name(s) without '@UTM_east@UTM_north@...': "
            f"{', '.join(bad[:5])}{more}"
        )
    ll = _vpr_positions(fields, paths, str(folder))
    times = [f["time"] for f in fields]
    t = np.array(times, np.float64) if all(v is not None for v in times) else None
    if t is not None and len(np.unique(t)) != len(t):
        t = None  # stamps to the second that repeat: the listing order instead
    hd = [f["heading"] for f in fields]
    heading = None
    if all(h is not None for h in hd):  # compass degrees -> radians CCW from east
        heading = np.deg2rad(90.0 - np.array(hd, np.float64))
    return Group(name, role, "unknown", paths, ll[:, 0], ll[:, 1], t, heading)


def _vpr_split_folder(path: Path, split: str | None) -> Path:
    """The folder holding ``database/`` and ``queries/``: ``path`` itself, or
    ``path/images/<split>`` (the only split there, or ``test``)."""
    if (path / "database").is_dir() or (path / "queries").is_dir():
        return path
    images = path / "images"
    if not images.is_dir():
        raise ValueError(
            f"{path}: not a VPR dataset folder (expected database/ and queries/, or "
            "images/<split>/database/)"
        )
    splits = sorted(p.name for p in images.iterdir() if (p / "database").is_dir())
    if split is None:
        split = splits[0] if len(splits) == 1 else "test"
    if split not in splits:
        raise ValueError(
            f"{path}: no split {split!r} with a database/ folder under images/ "
            f"(found: {', '.join(splits) or 'none'}); choose one with --vpr-split"
        )
    return images / split


def read_vpr(
    path: str | os.PathLike[str], split: str | None = None, frame: LocalFrame | None = None
) -> Manifest:
    """The VPR benchmark layout: ``database/`` -> a reference traversal, ``queries/`` -> a query
    traversal, named ``<dataset>_<split>_database`` / ``..._queries`` (``<folder>_database``
    for a folder holding database/ and queries/ itself); the image root is the
    split's folder. Times from the names' ``YYYYMMDD_hhmmss`` field when every image has a
    distinct one, else the listing order (0, 1, 2, ... s); headings from the names' heading
    field (compass degrees) when every image has one."""
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"VPR dataset folder not found: {p}")
    folder = _vpr_split_folder(p, split)
    images = folder.parent.name == "images"
    stem = f"{folder.parent.parent.name}_{folder.name}" if images else folder.name
    groups = [
        _vpr_group(folder / sub, folder, f"{stem}_{sub}", role)
        for sub, role in (("database", "reference"), ("queries", "query"))
        if (folder / sub).is_dir()
    ]
    return assemble(groups, folder, str(folder), frame, {"layout": "vpr"})


# -- Mapillary SLS -----------------------------------------------------------------------------


def _read_csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty csv (a header row is required)")
    return [h.strip().lower() for h in rows[0]], rows[1:]


def _column(path: Path, header: list[str], rows: list[list[str]], name: str) -> list[str]:
    c = header.index(name)
    out = []
    for ln, r in enumerate(rows, start=2):
        if len(r) <= c:
            raise ValueError(f"{path}:{ln}: expected {len(header)} columns, got {len(r)}")
        out.append(r[c].strip())
    return out


def _numbers(path: Path, header: list[str], rows: list[list[str]], name: str) -> np.ndarray:
    vals = _column(path, header, rows, name)
    out = np.empty(len(vals))
    for i, v in enumerate(vals):
        x = _float_field(v)
        if x is None:
            raise ValueError(
                f"{path}:{i + 2}: column {header.index(name) + 1} {name!r}: must be a finite "
                f"number, got {v!r}"
            )
        out[i] = x
    return out


def _sls_time(path: Path, line: int, v: str) -> float:
    """captured_at: Unix time in milliseconds (Mapillary's, >= 1e11), seconds, or ISO 8601."""
    x = _float_field(v)
    if x is not None:
        return x / 1000.0 if abs(x) >= 1e11 else x
    try:
        d = _dt.datetime.fromisoformat(v)
    except ValueError:
        raise ValueError(
            f"{path}:{line}: column 'captured_at': must be a Unix time (ms or s) or an ISO 8601 "
            f"date-time, got {v!r}"
        ) from None
    return (d if d.tzinfo else d.replace(tzinfo=_dt.UTC)).timestamp()


def _truthy(v: str) -> bool:
    return v.strip().lower() in ("true", "1", "yes")


@dataclass
class _SlsTable:
    keys: list[str]
    cols: dict[str, list[str]]
    header: list[str]
    rows: list[list[str]]
    path: Path


def _sls_table(path: Path) -> _SlsTable | None:
    if not path.is_file():
        return None
    header, rows = _read_csv_rows(path)
    if "key" not in header:
        raise ValueError(f"{path}: missing column 'key' (found: {', '.join(header)})")
    keys = _column(path, header, rows, "key")
    cols = {h: _column(path, header, rows, h) for h in header if h}
    return _SlsTable(keys, cols, header, rows, path)


def _sls_latlon(
    raw: _SlsTable | None, post: _SlsTable | None, keys: list[str], utm_zone: str | None
) -> np.ndarray:
    """(N, 2) lat/lon of ``keys``: raw.csv's lat/lon, else postprocessed.csv's UTM."""
    if raw is not None and "lat" in raw.header and "lon" in raw.header:
        at = {k: i for i, k in enumerate(raw.keys)}
        lat = _numbers(raw.path, raw.header, raw.rows, "lat")
        lon = _numbers(raw.path, raw.header, raw.rows, "lon")
        rows = [at[k] for k in keys]
        return np.stack([lat[rows], lon[rows]], axis=1)
    if post is None or not {"easting", "northing"} <= set(post.header):
        tab = raw if raw is not None else post
        src = tab.path if tab is not None else "?"
        raise ValueError(
            f"{src}: no positions (raw.csv lat, lon or postprocessed.csv easting, northing)"
        )
    if utm_zone is None:
        raise ValueError(
            f"{post.path}: UTM easting/northing without lat/lon: give the zone (--utm-zone, "
            "e.g. 32T for Zurich)"
        )
    zone, letter = parse_utm_zone(utm_zone)
    at = {k: i for i, k in enumerate(post.keys)}
    rows = [at[k] for k in keys]
    e = _numbers(post.path, post.header, post.rows, "easting")[rows]
    n = _numbers(post.path, post.header, post.rows, "northing")[rows]
    la, lo = utm_to_latlon(e, n, zone, letter, str(post.path))
    return np.stack([la, lo], axis=1)


def _sls_group(folder: Path, root: Path, name: str, role: str, utm_zone: str | None) -> Group:
    raw = _sls_table(folder / "raw.csv")
    post = _sls_table(folder / "postprocessed.csv")
    base = raw if raw is not None else post
    assert base is not None
    keep = [
        i
        for i in range(len(base.keys))
        if not (raw is not None and "pano" in raw.cols and _truthy(raw.cols["pano"][i]))
    ]  # panoramas are left out, as MSLS's own loader does
    keys = [base.keys[i] for i in keep]
    for tab in (raw, post):
        if tab is not None and not set(keys) <= set(tab.keys):
            missing = sorted(set(keys) - set(tab.keys))[:5]
            raise ValueError(f"{tab.path}: no row for key(s) {', '.join(missing)}")
    ll = _sls_latlon(raw, post, keys, utm_zone)
    t = heading = None
    if raw is not None:
        at = {k: i for i, k in enumerate(raw.keys)}
        if "captured_at" in raw.cols:
            cap = raw.cols["captured_at"]
            t = np.array([_sls_time(raw.path, at[k] + 2, cap[at[k]]) for k in keys])
        if "ca" in raw.cols:  # compass angle: degrees clockwise from north
            ca = _numbers(raw.path, raw.header, raw.rows, "ca")
            heading = np.deg2rad(90.0 - ca[[at[k] for k in keys]])
    cond = "unknown"
    if post is not None and "night" in post.cols:
        at = {k: i for i, k in enumerate(post.keys)}
        night = {_truthy(post.cols["night"][at[k]]) for k in keys}
        cond = "mixed" if len(night) > 1 else ("night" if night == {True} else "day")
    paths = [str((folder / "images" / f"{k}.jpg").relative_to(root)) for k in keys]
    return Group(name, role, cond, paths, ll[:, 0], ll[:, 1], t, heading)


def _sls_folders(p: Path) -> list[tuple[Path, str]]:
    """(folder with raw.csv / postprocessed.csv, city) under ``p``: p itself, p's database/ and
    query/, or those of each city folder in p."""

    def has_csv(d: Path) -> bool:
        return (d / "raw.csv").is_file() or (d / "postprocessed.csv").is_file()

    if has_csv(p):
        return [(p, p.parent.name)]
    subs = [p / s for s in ("database", "query") if has_csv(p / s)]
    if subs:
        return [(s, p.name) for s in subs]
    return [
        (c / s, c.name)
        for c in sorted(q for q in p.iterdir() if q.is_dir())
        for s in ("database", "query")
        if has_csv(c / s)
    ]


def read_sls(
    path: str | os.PathLike[str], utm_zone: str | None = None, frame: LocalFrame | None = None
) -> Manifest:
    """Mapillary SLS: a city folder (``database/`` and ``query/``), a folder of cities, or one
    ``database``/``query`` folder. Each becomes a traversal ``<city>_database`` (reference) or
    ``<city>_query`` (query) with positions from raw.csv's lat/lon (else postprocessed.csv's
    easting/northing in ``utm_zone``), times from ``captured_at``, headings from the compass
    angle ``ca`` and the condition from ``night``; panoramas (``pano`` True) are left out."""
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not p.is_dir():
        raise FileNotFoundError(f"Mapillary SLS folder not found: {p}")
    folders = _sls_folders(p)
    if not folders:
        raise ValueError(f"{p}: no Mapillary SLS raw.csv / postprocessed.csv found")
    groups = []
    for folder, city in folders:
        role = "query" if folder.name == "query" else "reference"
        groups.append(_sls_group(folder, p, f"{city}_{folder.name}", role, utm_zone))
    return assemble(groups, p, str(p), frame, {"layout": "sls"})


# -- NetVLAD dbStruct (.mat) ---------------------------------------------------------------------


def _mat_field(s: Any, name: str, path: Path) -> Any:
    names = s.dtype.names or ()
    if name not in names:
        raise ValueError(f"{path}: dbStruct has no field {name!r} (fields: {', '.join(names)})")
    return s[name]


def _mat_strings(v: Any) -> list[str]:
    """A MATLAB cell array of strings (loadmat's nested object arrays) as a list."""
    out = []
    for item in np.asarray(v, dtype=object).ravel():
        while isinstance(item, np.ndarray):
            item = item.ravel()[0] if item.size else ""
        out.append(str(item))
    return out


def _mat_utm(v: Any, n: int, field: str, path: Path) -> np.ndarray:
    a = np.asarray(v, np.float64)
    a = a.reshape(a.shape[0], -1) if a.ndim != 2 else a
    if a.shape == (2, n):
        a = a.T
    if a.shape != (n, 2):
        raise ValueError(f"{path}: dbStruct {field} must be (2, {n}), got {np.shape(v)}")
    return a


def _resolve_mat_path(root: Path, rel: str, query: bool) -> str:
    """The image as it lies under root: listed ``.jpg`` also as ``.png`` (Tokyo 24/7's database
    is shipped as PNG), and queries also under ``queries_real/`` (Pittsburgh's)."""
    cands = [rel, str(Path(rel).with_suffix(".png"))]
    if query:
        cands += [str(Path("queries_real") / c) for c in cands]
    return next((c for c in cands if (root / c).is_file()), rel)


def read_dbstruct(
    path: str | os.PathLike[str],
    utm_zone: str | None,
    images: str | os.PathLike[str] | None = None,
    frame: LocalFrame | None = None,
) -> Manifest:
    """A NetVLAD ``dbStruct`` .mat (Pittsburgh, Tokyo 24/7): ``dbImageFns``/``utmDb`` -> the
    reference traversal ``<whichSet>_db``, ``qImageFns``/``utmQ`` -> the query traversal
    ``<whichSet>_q``; paths relative to ``images`` (default: the .mat's folder). The file has
    no UTM zone and no times: ``utm_zone`` is required (17T Pittsburgh, 54S Tokyo) and the
    listing order stands in for time."""
    from scipy.io import loadmat

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"dbStruct .mat not found: {p}")
    if utm_zone is None:
        raise ValueError(
            f"{p}: a dbStruct holds UTM positions without their zone: give --utm-zone "
            "(17T for Pittsburgh, 54S for Tokyo)"
        )
    zone, letter = parse_utm_zone(utm_zone)
    try:
        mat = loadmat(str(p))
    except Exception as exc:  # scipy raises ValueError / MatReadError / OSError variants
        raise ValueError(f"{p}: not a readable MATLAB file ({exc})") from None
    if "dbStruct" not in mat:
        raise ValueError(f"{p}: no variable 'dbStruct' (found: {', '.join(sorted(mat))})")
    s = np.asarray(mat["dbStruct"]).ravel()[0]
    which = _mat_strings(_mat_field(s, "whichSet", p))
    which_set = which[0] if which and which[0] else p.stem
    root = Path(images) if images is not None else p.parent
    groups = []
    for fns, utm, suffix, role in (
        ("dbImageFns", "utmDb", "db", "reference"),
        ("qImageFns", "utmQ", "q", "query"),
    ):
        names = _mat_strings(_mat_field(s, fns, p))
        if not names:
            continue
        xy = _mat_utm(_mat_field(s, utm, p), len(names), utm, p)
        la, lo = utm_to_latlon(xy[:, 0], xy[:, 1], zone, letter, f"{p}: {utm}")
        paths = [_resolve_mat_path(root, n, role == "query") for n in names]
        groups.append(Group(f"{which_set}_{suffix}", role, "unknown", paths, la, lo))
    return assemble(groups, root, str(p), frame, {"layout": "dbstruct"})


# -- detection and the one entry point ---------------------------------------------------------


def detect_layout(path: str | os.PathLike[str]) -> str:
    """The layout of ``path``: a ``.mat`` file -> dbstruct; a ``.csv`` with a ``key`` column and
    no ``path`` column -> sls; another file -> csv; a folder with raw.csv / postprocessed.csv
    (itself, in database/ or query/, or in a city's) -> sls; with database/ or queries/ or
    images/<split>/database/ -> vpr; else a folder of photos -> exif."""
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() == ".mat":
            return "dbstruct"
        if p.suffix.lower() == ".csv":
            with p.open(newline="") as fh:
                header = [h.strip().lower() for h in next(csv.reader(fh), [])]
            if "key" in header and "path" not in header:
                return "sls"
        return "csv"
    if not p.is_dir():
        raise FileNotFoundError(f"manifest not found: {p}")
    if _sls_folders(p):
        return "sls"
    if (p / "database").is_dir() or (p / "queries").is_dir():
        return "vpr"
    images = p / "images"
    if images.is_dir() and any((s / "database").is_dir() for s in images.iterdir()):
        return "vpr"
    return "exif"


def read_layout(
    path: str | os.PathLike[str],
    layout: str = "auto",
    images: str | os.PathLike[str] | None = None,
    frame: LocalFrame | None = None,
    utm_zone: str | None = None,
    split: str | None = None,
    *,
    fps: float | None = None,
) -> Manifest:
    """Any supported input as a Manifest (module doc). ``images`` is the image root of the
    ``csv`` and ``dbstruct`` layouts; the folder layouts hold their images themselves. ``fps``:
    the frame rate at which the file order stands in for the time of ``exif`` photos without
    capture times (default ``kse.frontend.exif.DEFAULT_FPS``); the other layouts ignore it."""
    if layout not in LAYOUTS:
        raise ValueError(f"--layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    kind = detect_layout(path) if layout == "auto" else layout
    if kind == "csv":
        return read_manifest(path, images, frame=frame)
    if kind == "dbstruct":
        return read_dbstruct(path, utm_zone, images, frame)
    if images is not None:
        raise ValueError(
            f"--images is not used with the {kind} layout: its images are under {path}"
        )
    if kind == "vpr":
        return read_vpr(path, split, frame)
    if kind == "sls":
        return read_sls(path, utm_zone, frame)
    from kse.frontend.exif import read_exif_folder

    return read_exif_folder(path, frame, fps=fps)
