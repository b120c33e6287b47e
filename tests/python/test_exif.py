# SPDX-License-Identifier: Apache-2.0
"""EXIF GPS, time and image direction (kse.frontend.exif) on JPEGs written here with Pillow's
own EXIF writer (GPS IFD 0x8825, Exif IFD 0x8769): the tags round-trip through the file, the
folder becomes a traversal in time order at the positions pyproj gives, photos without GPS are
left out and listed."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pyproj import Geod

from kse.frontend import LocalFrame
from kse.frontend.exif import ExifGpsWarning, read_exif, read_exif_folder
from kse.frontend.layouts import detect_layout, read_layout


def dms(deg: float) -> tuple[float, float, float]:
    d = abs(deg)
    m = (d - int(d)) * 60
    return float(int(d)), float(int(m)), round((m - int(m)) * 60, 4)


def photo(
    path: Path,
    lat: float | None = None,
    lon: float | None = None,
    when: str | None = "2023:05:01 12:30:15",
    subsec: str | None = None,
    offset: str | None = None,
    bearing: float | None = None,
    gps_time: tuple[str, tuple[float, float, float]] | None = None,
) -> Path:
    """A JPEG with EXIF as a phone writes it: GPS as degrees/minutes/seconds rationals with N/S
    and E/W references, DateTimeOriginal (+ SubSecTimeOriginal, OffsetTimeOriginal)."""
    ex = Image.Exif()
    gps = ex.get_ifd(0x8825)
    if lat is not None and lon is not None:
        gps[1], gps[2] = ("N" if lat >= 0 else "S"), dms(lat)
        gps[3], gps[4] = ("E" if lon >= 0 else "W"), dms(lon)
    if bearing is not None:
        gps[16], gps[17] = "T", bearing
    if gps_time is not None:
        gps[29], gps[7] = gps_time
    sub = ex.get_ifd(0x8769)
    if when is not None:
        sub[0x9003] = when
    if subsec is not None:
        sub[0x9291] = subsec
    if offset is not None:
        sub[0x9011] = offset
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (32, 24), (90, 120, 150)).save(path, "JPEG", exif=ex)
    return path


def test_exif_tags_round_trip(tmp_path: Path) -> None:
    p = photo(tmp_path / "a.jpg", -33.865143, 151.2099, "2023:05:01 12:30:15", "25", "+10:00",
              271.5)  # fmt: skip
    with Image.open(p) as im:  # Pillow wrote what a phone would
        g = im.getexif().get_ifd(0x8825)
    assert g[1] == "S" and g[3] == "E" and float(g[2][0]) == 33.0
    tags = read_exif(p)
    assert tags.lat == pytest.approx(-33.865143, abs=1e-7)
    assert tags.lon == pytest.approx(151.2099, abs=1e-7)
    want = dt.datetime(2023, 5, 1, 2, 30, 15, 250000, tzinfo=dt.UTC).timestamp()
    assert tags.t == pytest.approx(want) and tags.time_source == "DateTimeOriginal"
    assert tags.bearing_deg == pytest.approx(271.5)
    q = photo(tmp_path / "b.jpg", 42.0, -83.5, None, gps_time=("2023:05:01", (23.0, 59.0, 58.5)))
    tq = read_exif(q)  # no DateTimeOriginal: GPS date and time (UTC)
    assert tq.time_source == "GPS"
    assert tq.t == pytest.approx(dt.datetime(2023, 5, 1, 23, 59, 58, 500000, dt.UTC).timestamp())
    assert tq.lon is not None and tq.lon < 0 and tq.bearing_deg is None
    n = read_exif(photo(tmp_path / "c.jpg", None, None, None))
    assert (n.lat, n.lon, n.t, n.time_source) == (None, None, None, "none")
    (tmp_path / "bad.jpg").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="bad.jpg: not an image Pillow can read"):
        read_exif(tmp_path / "bad.jpg")


def test_photo_folder_becomes_a_traversal(tmp_path: Path) -> None:
    g = Geod(ellps="WGS84")
    lat0, lon0 = 42.2936, -83.7134
    lon, lat, _ = g.fwd([lon0] * 5, [lat0] * 5, [30.0] * 5, [3.0 * i for i in range(5)])
    folder = tmp_path / "drive"
    for i in (4, 0, 2, 1, 3):  # names out of time order
        photo(folder / f"IMG_{9 - i}.jpg", lat[i], lon[i], f"2023:05:01 12:30:{10 + i:02d}",
              subsec=f"{5 * i:02d}", bearing=30.0)  # fmt: skip
    photo(folder / "no_gps.jpg", None, None)
    photo(folder / "zeros.jpg", 0.0, 0.0)  # a camera without a fix writing zeros
    photo(folder / "night" / "n1.jpg", lat[0], lon[0], "2023:05:02 22:00:00")
    photo(folder / "night" / "n2.jpg", lat[4], lon[4], "2023:05:02 22:00:02")
    assert detect_layout(folder) == "exif"
    with pytest.warns(ExifGpsWarning, match=r"2 of 7 photos left out: no EXIF GPS: no_gps.jpg, "
                      r"zeros.jpg"):  # fmt: skip
        m = read_layout(folder)
    day, night = m.traversals
    assert (day.name, night.name) == ("drive", "night") and day.role is None
    assert day.paths == [f"IMG_{9 - i}.jpg" for i in range(5)]  # time order
    np.testing.assert_allclose(np.diff(day.t), 1.0 + 0.05, atol=1e-6)  # "05" is 0.05 s
    assert m.frame is not None
    frame = LocalFrame(m.frame.lat0, m.frame.lon0)
    assert abs(m.frame.lat0 - lat0) < 1e-6  # the first photo in time order
    # DMS seconds to 4 decimals: 3 mm
    np.testing.assert_allclose(day.xy, frame.to_xy(lat, lon), atol=0.005)
    assert day.heading_source == "manifest"
    np.testing.assert_allclose(day.heading, np.deg2rad(60.0))
    assert night.heading_source == "track"  # no image direction: the direction of travel
    np.testing.assert_allclose(night.heading, np.deg2rad(60.0), atol=1e-3)
    assert night.paths == ["night/n1.jpg", "night/n2.jpg"]


def test_no_gps_at_all_is_an_error_listing_the_photos(tmp_path: Path) -> None:
    photo(tmp_path / "p" / "a.jpg", None, None)
    photo(tmp_path / "p" / "b.jpg", 42.0, -83.0, None)
    with pytest.raises(ValueError, match=r"no photo has both .*no GPS: a.jpg; no time: b.jpg"):
        read_exif_folder(tmp_path / "p")
    photo(tmp_path / "q" / "a.jpg", 42.0, -83.0, "2023:05:01 12:30:15")
    photo(tmp_path / "q" / "b.jpg", 42.00001, -83.0, "2023:05:01 12:30:15")
    with pytest.raises(ValueError, match=r"times must be distinct, a.jpg and b.jpg"):
        read_exif_folder(tmp_path / "q")
    with pytest.raises(ValueError, match="--images is not used with the exif layout"):
        read_layout(tmp_path / "q", images=tmp_path)
