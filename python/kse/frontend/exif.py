# SPDX-License-Identifier: Apache-2.0
"""A folder of photos with EXIF GPS (phone photos, dash cams) as a kse Manifest, with Pillow.

Per photo (``PIL.Image.getexif()``):

- **position**: the GPS IFD (0x8825) ``GPSLatitude``/``GPSLatitudeRef`` and
  ``GPSLongitude``/``GPSLongitudeRef`` (degrees, minutes, seconds as rationals); a photo
  without them, with ``GPSStatus`` 'V' (void) or at exactly (0, 0) has **no GPS**;
- **time**: ``DateTimeOriginal`` (Exif IFD 0x8769, local time ``YYYY:MM:DD HH:MM:SS``) plus
  ``SubSecTimeOriginal`` (fraction digits) and, when present, ``OffsetTimeOriginal``
  (``+HH:MM``, making it UTC); without an offset the local time is taken as UTC (differences
  within a drive are right; a daylight-saving change inside it is not). Without
  ``DateTimeOriginal``: ``GPSDateStamp`` + ``GPSTimeStamp`` (UTC). Without either: Mapillary's
  ``MAPCaptureTime`` (below). None of them: **no time**;
- **heading**: ``GPSImgDirection`` (degrees clockwise from north) when its reference
  ``GPSImgDirectionRef`` is 'T' (true north) or absent, else Mapillary's
  ``MAPCompassHeading.TrueHeading``, for every photo of a traversal; else the direction of
  travel of the GPS track (a magnetic direction, 'M' or ``MagneticHeading``, would need the
  declination, which kse does not model);
- **GPS accuracy** (``gps_sigma``, metres): ``GPSHPositioningError`` (GPS IFD tag 31), else
  Mapillary's ``MAPGPSAccuracyMeters``; taken as the standard deviation of each horizontal
  coordinate (neither standard names the statistic). A stated value that is not a finite number
  > 0 is a ValueError naming the photo; a 0/0 rational (EXIF's "unknown") is not stated.

**Mapillary** (mapillary_tools) writes a JSON object into ``ImageDescription`` (IFD0 0x010E):
``MAPCaptureTime`` ``"YYYY_MM_DD_HH_MM_SS_mmm"`` (UTC, milliseconds), ``MAPCompassHeading``
``{"TrueHeading": deg, "MagneticHeading": deg}`` and ``MAPGPSAccuracyMeters``. A description
that is not a JSON object is an ordinary caption and ignored; a Mapillary field that is used
and malformed is a ValueError naming the photo, the field and its format.

**Traversals.** The photos directly in the folder form one traversal named after it; each
sub-folder holding photos is a traversal of its own (named by its path, ``/`` as ``_``). Photos
without GPS are **left out and listed** (:class:`ExifGpsWarning`), never placed by guessing.
When every photo of a traversal that has GPS also has a time, the photos are in time order.
When none has a time, the **file order** (sorted by name, as ``kse localize --images`` takes a
folder) at ``fps`` frames per second stands in for time, and an :class:`ExifTimeWarning` says
so: references need no time, queries get their time steps from ``fps``. When only some have a
time, those without are left out and listed (their place in time is unknown). A traversal
without a photo with GPS is a ValueError listing the photos. Roles are not set: ``kse index``
takes them as references, ``kse match`` / ``kse localize`` as queries.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kse.frontend.geodesy import LocalFrame
from kse.frontend.groups import Group, assemble
from kse.frontend.manifest import Manifest

__all__ = [
    "DEFAULT_FPS",
    "EXIF_SUFFIXES",
    "ExifGpsWarning",
    "ExifTimeWarning",
    "PhotoTags",
    "read_exif",
    "read_exif_folder",
]

EXIF_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".png", ".webp")
DEFAULT_FPS = 10.0  # the frame rate of photos without times, as kse localize's --fps default
GPS_IFD, EXIF_IFD = 0x8825, 0x8769
_LAT_REF, _LAT, _LON_REF, _LON, _TIME, _STATUS = 1, 2, 3, 4, 7, 9
_DIR_REF, _DIR, _DATE, _H_ERROR = 16, 17, 29, 31
_IMAGE_DESCRIPTION = 0x010E
_DATETIME_ORIGINAL, _OFFSET_ORIGINAL, _SUBSEC_ORIGINAL = 0x9003, 0x9011, 0x9291
_MAP_TIME_FORMAT = "YYYY_MM_DD_HH_MM_SS_mmm (UTC)"


class ExifGpsWarning(UserWarning):
    """Photos left out of a traversal: no GPS position, or no time among photos with times."""


class ExifTimeWarning(UserWarning):
    """A traversal whose photos have no capture time: the file order at ``fps`` stands in."""


@dataclass
class PhotoTags:
    """What kse reads from one photo's EXIF (None where absent)."""

    lat: float | None
    lon: float | None
    t: float | None  # seconds since the Unix epoch (UTC, see the module doc)
    bearing_deg: float | None  # true north, clockwise: GPSImgDirection or MAPCompassHeading
    time_source: str  # "DateTimeOriginal" | "GPS" | "Mapillary" | "none"
    gps_sigma: float | None = None  # metres: GPSHPositioningError or MAPGPSAccuracyMeters
    bearing_source: str = "none"  # "GPSImgDirection" | "Mapillary" | "none"
    sigma_source: str = "none"  # "GPSHPositioningError" | "Mapillary" | "none"


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        v = v.decode("ascii", "replace")
    return str(v).strip().strip("\x00").strip()


