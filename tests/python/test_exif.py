# SPDX-License-Identifier: Apache-2.0
"""EXIF GPS, time, image direction and GPS accuracy (kse.frontend.exif) on JPEGs written here
with Pillow's own EXIF writer (GPS IFD 0x8825, Exif IFD 0x8769, ImageDescription 0x010E): the
tags round-trip through the file, Mapillary's ImageDescription JSON fills what EXIF lacks, the
folder becomes a traversal in time order at the positions pyproj gives (or in file order at
fps when no photo has a time), photos without GPS are left out and listed."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image, TiffImagePlugin
from pyproj import Geod

from kse.frontend import LocalFrame
from kse.frontend.exif import (
    ExifGpsWarning,
    ExifTimeWarning,
    read_exif,
    read_exif_folder,
)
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
    h_error: Any = None,
    bearing_ref: str = "T",
    description: dict[str, Any] | str | None = None,
    pixels: np.ndarray | None = None,
) -> Path:
    """A JPEG with EXIF as a phone writes it: GPS as degrees/minutes/seconds rationals with N/S
    and E/W references, DateTimeOriginal (+ SubSecTimeOriginal, OffsetTimeOriginal),
    GPSHPositioningError, and an ImageDescription (a dict: as JSON, as mapillary_tools writes
    it)."""
    ex = Image.Exif()
    gps = ex.get_ifd(0x8825)
    if lat is not None and lon is not None:
        gps[1], gps[2] = ("N" if lat >= 0 else "S"), dms(lat)
        gps[3], gps[4] = ("E" if lon >= 0 else "W"), dms(lon)
    if bearing is not None:
        gps[16], gps[17] = bearing_ref, bearing
    if h_error is not None:
        gps[31] = h_error
    if description is not None:
        ex[0x010E] = description if isinstance(description, str) else json.dumps(description)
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
    im = Image.new("RGB", (32, 24), (90, 120, 150)) if pixels is None else Image.fromarray(pixels)
    im.save(path, "JPEG", exif=ex)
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
    photo(tmp_path / "p" / "b.jpg", None, None, None)
    with pytest.raises(ValueError, match=r"p: no photo has an EXIF GPS position .*: a.jpg, b.jpg"):
        read_exif_folder(tmp_path / "p")
    photo(tmp_path / "q" / "a.jpg", 42.0, -83.0, "2023:05:01 12:30:15")
    photo(tmp_path / "q" / "b.jpg", 42.00001, -83.0, "2023:05:01 12:30:15")
    with pytest.raises(ValueError, match=r"times must be distinct, a.jpg and b.jpg"):
        read_exif_folder(tmp_path / "q")
    with pytest.raises(ValueError, match="--images is not used with the exif layout"):
        read_layout(tmp_path / "q", images=tmp_path)


# 2019-07-23 11:05:42 UTC by hand: 18100 days (49 years with 12 leap days, then 203 days of
# 2019) x 86400 s + 11 h 5 min 42 s = 1563840000 + 39942
MAP_T0 = 1563879942.0
MAPILLARY = {
    "MAPCaptureTime": "2019_07_23_11_05_42_250",
    "MAPCompassHeading": {"TrueHeading": 123.5, "MagneticHeading": 120.0},
    "MAPGPSAccuracyMeters": 4.5,
    "MAPLatitude": 42.0,  # other Mapillary fields are left alone
}


def test_mapillary_description_fills_what_exif_lacks(tmp_path: Path) -> None:
    """MAPCaptureTime, MAPCompassHeading.TrueHeading and MAPGPSAccuracyMeters are read where
    EXIF has no time, no true image direction or no GPSHPositioningError -- and only there."""
    m = read_exif(photo(tmp_path / "m.jpg", 42.0, -83.0, None, description=MAPILLARY))
    assert (m.t, m.time_source) == (MAP_T0 + 0.25, "Mapillary")
    assert (m.bearing_deg, m.bearing_source) == (123.5, "Mapillary")
    assert (m.gps_sigma, m.sigma_source) == (4.5, "Mapillary")
    # EXIF first: DateTimeOriginal, GPS time, GPSImgDirection 'T', GPSHPositioningError
    e = read_exif(photo(tmp_path / "e.jpg", 42.0, -83.0, "2023:05:01 12:30:15", bearing=10.0,
                        h_error=3.0, description=MAPILLARY))  # fmt: skip
    assert e.t == dt.datetime(2023, 5, 1, 12, 30, 15, tzinfo=dt.UTC).timestamp()
    assert (e.time_source, e.bearing_deg, e.bearing_source) == ("DateTimeOriginal", 10.0,
                                                                 "GPSImgDirection")  # fmt: skip
    assert (e.gps_sigma, e.sigma_source) == (3.0, "GPSHPositioningError")
    g = read_exif(photo(tmp_path / "g.jpg", 42.0, -83.0, None, description=MAPILLARY,
                        gps_time=("2023:05:01", (1.0, 2.0, 3.0))))  # fmt: skip
    assert g.time_source == "GPS"
    # a magnetic image direction is not used: the Mapillary true heading is
    mg = read_exif(photo(tmp_path / "mg.jpg", 42.0, -83.0, bearing=50.0, bearing_ref="M",
                         description=MAPILLARY))  # fmt: skip
    assert (mg.bearing_deg, mg.bearing_source) == (123.5, "Mapillary")
    # only a magnetic Mapillary heading, no milliseconds, a 0/0 rational (EXIF's unknown)
    desc = {"MAPCaptureTime": "2019_07_23_11_05_42", "MAPCompassHeading": {"MagneticHeading": 9}}
    o = read_exif(photo(tmp_path / "o.jpg", 42.0, -83.0, None, description=desc,
                        h_error=TiffImagePlugin.IFDRational(0, 0)))  # fmt: skip
    assert (o.t, o.bearing_deg, o.bearing_source, o.gps_sigma) == (MAP_T0, None, "none", None)
    # a caption, a JSON list, no description: nothing from Mapillary
    for i, text in enumerate(["OLYMPUS DIGITAL CAMERA", "[1, 2]", "{not json", None]):
        n = read_exif(photo(tmp_path / f"n{i}.jpg", 42.0, -83.0, None, description=text))
        assert (n.t, n.time_source, n.bearing_deg, n.gps_sigma) == (None, "none", None, None)
        assert n.sigma_source == "none"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("MAPCaptureTime", "2019-07-23T11:05", r"MAPCaptureTime: must be YYYY_MM_DD_HH_MM_SS_mmm"),
        ("MAPCaptureTime", "2019_13_23_11_05_42_000", r"MAPCaptureTime: must be .*'2019_13_23"),
        ("MAPCaptureTime", "2019_07_23_11_05_42_5", r"MAPCaptureTime: must be"),
        ("MAPCaptureTime", 1563879942, r"MAPCaptureTime: must be .*got 1563879942"),
        ("MAPCompassHeading", 12.0, r"MAPCompassHeading: must be an object"),
        ("MAPCompassHeading", {"TrueHeading": "N"}, r"MAPCompassHeading.TrueHeading: must be"),
        ("MAPGPSAccuracyMeters", -1.0, r"MAPGPSAccuracyMeters: must be a finite number of "
         r"metres > 0, got -1.0"),
        ("MAPGPSAccuracyMeters", 0, r"MAPGPSAccuracyMeters: must be .*> 0, got 0"),
        ("MAPGPSAccuracyMeters", "3", r"MAPGPSAccuracyMeters: must be .*got '3'"),
        ("MAPGPSAccuracyMeters", True, r"MAPGPSAccuracyMeters: must be .*got True"),
        ("MAPGPSAccuracyMeters", 10**400, r"MAPGPSAccuracyMeters: must be a finite number"),
    ],
)  # fmt: skip
def test_bad_mapillary_fields_name_the_photo_and_the_rule(
    tmp_path: Path, field: str, value: Any, message: str
) -> None:
    p = photo(tmp_path / "IMG_7.jpg", 42.0, -83.0, None, description={field: value})
    with pytest.raises(ValueError, match=r"IMG_7.jpg: ImageDescription " + message):
        read_exif(p)
    with pytest.raises(ValueError, match=r"IMG_7.jpg: ImageDescription " + message):
        read_exif_folder(tmp_path)
    # where EXIF states the value, the Mapillary field is not used, so not checked
    q = photo(tmp_path / "ok" / "a.jpg", 42.0, -83.0, bearing=1.0, h_error=2.0,
              description={field: value})  # fmt: skip
    assert read_exif(q).time_source == "DateTimeOriginal"


def test_bad_gps_positioning_error_names_the_photo(tmp_path: Path) -> None:
    p = photo(tmp_path / "z.jpg", 42.0, -83.0, h_error=0.0)
    with pytest.raises(ValueError, match=r"z.jpg: EXIF GPSHPositioningError: must be a finite "
                       r"number of metres > 0"):  # fmt: skip
        read_exif(p)


@pytest.mark.filterwarnings("ignore::kse.frontend.exif.ExifGpsWarning")  # Pz.jpg, checked once
def test_folder_without_times_takes_the_file_order_at_fps(tmp_path: Path) -> None:
    """No photo has a time (the phone-photo case of issue 27): every photo with GPS is kept, in
    name order, at t = i / fps, with a warning that says so; the heading is the track's."""
    g = Geod(ellps="WGS84")
    lon, lat, _ = g.fwd([-83.7134] * 4, [42.2936] * 4, [90.0] * 4, [5.0 * i for i in range(4)])
    folder = tmp_path / "street"
    for i in range(4):
        photo(folder / f"P{i}.jpg", lat[i], lon[i], None)
    photo(folder / "Pz.jpg", None, None, None)
    with pytest.warns(ExifTimeWarning, match=r"street: no capture time in any of its 4 photos "
                      r"with GPS .*the file order \(by name\) at 2 fps stands in for time -- "
                      r"references need none; for queries give the frame rate \(kse localize "
                      r"--fps\)"):  # fmt: skip
        with pytest.warns(ExifGpsWarning, match=r"1 of 5 photos left out: no EXIF GPS: Pz.jpg"):
            m = read_exif_folder(folder, fps=2.0)
    (tr,) = m.traversals
    assert tr.paths == ["P0.jpg", "P1.jpg", "P2.jpg", "P3.jpg"]
    np.testing.assert_array_equal(tr.t, [0.0, 0.5, 1.0, 1.5])
    assert tr.heading_source == "track"  # due east: 0 rad
    np.testing.assert_allclose(tr.heading, 0.0, atol=1e-3)
    assert tr.gps_sigma is None  # no photo states an accuracy
    with pytest.warns(ExifTimeWarning, match="at 10 fps"):  # the default, as kse localize's
        m = read_layout(folder, fps=None)
    np.testing.assert_allclose(m.traversals[0].t, [0.0, 0.1, 0.2, 0.3])
    with pytest.warns(ExifTimeWarning, match="at 25 fps"):
        np.testing.assert_allclose(read_layout(folder, fps=25).traversals[0].t[1], 0.04)
    for bad in (0.0, -1.0, float("nan"), float("inf"), "ten", True):
        with pytest.raises(ValueError, match=r"fps: must be a finite number of frames per "
                           r"second > 0, got"):  # fmt: skip
            read_exif_folder(folder, fps=bad)  # type: ignore[arg-type]


