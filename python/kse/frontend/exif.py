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
  ``DateTimeOriginal``: ``GPSDateStamp`` + ``GPSTimeStamp`` (UTC). Neither: **no time**;
- **heading**: ``GPSImgDirection`` (degrees clockwise from north) when its reference
  ``GPSImgDirectionRef`` is 'T' (true north) or absent, for every photo of a traversal; else
  the direction of travel of the GPS track (a magnetic direction, 'M', would need the
  declination, which kse does not model).

Photos without GPS or time are **left out and listed** (:class:`ExifGpsWarning`), never placed
by guessing; a traversal none of whose photos has both is a ValueError listing them. The photos
directly in the folder form one traversal named after it; each sub-folder holding photos is a
traversal of its own (named by its path, ``/`` as ``_``). Roles are not set: ``kse index`` takes
them as references, ``kse match`` / ``kse localize`` as queries.
"""

from __future__ import annotations

import datetime as _dt
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kse.frontend.geodesy import LocalFrame
from kse.frontend.groups import Group, assemble
from kse.frontend.manifest import Manifest

__all__ = ["EXIF_SUFFIXES", "ExifGpsWarning", "PhotoTags", "read_exif", "read_exif_folder"]

EXIF_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".png", ".webp")
GPS_IFD, EXIF_IFD = 0x8825, 0x8769
_LAT_REF, _LAT, _LON_REF, _LON, _TIME, _STATUS = 1, 2, 3, 4, 7, 9
_DIR_REF, _DIR, _DATE = 16, 17, 29
_DATETIME_ORIGINAL, _OFFSET_ORIGINAL, _SUBSEC_ORIGINAL = 0x9003, 0x9011, 0x9291


class ExifGpsWarning(UserWarning):
    """Photos left out of a traversal: no GPS position or no time in their EXIF."""


@dataclass
class PhotoTags:
    """What kse reads from one photo's EXIF (None where absent)."""

    lat: float | None
    lon: float | None
    t: float | None  # seconds since the Unix epoch (UTC, see the module doc)
    bearing_deg: float | None  # GPSImgDirection, true north, clockwise
    time_source: str  # "DateTimeOriginal" | "GPS" | "none"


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


def read_exif(path: str | os.PathLike[str]) -> PhotoTags:
    """The GPS position, time and image direction of one photo (module doc)."""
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
    lat, lon = _gps_position(gps)
    t, source = _original_time(sub), "DateTimeOriginal"
    if t is None:
        t, source = _gps_time(gps), "GPS"
    bearing = None
    if _text(gps.get(_DIR_REF, "T")).upper() == "T":
        bearing = _dms(gps.get(_DIR)) if _DIR in gps else None
    return PhotoTags(lat, lon, t, bearing, source if t is not None else "none")


def _listing(names: list[str], limit: int = 10) -> str:
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _group(folder: Path, root: Path, files: list[Path]) -> Group:
    """One traversal of the photos in ``files`` (all directly in ``folder``)."""
    rel = [str(f.relative_to(root)) for f in files]
    tags = [read_exif(f) for f in files]
    no_gps = [r for r, g in zip(rel, tags, strict=True) if g.lat is None]
    no_time = [r for r, g in zip(rel, tags, strict=True) if g.lat is not None and g.t is None]
    keep = [i for i, g in enumerate(tags) if g.lat is not None and g.t is not None]
    if not keep:
        raise ValueError(
            f"{folder}: no photo has both an EXIF GPS position and a time (no GPS: "
            f"{_listing(no_gps) or 'none'}; no time: {_listing(no_time) or 'none'})"
        )
    if no_gps or no_time:
        warnings.warn(
            f"{folder}: {len(no_gps) + len(no_time)} of {len(files)} photos left out: "
            + "; ".join(
                s
                for s in (
                    f"no EXIF GPS: {_listing(no_gps)}" if no_gps else "",
                    f"no EXIF time: {_listing(no_time)}" if no_time else "",
                )
                if s
            ),
            ExifGpsWarning,
            stacklevel=3,
        )
    ks = [tags[i] for i in keep]
    bearings = [g.bearing_deg for g in ks]
    heading = None
    if all(b is not None for b in bearings):
        heading = np.deg2rad(90.0 - np.array(bearings, np.float64))
    name = folder.name if folder == root else str(folder.relative_to(root)).replace(os.sep, "_")
    return Group(
        name=name,
        role=None,
        condition="unknown",
        paths=[rel[i] for i in keep],
        lat=np.array([g.lat for g in ks], np.float64),
        lon=np.array([g.lon for g in ks], np.float64),
        t=np.array([g.t for g in ks], np.float64),
        heading=heading,
    )


def read_exif_folder(path: str | os.PathLike[str], frame: LocalFrame | None = None) -> Manifest:
    """The photos under ``path`` as traversals (module doc); the image root is ``path``."""
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"photo folder not found: {root}")
    by_folder: dict[Path, list[Path]] = {}
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.suffix.lower() in EXIF_SUFFIXES:
            by_folder.setdefault(f.parent, []).append(f)
    if not by_folder:
        raise ValueError(f"{root}: no photos ({', '.join(EXIF_SUFFIXES)})")
    groups = [_group(d, root, files) for d, files in sorted(by_folder.items())]
    return assemble(groups, root, str(root), frame, {"layout": "exif"})
