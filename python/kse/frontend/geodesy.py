# SPDX-License-Identifier: Apache-2.0
"""Latitude/longitude to the local metric plane of kse (x east, y north), with pyproj.

The frame is the **azimuthal equidistant** projection of the WGS84 ellipsoid centred at the
origin (PROJ ``aeqd``, ellipsoidal form: PROJ solves the geodesic problems with Karney's
algorithms). Why this projection:

- the distance of a projected point from the origin *is* its geodesic distance, and its
  direction from the origin its geodesic azimuth, at any distance (not only near the origin);
- forward and inverse are one exact pair, so lat/lon -> x/y -> lat/lon round-trips to
  nanometres at 1, 100 or 1,000 km (a tangent plane that drops "up" does not: 2 m off at
  55 km, 2.1 km off at 555 km);
- its only distortion is a stretch across the radial direction, 1 + (s/R)^2 / 6 at distance
  s from the origin (9.2e-5 at 150 km), smaller than transverse Mercator's 1 + (x/R)^2 / 2
  away from its central meridian.

Beyond :data:`SAFE_EXTENT_M` (150 km) from the origin that stretch exceeds 1e-4, i.e. more than
a centimetre on the hundred metres that separate a query from the references around it; the
manifest reader warns (:class:`FrameExtentWarning`). Positions stay exact (round trip and
distance from the origin); only lengths and angles measured far from the origin stretch.

Grid north equals true north on the origin's meridian only: away from it the two differ by the
meridian convergence (about 0.8 degrees 100 km east or west of an origin at 42 degrees
latitude). Headings given in a manifest are used as headings in the grid, uncorrected.

The origin is the first reference image unless the user gives one (``kse index --origin
LAT,LON[,H]``). Latitudes must lie in [-90, 90] and longitudes in [-180, 180] degrees; a
longitude in (180, 360] is refused rather than wrapped (subtract 360 to use it).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "FrameExtentWarning",
    "LocalFrame",
    "PROJECTION",
    "SAFE_EXTENT_M",
    "check_latlon",
    "heading_from_track",
    "latlon_problem",
    "parse_origin",
    "scale_error",
]

PROJECTION = "aeqd"  # recorded in the index: an index of another frame is refused
SAFE_EXTENT_M = 150_000.0  # the scale error (scale_error) stays below 1e-4 inside it
_EARTH_RADIUS_M = 6_371_008.8  # mean radius (IUGG), for the scale error's closed form


class FrameExtentWarning(UserWarning):
    """Points lie farther from the frame's origin than SAFE_EXTENT_M."""


def scale_error(distance_m: float) -> float:
    """Relative stretch across the radial direction of the azimuthal equidistant projection at
    ``distance_m`` from its origin (spherical closed form (s/R) / sin(s/R) - 1)."""
    a = abs(float(distance_m)) / _EARTH_RADIUS_M
    return a / math.sin(a) - 1.0 if a > 0 else 0.0


def latlon_problem(lat: Any, lon: Any) -> str | None:
    """What is wrong with these latitudes/longitudes (degrees; scalars or arrays), or None."""
    lat = np.asarray(lat, np.float64).ravel()
    lon = np.asarray(lon, np.float64).ravel()
    bad_lat = ~(np.isfinite(lat) & (np.abs(lat) <= 90.0))
    if np.any(bad_lat):
        return f"latitude must lie in [-90, 90] degrees, got {float(lat[bad_lat][0])!r}"
    bad_lon = ~(np.isfinite(lon) & (np.abs(lon) <= 180.0))
    if np.any(bad_lon):
        v = float(lon[bad_lon][0])
        hint = (
            " (longitudes in 0..360: subtract 360 from those above 180)" if 180 < v <= 360 else ""
        )
        return f"longitude must lie in [-180, 180] degrees, got {v!r}{hint}"
    return None


def check_latlon(lat: Any, lon: Any, where: str = "") -> tuple[np.ndarray, np.ndarray]:
    """(N,) float64 latitudes and longitudes in degrees, checked: same length, finite, latitude in
    [-90, 90], longitude in [-180, 180]; ValueError (prefixed by ``where``) otherwise."""
    la = np.asarray(lat, np.float64).ravel()
    lo = np.asarray(lon, np.float64).ravel()
    pre = f"{where}: " if where else ""
    if la.shape != lo.shape:
        raise ValueError(f"{pre}lat and lon must have the same length, got {la.size}, {lo.size}")
    problem = latlon_problem(la, lo)
    if problem is not None:
        raise ValueError(pre + problem)
    return la, lo


@functools.lru_cache(maxsize=16)
def _transformer(lat0: float, lon0: float) -> Any:
    from pyproj import Transformer

    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        f"+step +proj=aeqd +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +x_0=0 +y_0=0"
    )