def _dms(v: Any) -> float | None:
    """Degrees from EXIF's (degrees, minutes, seconds) rationals (or a single value)."""
    try:
        parts = [float(x) for x in (v if isinstance(v, (tuple, list)) else (v,))]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    if not parts or len(parts) > 3 or not all(np.isfinite(parts)):
        return None
    return sum(p / 60.0**k for k, p in enumerate(parts))


def _gps_position(gps: Any) -> tuple[float | None, float | None]:
    if _text(gps.get(_STATUS, "A")).upper() == "V":
        return None, None
    lat, lon = _dms(gps.get(_LAT)), _dms(gps.get(_LON))
    if lat is None or lon is None:
        return None, None
    if _text(gps.get(_LAT_REF, "N")).upper() == "S":
        lat = -lat
    if _text(gps.get(_LON_REF, "E")).upper() == "W":
        lon = -lon
    if lat == 0.0 and lon == 0.0:  # a camera without a fix writing zeros
        return None, None
    return lat, lon


def _offset(text: str) -> _dt.timezone | None:
    s = text.strip()
    if len(s) == 6 and s[0] in "+-" and s[3] == ":" and s[1:3].isdigit() and s[4:].isdigit():
        d = _dt.timedelta(hours=int(s[1:3]), minutes=int(s[4:]))
        return _dt.timezone(-d if s[0] == "-" else d)
    return None