def test_photos_without_time_among_timed_ones_are_left_out(tmp_path: Path) -> None:
    photo(tmp_path / "d" / "a.jpg", 42.0, -83.0, "2023:05:01 12:30:15")
    photo(tmp_path / "d" / "b.jpg", 42.0001, -83.0, None)
    photo(tmp_path / "d" / "c.jpg", 42.0002, -83.0, "2023:05:01 12:30:16")
    with pytest.warns(ExifGpsWarning, match=r"1 of 3 photos left out: no time \(while 2 photos "
                      r"have one\): b.jpg"):  # fmt: skip
        m = read_exif_folder(tmp_path / "d")
    assert m.traversals[0].paths == ["a.jpg", "c.jpg"]
    np.testing.assert_array_equal(np.diff(m.traversals[0].t), [1.0])


def test_stated_gps_accuracy_becomes_the_traversal_gps_sigma(tmp_path: Path) -> None:
    """GPSHPositioningError, else MAPGPSAccuracyMeters, per photo, in the traversal's time order
    (the names are not); NaN where a photo states none; through the exif layout."""
    folder = tmp_path / "acc"
    photo(folder / "c.jpg", 42.0, -83.0, "2023:05:01 12:30:10", h_error=3.25)
    photo(folder / "a.jpg", 42.0001, -83.0, "2023:05:01 12:30:11")
    desc = {"MAPCaptureTime": "2023_05_01_12_30_12_000", "MAPGPSAccuracyMeters": 7}
    unknown = TiffImagePlugin.IFDRational(0, 0)  # EXIF's "unknown": Mapillary's value is used
    photo(folder / "b.jpg", 42.0002, -83.0, None, h_error=unknown, description=desc)
    (tr,) = read_layout(folder, layout="exif").traversals
    assert tr.paths == ["c.jpg", "a.jpg", "b.jpg"]
    np.testing.assert_array_equal(np.diff(tr.t), [1.0, 1.0])  # MAPCaptureTime is UTC
    assert tr.gps_sigma is not None
    np.testing.assert_array_equal(tr.gps_sigma, [3.25, np.nan, 7.0])