@dataclass(frozen=True)
class LocalFrame:
    """The kse plane at the origin (lat0, lon0) in degrees: azimuthal equidistant on WGS84, x
    east, y north, metres. ``h0`` (metres above the ellipsoid) is recorded with the origin; a
    map projection has no height, so it does not change x/y."""

    lat0: float
    lon0: float
    h0: float = 0.0

    def __post_init__(self) -> None:
        problem = latlon_problem(self.lat0, self.lon0)
        if problem is not None:
            raise ValueError(f"origin {problem}")
        if not np.isfinite(self.h0):
            raise ValueError(f"origin height must be finite, got {self.h0}")

    def to_xy(self, lat: Any, lon: Any) -> np.ndarray:
        """Degrees -> (N, 2) east, north in metres (the kse inertial frame)."""
        la, lo = check_latlon(lat, lon)
        x, y = _transformer(float(self.lat0), float(self.lon0)).transform(lo, la)
        return np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64)], axis=1)

    def to_latlon(self, xy: Any) -> np.ndarray:
        """(N, 2) east, north in metres -> (N, 2) latitude, longitude in degrees. Rows with a
        NaN (no fix) stay NaN; a finite point outside the projection (farther than the antipode,
        about 20,000 km: PROJ's inverse would wrap it round the Earth) is a ValueError."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        ok = np.all(np.isfinite(xy), axis=1)
        out = np.full((len(xy), 2), np.nan)
        bad = np.zeros(len(xy), bool)
        if np.any(ok):
            t = _transformer(float(self.lat0), float(self.lon0))
            lon, lat = t.transform(xy[ok, 0], xy[ok, 1], direction="INVERSE")
            out[ok] = np.stack([np.asarray(lat), np.asarray(lon)], axis=1)
            # one-to-one only inside the antipode: a point that does not map back is outside
            x2, y2 = t.transform(np.asarray(lon), np.asarray(lat))
            miss = np.hypot(np.asarray(x2) - xy[ok, 0], np.asarray(y2) - xy[ok, 1])
            bad[ok] = ~(miss <= 1e-3)
        if np.any(bad):
            p = xy[np.flatnonzero(bad)[0]]
            raise ValueError(
                f"xy ({p[0]!r}, {p[1]!r}) lies outside the azimuthal equidistant projection at "
                f"({self.lat0}, {self.lon0}) (farther from the origin than its antipode)"
            )
        return out

    def check_extent(self, xy: Any, where: str) -> None:
        """Warn (FrameExtentWarning) when a point of ``xy`` lies farther than SAFE_EXTENT_M
        from the origin."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if len(xy) == 0:
            return
        far = float(np.max(np.hypot(xy[:, 0], xy[:, 1])))
        if far > SAFE_EXTENT_M:
            warnings.warn(
                f"{where}: a point lies {far / 1e3:.0f} km from the origin "
                f"({self.lat0}, {self.lon0}); beyond {SAFE_EXTENT_M / 1e3:.0f} km the local "
                f"frame stretches lengths across the radial direction by more than 1e-4 "
                f"({scale_error(far):.1e} there): give a nearer origin (kse index --origin)",
                FrameExtentWarning,
                stacklevel=2,
            )

    def to_json(self) -> dict[str, Any]:
        return {
            "projection": PROJECTION,
            "ellps": "WGS84",
            "lat0": self.lat0,
            "lon0": self.lon0,
            "h0": self.h0,
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any] | None, where: str = "frame") -> LocalFrame | None:
        """The frame of :meth:`to_json` (None stays None). A frame without ``projection`` is the
        tangent plane (PROJ topocentric) of older kse versions, whose x/y do not round-trip to
        lat/lon far from the origin: ValueError asking to rebuild."""
        if obj is None:
            return None
        if not isinstance(obj, dict):
            raise ValueError(f"{where}: must be an object with lat0, lon0, got {obj!r}")
        proj = obj.get("projection")
        if proj is None:
            raise ValueError(
                f"{where}: built with the tangent-plane (topocentric) frame of an older kse, "
                f"whose x/y do not round-trip to lat/lon far from the origin; rebuild it "
                f"(kse index) to use the '{PROJECTION}' frame"
            )
        if proj != PROJECTION or obj.get("ellps", "WGS84") != "WGS84":
            raise ValueError(
                f"{where}: projection must be {PROJECTION!r} on WGS84, got {proj!r} on "
                f"{obj.get('ellps')!r}"
            )
        try:
            return cls(float(obj["lat0"]), float(obj["lon0"]), float(obj.get("h0", 0.0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


def parse_origin(text: str | None, arg: str = "--origin") -> LocalFrame | None:
    """``LAT,LON[,H]`` (degrees, metres) as the LocalFrame centred there (None: not given);
    ValueError naming ``arg`` when it is not two or three numbers or lies off the globe."""
    if text is None:
        return None
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{arg} must be LAT,LON[,H] in degrees, got {text!r}") from None
    if len(parts) not in (2, 3):
        raise ValueError(f"{arg} must be LAT,LON[,H] in degrees, got {text!r}")
    try:
        return LocalFrame(*parts)
    except ValueError as exc:  # latitude / longitude out of range
        raise ValueError(f"{arg} {text!r}: {exc}") from None


def heading_from_track(xy: np.ndarray, baseline: float = 2.0) -> np.ndarray:
    """Heading (radians, CCW from east) of each point of a GPS track, from its direction of
    travel: the chord between the points about ``baseline`` metres behind and ahead along the
    path (clipped at the ends), which averages out GPS jitter. A traversal that never moves has
    no direction: ValueError."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if baseline <= 0:
        raise ValueError(f"baseline must be > 0 metres, got {baseline}")
    n = len(xy)
    if n < 2:
        raise ValueError("heading_from_track: need at least 2 positions to get a heading")
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if s[-1] <= 0:
        raise ValueError("heading_from_track: the track never moves, heading is undefined")
    ahead = np.clip(np.searchsorted(s, s + baseline, side="left"), 0, n - 1)
    behind = np.clip(np.searchsorted(s, s - baseline, side="right") - 1, 0, n - 1)
    d = xy[ahead] - xy[behind]
    ok = np.hypot(d[:, 0], d[:, 1]) > 0
    idx = np.where(ok, np.arange(n), -1)
    # stationary points (zero chord) take the heading of the nearest moving point before them
    # (or after, at the start)
    fwd = np.maximum.accumulate(idx)
    first = int(np.argmax(ok))
    fwd[fwd < 0] = first
    d = d[fwd]
    return np.arctan2(d[:, 1], d[:, 0])