def _original_time(sub: Any) -> float | None:
    text = _text(sub.get(_DATETIME_ORIGINAL, ""))
    try:
        d = _dt.datetime.strptime(text, "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    frac = _text(sub.get(_SUBSEC_ORIGINAL, ""))
    tz = _offset(_text(sub.get(_OFFSET_ORIGINAL, ""))) or _dt.UTC
    t = d.replace(tzinfo=tz).timestamp()
    return t + (float("0." + frac) if frac.isdigit() else 0.0)


def _gps_time(gps: Any) -> float | None:
    date, hms = _text(gps.get(_DATE, "")), gps.get(_TIME)
    try:
        d = _dt.datetime.strptime(date, "%Y:%m:%d").replace(tzinfo=_dt.UTC)
        h, m, s = (float(x) for x in hms)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return d.timestamp() + 3600.0 * h + 60.0 * m + s


def _gps_h_error(gps: Any, path: Any) -> float | None:
    """GPSHPositioningError in metres; None when absent or 0/0 (EXIF's unknown)."""
    if _H_ERROR not in gps:
        return None
    raw = gps.get(_H_ERROR)
    try:
        v = float(raw[0] if isinstance(raw, (tuple, list)) and len(raw) == 1 else raw)
    except (TypeError, ValueError, ZeroDivisionError):
        v = float("inf")  # not a number: reported below
    if np.isnan(v):
        return None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(
            f"{path}: EXIF GPSHPositioningError: must be a finite number of metres > 0, got {raw!r}"
        )
    return v


# -- Mapillary's ImageDescription JSON ---------------------------------------------------------


def _mapillary(exif: Any) -> dict[str, Any]:
    """The Mapillary fields of ImageDescription ({} for a caption or no description)."""
    text = _text(exif.get(_IMAGE_DESCRIPTION, ""))
    if not text.startswith("{"):
        return {}
    try:
        d = json.loads(text)
    except (ValueError, RecursionError):  # a caption that starts with "{", a nesting bomb
        return {}
    if not isinstance(d, dict):
        return {}
    return {k: v for k, v in d.items() if isinstance(k, str) and k.startswith("MAP")}


def _number(v: Any) -> float | None:
    """A finite JSON number (not a bool), else None."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        x = float(v)
    except OverflowError:  # an integer beyond float range
        return None
    return x if np.isfinite(x) else None


def _map_time(mp: dict[str, Any], path: Any) -> float | None:
    if "MAPCaptureTime" not in mp:
        return None
    v = mp["MAPCaptureTime"]
    parts = v.split("_") if isinstance(v, str) else []
    ok = len(parts) in (6, 7) and all(p.isdigit() for p in parts)
    ok = ok and [len(p) for p in parts[:6]] == [4, 2, 2, 2, 2, 2]
    ok = ok and (len(parts) == 6 or len(parts[6]) == 3)
    d = None
    if ok:
        try:
            y, mo, da, h, mi, se = (int(p) for p in parts[:6])
            d = _dt.datetime(y, mo, da, h, mi, se, tzinfo=_dt.UTC)
        except ValueError:  # a month 13, a 31 April, ...
            d = None
    if d is None:
        raise ValueError(
            f"{path}: ImageDescription MAPCaptureTime: must be {_MAP_TIME_FORMAT}, got {v!r}"
        )
    ms = int(parts[6]) if len(parts) == 7 else 0
    return d.timestamp() + ms / 1000.0


def _map_bearing(mp: dict[str, Any], path: Any) -> float | None:
    if "MAPCompassHeading" not in mp:
        return None
    v = mp["MAPCompassHeading"]
    if not isinstance(v, dict):
        raise ValueError(
            f"{path}: ImageDescription MAPCompassHeading: must be an object "
            f'{{"TrueHeading": degrees, "MagneticHeading": degrees}}, got {v!r}'
        )
    if "TrueHeading" not in v:
        return None  # only a magnetic heading: kse models no declination
    b = _number(v["TrueHeading"])
    if b is None:
        raise ValueError(
            f"{path}: ImageDescription MAPCompassHeading.TrueHeading: must be a finite number "
            f"of degrees clockwise from true north, got {v['TrueHeading']!r}"
        )
    return b


def _map_accuracy(mp: dict[str, Any], path: Any) -> float | None:
    if "MAPGPSAccuracyMeters" not in mp:
        return None
    v = mp["MAPGPSAccuracyMeters"]
    x = _number(v)
    if x is None or not x > 0:
        raise ValueError(
            f"{path}: ImageDescription MAPGPSAccuracyMeters: must be a finite number of "
            f"metres > 0, got {v!r}"
        )
    return x


def read_exif(path: str | os.PathLike[str]) -> PhotoTags:
    """The GPS position, time, image direction and GPS accuracy of one photo (module doc)."""
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError:  # pragma: no cover - matplotlib brings Pillow along
        raise ImportError(
            "reading EXIF GPS needs Pillow: pip install 'kse[exif]' (or pillow)"
        ) from None
    try:
        with Image.open(path) as im:
            exif = im.getexif()
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not an image Pillow can read ({exc})") from None
    gps, sub = exif.get_ifd(GPS_IFD), exif.get_ifd(EXIF_IFD)
    mp = _mapillary(exif)
    lat, lon = _gps_position(gps)
    t, source = _original_time(sub), "DateTimeOriginal"
    if t is None:
        t, source = _gps_time(gps), "GPS"
    if t is None:
        t, source = _map_time(mp, path), "Mapillary"
    bearing, b_source = None, "GPSImgDirection"
    if _text(gps.get(_DIR_REF, "T")).upper() == "T":
        bearing = _dms(gps.get(_DIR)) if _DIR in gps else None
    if bearing is None:
        bearing, b_source = _map_bearing(mp, path), "Mapillary"
    sigma, s_source = _gps_h_error(gps, path), "GPSHPositioningError"
    if sigma is None:
        sigma, s_source = _map_accuracy(mp, path), "Mapillary"
    return PhotoTags(
        lat,
        lon,
        t,
        bearing,
        source if t is not None else "none",
        gps_sigma=sigma,
        bearing_source=b_source if bearing is not None else "none",
        sigma_source=s_source if sigma is not None else "none",
    )


# -- a folder ----------------------------------------------------------------------------------


def _listing(names: list[str], limit: int = 10) -> str:
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _group(folder: Path, root: Path, files: list[Path], fps: float) -> tuple[Group, np.ndarray]:
    """One traversal of the photos in ``files`` (all directly in ``folder``, in name order) and
    the GPS accuracy of its photos (NaN: not stated), in the group's order."""
    rel = [str(f.relative_to(root)) for f in files]
    tags = [read_exif(f) for f in files]
    no_gps = [r for r, g in zip(rel, tags, strict=True) if g.lat is None]
    with_gps = [i for i, g in enumerate(tags) if g.lat is not None]
    if not with_gps:
        raise ValueError(
            f"{folder}: no photo has an EXIF GPS position (GPSLatitude, GPSLongitude): "
            f"{_listing(no_gps)}"
        )
    timed = [i for i in with_gps if tags[i].t is not None]
    by_order = not timed  # no times at all: the file order stands in
    keep = with_gps if by_order else timed
    no_time = [] if by_order else [rel[i] for i in with_gps if tags[i].t is None]
    if no_gps or no_time:
        warnings.warn(
            f"{folder}: {len(no_gps) + len(no_time)} of {len(files)} photos left out: "
            + "; ".join(
                s
                for s in (
                    f"no EXIF GPS: {_listing(no_gps)}" if no_gps else "",
                    f"no time (while {len(timed)} photos have one): {_listing(no_time)}"
                    if no_time
                    else "",
                )
                if s
            ),
            ExifGpsWarning,
            stacklevel=3,
        )
    if by_order:
        warnings.warn(
            f"{folder}: no capture time in any of its {len(keep)} photos with GPS (EXIF "
            "DateTimeOriginal, GPSDateStamp/GPSTimeStamp, Mapillary MAPCaptureTime): the file "
            f"order (by name) at {fps:g} fps stands in for time -- references need none; for "
            "queries give the frame rate (kse localize --fps)",
            ExifTimeWarning,
            stacklevel=3,
        )
    ks = [tags[i] for i in keep]
    bearings = [g.bearing_deg for g in ks]
    heading = None
    if all(b is not None for b in bearings):
        heading = np.deg2rad(90.0 - np.array(bearings, np.float64))
    t = np.arange(len(ks)) / fps if by_order else np.array([g.t for g in ks], np.float64)
    name = folder.name if folder == root else str(folder.relative_to(root)).replace(os.sep, "_")
    group = Group(
        name=name,
        role=None,
        condition="unknown",
        paths=[rel[i] for i in keep],
        lat=np.array([g.lat for g in ks], np.float64),
        lon=np.array([g.lon for g in ks], np.float64),
        t=t,
        heading=heading,
    )
    sigma = np.array([np.nan if g.gps_sigma is None else g.gps_sigma for g in ks], np.float64)
    return group, sigma


def read_exif_folder(
    path: str | os.PathLike[str],
    frame: LocalFrame | None = None,
    *,
    fps: float | None = None,
) -> Manifest:
    """The photos under ``path`` as traversals (module doc); the image root is ``path``.
    ``fps``: the frame rate that the file order of photos without times stands in with
    (default :data:`DEFAULT_FPS`). A traversal's ``gps_sigma`` holds its photos' stated GPS
    accuracies (NaN where not stated), or is None when none of its photos states one."""
    rate = _rate(DEFAULT_FPS if fps is None else fps)
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"photo folder not found: {root}")
    by_folder: dict[Path, list[Path]] = {}
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.suffix.lower() in EXIF_SUFFIXES:
            by_folder.setdefault(f.parent, []).append(f)
    if not by_folder:
        raise ValueError(f"{root}: no photos ({', '.join(EXIF_SUFFIXES)})")
    made = []
    for d, files in sorted(by_folder.items()):  # a loop: the warnings point at the caller
        made.append(_group(d, root, files, rate))
    m = assemble([g for g, _ in made], root, str(root), frame, {"layout": "exif"})
    for (g, sigma), tr in zip(made, m.traversals, strict=True):
        at = dict(zip(g.paths, sigma, strict=True))  # assemble sorted by time: follow the paths
        s = np.array([at[p] for p in tr.paths], np.float64)
        tr.gps_sigma = None if np.all(np.isnan(s)) else s
    return m


def _rate(fps: Any) -> float:
    try:
        f = float(fps)
    except (TypeError, ValueError):
        f = float("nan")
    if isinstance(fps, bool) or not 0.0 < f < float("inf"):
        raise ValueError(f"fps: must be a finite number of frames per second > 0, got {fps!r}")
    return f
