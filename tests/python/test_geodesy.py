# SPDX-License-Identifier: Apache-2.0
"""The local frame (azimuthal equidistant on WGS84) against pyproj.Geod, Karney's geodesics:
round trips and distances from the origin at 1, 100 and 1,000 km at many bearings, the scale
error the safe extent is based on, range checks of latitude/longitude wherever they enter, and
the refusal of an index built with the old tangent plane."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from kse.frontend import LocalFrame, read_manifest
from kse.frontend.geodesy import SAFE_EXTENT_M, FrameExtentWarning, scale_error

GEOD = Geod(ellps="WGS84")
ORIGINS = [(42.2936, -83.7134), (-33.86, 151.21), (64.1, -21.9), (0.0, 179.9), (-89.0, 0.0)]
BEARINGS = np.arange(0.0, 360.0, 22.5)


def _fwd(lat0: float, lon0: float, az: np.ndarray, dist: float) -> tuple[np.ndarray, np.ndarray]:
    n = len(az)
    lon, lat, _ = GEOD.fwd(np.full(n, lon0), np.full(n, lat0), az, np.full(n, dist))
    return np.asarray(lat), np.asarray(lon)


@pytest.mark.parametrize(("lat0", "lon0"), ORIGINS)
@pytest.mark.parametrize("dist", [1e3, 1e5, 1e6])
def test_round_trip_and_distance_from_origin_match_geod(
    lat0: float, lon0: float, dist: float
) -> None:
    frame = LocalFrame(lat0, lon0)
    lat, lon = _fwd(lat0, lon0, BEARINGS, dist)
    xy = frame.to_xy(lat, lon)
    # distance from the origin is the geodesic distance; direction (x east, y north) its azimuth
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1]), dist, rtol=0, atol=1e-6)
    az = np.degrees(np.arctan2(xy[:, 0], xy[:, 1]))
    np.testing.assert_allclose(np.angle(np.exp(1j * np.radians(az - BEARINGS))), 0, atol=1e-10)
    back = frame.to_latlon(xy)
    _, _, err = GEOD.inv(lon, lat, back[:, 1], back[:, 0])
    assert np.max(err) <= 1e-3, err  # the bound is 1 mm; measured <= 3.2 nm
    assert np.max(err) <= 1e-6


def test_x_is_east_and_y_is_north() -> None:
    frame = LocalFrame(42.0, -83.0)
    (x_e, y_e), (x_n, y_n) = frame.to_xy([42.0, 42.01], [-82.99, -83.0])
    assert x_e > 800 and abs(y_e) < 1.0  # 0.01 deg of longitude east: ~826 m, y ~ 0
    assert y_n > 1100 and abs(x_n) < 1e-6  # along the origin's meridian: x exactly 0
    # across the antimeridian: -179.95 is 0.1 deg east of 179.95
    x, y = LocalFrame(0.0, 179.95).to_xy([0.0], [-179.95])[0]
    _, _, d = GEOD.inv(179.95, 0.0, -179.95, 0.0)
    assert x == pytest.approx(d, abs=1e-6) and abs(y) < 1e-6


@pytest.mark.parametrize("dist", [1e4, 1e5, SAFE_EXTENT_M, 3e5])
def test_local_lengths_stretch_by_the_documented_scale_error(dist: float) -> None:
    """Two points 100 m apart across the radial direction at `dist` from the origin: their
    plane distance exceeds the geodesic one by scale_error(dist), the figure behind
    SAFE_EXTENT_M (below 1e-4 inside it)."""
    lat0, lon0 = 42.2936, -83.7134
    frame = LocalFrame(lat0, lon0)
    for az in (0.0, 77.0, 200.0):
        lat_c, lon_c = _fwd(lat0, lon0, np.array([az]), dist)
        lon_ab, lat_ab, _ = GEOD.fwd(
            np.full(2, lon_c[0]), np.full(2, lat_c[0]), [az + 90, az - 90], [50.0, 50.0]
        )
        _, _, geo = GEOD.inv(lon_ab[0], lat_ab[0], lon_ab[1], lat_ab[1])
        a, b = frame.to_xy(lat_ab, lon_ab)
        stretch = np.hypot(*(a - b)) / geo - 1
        assert stretch == pytest.approx(scale_error(dist), rel=0.02, abs=2e-8)
    assert scale_error(SAFE_EXTENT_M) < 1e-4 < scale_error(1.6e5)


def test_nan_rows_stay_nan_and_points_off_the_projection_are_refused() -> None:
    frame = LocalFrame(10.0, 20.0)
    out = frame.to_latlon([[np.nan, np.nan], [0.0, 0.0]])
    assert np.all(np.isnan(out[0])) and out[1] == pytest.approx([10.0, 20.0], abs=1e-12)
    for far in ([[3e7, 0.0]], [[0.0, -2.05e7]], [[1e3, 0.0], [1e9, 1e9]]):
        with pytest.raises(ValueError, match="outside the azimuthal equidistant projection"):
            frame.to_latlon(far)
    with pytest.raises(ValueError, match=r"origin latitude must lie .* got nan"):
        LocalFrame(float("nan"), 0.0)


@pytest.mark.parametrize(
    ("lat", "lon", "message"),
    [
        (95.0, 0.0, r"latitude must lie in \[-90, 90\] degrees, got 95\.0"),
        (0.0, 200.0, r"longitude must lie in \[-180, 180\] degrees, got 200\.0 \(longitudes "),
        (0.0, -180.5, r"longitude must lie in \[-180, 180\] degrees, got -180\.5"),
    ],
)
def test_out_of_range_latlon_is_refused_everywhere(
    tmp_path: Path, lat: float, lon: float, message: str
) -> None:
    with pytest.raises(ValueError, match="origin " + message):
        LocalFrame(lat, lon)
    with pytest.raises(ValueError, match=message):
        LocalFrame(0.0, 0.0).to_xy([lat], [lon])
    csv = tmp_path / "m.csv"
    csv.write_text(f"path,timestamp,lat,lon\na.png,0,1.0,2.0\nb.png,1,{lat},{lon}\n")
    col = 3 if abs(lat) > 90 or lat != lat else 4
    name = "lat" if col == 3 else "lon"
    with pytest.raises(ValueError, match=rf"m\.csv:3: column {col} '{name}': {message}"):
        read_manifest(csv)
    # as the origin (the first reference row) too: lon = 200 is not silently the origin
    csv.write_text(f"path,timestamp,lat,lon\na.png,0,{lat},{lon}\nb.png,1,1.0,2.0\n")
    with pytest.raises(ValueError, match=rf"m\.csv:2: column {col} '{name}': {message}"):
        read_manifest(csv)
    # and in the manifest of queries mapped with an index's frame
    with pytest.raises(ValueError, match=rf"m\.csv:2: column {col} '{name}': {message}"):
        read_manifest(csv, frame=LocalFrame(1.0, 2.0))


def test_cli_origin_out_of_range(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from kse.cli import main as kse_main

    csv = tmp_path / "m.csv"
    csv.write_text("path,timestamp,lat,lon\na.png,0,1.0,2.0\nb.png,1,1.0,2.001\n")
    for origin, message in (("42,200", "longitude must lie in"), ("95,0", "latitude must lie")):
        code = kse_main(
            ["index", "--manifest", str(csv), "--out", str(tmp_path / "i"), "--origin", origin]
        )
        err = capsys.readouterr().err
        assert code != 0 and f"--origin '{origin}'" in err and message in err, err


def test_manifest_far_from_origin_warns(tmp_path: Path) -> None:
    csv = tmp_path / "far.csv"
    csv.write_text("path,timestamp,lat,lon\na.png,0,42.0,-83.0\nb.png,1,43.0,-83.0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = read_manifest(csv)  # 111 km: inside the safe extent, no warning
    assert np.hypot(*m.traversals[0].xy[-1]) == pytest.approx(
        GEOD.inv(-83.0, 42.0, -83.0, 43.0)[2], abs=1e-6
    )
    csv.write_text("path,timestamp,lat,lon\na.png,0,42.0,-83.0\nb.png,1,44.0,-83.0\n")
    with pytest.warns(FrameExtentWarning, match=r"far\.csv: traversal 'far': a point lies 222 km"):
        read_manifest(csv)


def test_frame_json_round_trip_and_old_tangent_plane_index_refused(tmp_path: Path) -> None:
    f = LocalFrame(42.5, -83.25, 250.0)
    obj = json.loads(json.dumps(f.to_json()))
    assert obj["projection"] == "aeqd" and LocalFrame.from_json(obj) == f
    assert LocalFrame.from_json(None) is None
    old = {"lat0": 42.5, "lon0": -83.25, "h0": 0.0}  # index.json of the tangent-plane kse
    with pytest.raises(ValueError, match=r"index\.json: frame: built with the tangent-plane"):
        LocalFrame.from_json(old, "index.json: frame")
    with pytest.raises(ValueError, match="projection must be 'aeqd'"):
        LocalFrame.from_json({**obj, "projection": "tmerc"})