@pytest.mark.filterwarnings("ignore:no semantic labels")
def test_cli_indexes_a_geotagged_folder_without_times(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 27's refusal: `kse index --manifest FOLDER` on photos with EXIF GPS and no time
    indexes them as references in file order (a warning says so)."""
    from kse.cli import main as kse_main
    from kse.frontend.index import ReferenceIndex

    g = Geod(ellps="WGS84")
    lon, lat, _ = g.fwd([-83.7134] * 5, [42.2936] * 5, [0.0] * 5, [8.0 * i for i in range(5)])
    noise = rng.normal(size=(30, 90)).astype(np.float32)
    big = np.kron(noise, np.ones((4, 4), np.float32))  # blobs SIFT finds
    folder = tmp_path / "refs"
    for i in range(5):
        crop = big[:, 40 * i : 40 * i + 160]
        img = np.clip(128 + 60 * crop, 0, 255).astype(np.uint8)
        photo(folder / f"IMG_{i}.jpg", lat[i], lon[i], None, h_error=float(i + 1),
              pixels=np.stack([img] * 3, axis=-1))  # fmt: skip
    out = tmp_path / "idx"
    rc = kse_main(["index", "--manifest", str(folder), "--out", str(out), "--clusters", "4",
                   "--pca", "0", "--no-progress", "--jobs", "1"])  # fmt: skip
    assert rc == 0
    assert "the file order (by name) at 10 fps stands in for time" in capsys.readouterr().err
    idx = ReferenceIndex.load(out)
    assert len(idx) == 5
    np.testing.assert_allclose(idx.refs.xy[:, 1], [8.0 * i for i in range(5)], atol=0.01)
    # the stated accuracies reach the index (refs.npz), the dataset and the fixes' noise
    np.testing.assert_array_equal(idx.refs.gps_sigma, [1.0, 2.0, 3.0, 4.0, 5.0])  # type: ignore[arg-type]
    with np.load(out / "refs.npz") as z:
        assert "gps_sigma" in z
    _label_noise_reaches_the_fixes(folder, out, tmp_path)


def _label_noise_reaches_the_fixes(folder: Path, index_dir: Path, tmp_path: Path) -> None:
    """kse match on the photos (as queries, in file order) writes each fix's reference accuracy
    as fix_gps_sigma; kse.app.localize's mixtures are the model's plus that sigma^2 I (against
    the same run on the index without the accuracies)."""
    import torch

    from kse.app.localize import localize, with_label_noise
    from kse.cli import main as kse_main
    from kse.frontend.index import ReferenceIndex
    from kse.io.dataset import Dataset
    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model, load_model

    ds = tmp_path / "ds"
    rc = kse_main(["match", "--index", str(index_dir), "--manifest", str(folder), "--out",
                   str(ds), "--top-n", "2", "--min-inliers", "0", "--no-progress"])  # fmt: skip
    assert rc == 0
    tr = next(Dataset.open(ds).queries())
    ok = tr.ref_index >= 0  # type: ignore[operator]
    assert ok.sum() >= 3
    want = np.where(ok, tr.ref_index + 1.0, np.nan)  # type: ignore[operator]  # photo i states i + 1 m
    np.testing.assert_array_equal(tr.fix_gps_sigma, want)  # type: ignore[arg-type]
    assert tr.other_inliers is not None and tr.other_inliers.shape == (len(tr),)
    torch.manual_seed(0)
    net = KseNet(ModelConfig(k=2, len=32, point_widths=(8, 16), head_widths=(16,))).eval()
    model = load_model(export_model(net, tmp_path / "m.pt"))
    paths = sorted(p.name for p in folder.glob("*.jpg"))
    t = np.arange(len(paths), dtype=float)
    kw = {"top_n": 2, "min_inliers": 0, "progress": False}
    idx = ReferenceIndex.load(index_dir)
    with_sigma = localize(idx, model, paths, folder, t, **kw)  # type: ignore[arg-type]
    idx.refs.gps_sigma = None
    without = localize(idx, model, paths, folder, t, **kw)  # type: ignore[arg-type]
    np.testing.assert_array_equal(with_sigma.results.ref, without.results.ref)
    sig = np.where(with_sigma.results.ref >= 0, with_sigma.results.ref + 1.0, np.nan)
    np.testing.assert_allclose(with_sigma.mixtures, with_label_noise(without.mixtures, sig),
                               rtol=1e-12)  # fmt: skip
    assert not np.allclose(with_sigma.mixtures, without.mixtures)
