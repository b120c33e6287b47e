# SPDX-License-Identifier: Apache-2.0
"""Dataset layouts (kse.frontend.layouts) on fixtures written here: the VPR benchmark folder
(VG names), Mapillary SLS csv files and a NetVLAD dbStruct .mat written with scipy.io.savemat in
the nested shape of the real files. Positions against pyproj's forward UTM and the closed form
of transverse Mercator on its central meridian; the CLI end to end on a VPR folder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyproj import Geod, Transformer

from kse.cli import main as kse_main
from kse.frontend import LocalFrame
from kse.frontend.layouts import (
    detect_layout,
    parse_utm_zone,
    parse_vpr_name,
    read_dbstruct,
    read_layout,
    read_sls,
    read_vpr,
    utm_epsg,
    utm_to_latlon,
)

BANDS = "CDEFGHJKLMNPQRSTUVWX"
PITTSBURGH = (40.4406, -79.9959)


def utm_of(lat: float, lon: float) -> tuple[float, float, int, str]:
    """Easting, northing, zone, band letter of a point: pyproj forward (the oracle)."""
    zone = int((lon + 180) // 6) + 1
    letter = BANDS[int((lat + 80) // 8)]
    epsg = (32600 if lat >= 0 else 32700) + zone
    e, n = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True).transform(lon, lat)
    return float(e), float(n), zone, letter


def vg_name(lat: float, lon: float, heading: int | None = None, stamp: str = "") -> str:
    """A VG-format name as VPR-datasets-downloader formats it (UTM to 2 decimals, lat/lon 5)."""
    e, n, zone, letter = utm_of(lat, lon)
    hd = f"{heading:03d}" if heading is not None else ""
    return f"@{e:.2f}@{n:.2f}@{zone:02d}@{letter}@{lat:.5f}@{lon:.5f}@pano@@{hd}@@@@{stamp}@@.jpg"


def touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def walk(lat0: float, lon0: float, n: int, step: float, az: float = 60.0) -> np.ndarray:
    g = Geod(ellps="WGS84")
    lon, lat, _ = g.fwd([lon0] * n, [lat0] * n, [az] * n, [step * i for i in range(n)])
    return np.stack([lat, lon], axis=1)


# -- UTM -----------------------------------------------------------------------------------------


def test_utm_zone_parsing_and_epsg() -> None:
    assert parse_utm_zone("17T") == (17, "T") and parse_utm_zone(" 54 s ") == (54, "S")
    assert utm_epsg(17, "T") == 32617 and utm_epsg(54, "S") == 32654  # band S is north
    assert utm_epsg(34, "H") == 32734
    for bad in ("17", "61T", "0T", "17I", "17O", "T17", ""):
        with pytest.raises(ValueError, match="--utm-zone: a UTM zone"):
            parse_utm_zone(bad)


def test_utm_closed_form_on_the_central_meridian() -> None:
    """On its central meridian transverse Mercator has easting 500 km and northing k0 times
    the meridian arc (a geodesic along the meridian: pyproj.Geod.inv); south of the equator a
    false northing of 10,000 km is added."""
    g = Geod(ellps="WGS84")
    for lat, zone, letter in ((40.4406, 17, "T"), (35.68, 54, "S"), (-33.9, 34, "H")):
        cm = -183.0 + 6.0 * zone
        _, _, arc = g.inv(cm, 0.0, cm, lat)
        north = 0.9996 * arc if lat >= 0 else 10_000_000.0 - 0.9996 * arc
        la, lo = utm_to_latlon([500_000.0], [north], zone, letter)
        assert abs(la[0] - lat) < 1e-8 and abs(lo[0] - cm) < 1e-9


def test_utm_round_trip_and_band_check(rng: np.random.Generator) -> None:
    lat = PITTSBURGH[0] + rng.uniform(-0.2, 0.2, 50)
    lon = PITTSBURGH[1] + rng.uniform(-0.2, 0.2, 50)
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32617", always_xy=True).transform(lon, lat)
    la, lo = utm_to_latlon(e, n, 17, "T")
    np.testing.assert_allclose(la, lat, atol=1e-9)
    np.testing.assert_allclose(lo, lon, atol=1e-9)
    with pytest.raises(ValueError, match="outside band N .* not N/S for the hemisphere"):
        utm_to_latlon(e, n, 17, "N")  # "N" for north is the band 0..8 degrees
    with pytest.raises(ValueError, match="outside band"):
        utm_to_latlon(e, n, 17, "G")  # southern hemisphere: another place altogether


# -- VPR -----------------------------------------------------------------------------------------


def test_vpr_name_fields() -> None:
    name = "@583881.12@4477778.31@17@T@40.44060@-79.99590@p@03@090@@@@20190101_123000@n@.jpg"
    f = parse_vpr_name("x/" + name)
    assert f["east"] == 583881.12 and f["zone"] == 17 and f["letter"] == "T"
    assert f["lat"] == 40.4406 and f["heading"] == 90.0
    assert f["time"] == pytest.approx(1546345800.0)  # 2019-01-01 12:30:00 UTC
    g = parse_vpr_name("@10.5@20.25@.jpg")  # the minimal name of VPR-methods-evaluation
    assert g["east"] == 10.5 and g["zone"] is None and g["lat"] is None and g["time"] is None
    for bad in ("photo.jpg", "@x@1@.jpg", "a@1@2@.jpg"):
        with pytest.raises(ValueError, match="VPR image name"):
            parse_vpr_name(bad)


def test_vpr_layout_positions_times_headings(tmp_path: Path) -> None:
    root = tmp_path / "pitts30k"
    split = root / "images" / "test"
    db = walk(*PITTSBURGH, 6, 5.0)
    qs = walk(*PITTSBURGH, 3, 7.0, az=61.0)
    for i, (la, lo) in enumerate(db):
        touch(split / "database" / vg_name(la, lo, heading=60, stamp=f"20190101_1230{i:02d}"))
    for la, lo in qs:
        touch(split / "queries" / vg_name(la, lo))
    touch(root / "images" / "val" / "database" / vg_name(*db[0]))
    assert detect_layout(root) == "vpr" and detect_layout(split) == "vpr"
    m = read_vpr(root, split="test")
    assert [t.name for t in m.traversals] == ["pitts30k_test_database", "pitts30k_test_queries"]
    ref, q = m.traversals
    assert (ref.role, q.role) == ("reference", "query") and m.root == split
    frame = LocalFrame(float(db[0, 0]), float(db[0, 1]))  # the first reference image
    assert m.frame is not None and abs(m.frame.lat0 - db[0, 0]) < 1e-6
    # from the UTM fields (2 decimals: 1 cm), not the 5-decimal lat/lon (about 1 m)
    np.testing.assert_allclose(ref.xy, frame.to_xy(db[:, 0], db[:, 1]), atol=0.05)
    np.testing.assert_allclose(q.xy, frame.to_xy(qs[:, 0], qs[:, 1]), atol=0.05)
    assert ref.heading_source == "manifest"
    np.testing.assert_allclose(ref.heading, np.deg2rad(30.0))  # compass 60 -> 30 CCW from east
    np.testing.assert_allclose(np.diff(ref.t), 1.0)
    assert q.heading_source == "none" and np.all(q.heading == 0)
    np.testing.assert_array_equal(q.t, [0.0, 1.0, 2.0])  # no stamps: the listing order
    assert all((split / p).is_file() for p in ref.paths + q.paths)
    with pytest.raises(ValueError, match="no split 'train'.*found: test, val"):
        read_vpr(root, split="train")


def test_vpr_layout_errors_name_the_files(tmp_path: Path) -> None:
    d = tmp_path / "ds"
    la, lo = PITTSBURGH
    touch(d / "database" / vg_name(la, lo))
    touch(d / "database" / "IMG_0001.jpg")
    with pytest.raises(ValueError, match=r"1 image name\(s\) without .*IMG_0001.jpg"):
        read_vpr(d)
    (d / "database" / "IMG_0001.jpg").unlink()
    e, n, _, _ = utm_of(la, lo)
    touch(d / "database" / f"@{e:.2f}@{n:.2f}@18@T@{la:.5f}@{lo:.5f}@@.jpg")  # wrong zone
    with pytest.raises(ValueError, match="outside band|m apart"):
        read_vpr(d)
    for p in (d / "database").iterdir():
        p.unlink()
    touch(d / "database" / f"@{e:.2f}@{n:.2f}@@@@@.jpg")  # UTM without zone nor lat/lon
    with pytest.raises(ValueError, match="neither a UTM zone nor lat/lon"):
        read_vpr(d)


# -- Mapillary SLS -------------------------------------------------------------------------------


def _write_sls(folder: Path, ll: np.ndarray, t0_ms: int, night: bool, with_raw: bool) -> None:
    folder.mkdir(parents=True)
    keys = [f"k{folder.name}{i:03d}" for i in range(len(ll))]
    raw = [",key,lon,lat,ca,captured_at,pano"]
    post = [",key,easting,northing,night,control_panel,view_direction,unique_cluster"]
    for i, (k, (la, lo)) in enumerate(zip(keys, ll.tolist(), strict=True)):
        pano = "True" if i == 2 else "False"
        raw.append(f"{i},{k},{lo!r},{la!r},{90.0 + i},{t0_ms + 1500 * (len(ll) - i)},{pano}")
        e, n, _, _ = utm_of(la, lo)
        post.append(f"{i},{k},{e!r},{n!r},{night},False,Forward,{i}")
        touch(folder / "images" / f"{k}.jpg")
    if with_raw:
        (folder / "raw.csv").write_text("\n".join(raw) + "\n")
    (folder / "postprocessed.csv").write_text("\n".join(post) + "\n")


def test_sls_layout(tmp_path: Path) -> None:
    city = tmp_path / "train_val" / "zurich"
    zurich = (47.3769, 8.5417)
    db, qs = walk(*zurich, 5, 4.0), walk(*zurich, 4, 4.0, az=62.0)
    _write_sls(city / "database", db, 1_500_000_000_000, False, True)
    _write_sls(city / "query", qs, 1_600_000_000_000, True, True)
    for p in (tmp_path / "train_val", city, city / "query", city / "query" / "raw.csv"):
        assert detect_layout(p) == "sls"
    m = read_sls(city)
    ref, q = m.traversals
    assert (ref.name, ref.role, ref.condition) == ("zurich_database", "reference", "day")
    assert (q.name, q.role, q.condition) == ("zurich_query", "query", "night")
    assert len(ref) == 4 and not any("kdatabase002" in p for p in ref.paths)  # pano left out
    keep = [4, 3, 1, 0]  # time order: captured_at falls with the row here
    frame = LocalFrame(float(db[4, 0]), float(db[4, 1]))
    np.testing.assert_allclose(ref.xy, frame.to_xy(db[keep, 0], db[keep, 1]), atol=1e-6)
    np.testing.assert_allclose(ref.t, (1_500_000_000_000 + 1500 * np.array([1, 2, 4, 5])) / 1e3)
    assert ref.heading_source == "manifest"
    np.testing.assert_allclose(ref.heading, np.deg2rad(90.0 - (90.0 + np.array(keep))))
    assert ref.paths[0] == "database/images/kdatabase004.jpg"
    # a whole SLS root reads the same city
    assert [t.name for t in read_sls(tmp_path / "train_val").traversals] == [
        "zurich_database",
        "zurich_query",
    ]


def test_sls_from_utm_needs_the_zone(tmp_path: Path) -> None:
    folder = tmp_path / "zurich" / "database"
    ll = walk(47.3769, 8.5417, 4, 4.0)
    _write_sls(folder, ll, 1_500_000_000_000, False, with_raw=False)
    with pytest.raises(ValueError, match="postprocessed.csv: UTM easting/northing without lat"):
        read_sls(folder)
    m = read_sls(folder, utm_zone="32T")
    (tr,) = m.traversals
    assert tr.heading_source == "none" and np.all(tr.t == np.arange(4))
    frame = LocalFrame(float(ll[0, 0]), float(ll[0, 1]))
    np.testing.assert_allclose(tr.xy, frame.to_xy(ll[:, 0], ll[:, 1]), atol=1e-6)
    (folder / "postprocessed.csv").write_text(",key,easting,northing\n0,a,zz,1\n")
    with pytest.raises(ValueError, match=r"postprocessed.csv:2: column 3 'easting'"):
        read_sls(folder, utm_zone="32T")


# -- NetVLAD dbStruct ----------------------------------------------------------------------------


def _write_dbstruct(path: Path, db_names: list[str], utm_db: np.ndarray, q_names: list[str],
                    utm_q: np.ndarray) -> None:  # fmt: skip
    """A dbStruct as NetVLAD's .mat files hold it: a 1x1 struct with cell arrays of names
    (N x 1) and 2 x N UTM matrices, plus the counts and thresholds."""
    from scipy.io import savemat

    def cell(names: list[str]) -> np.ndarray:
        c = np.empty((len(names), 1), dtype=object)
        for i, s in enumerate(names):
            c[i, 0] = s
        return c

    s = {
        "whichSet": "test",
        "dbImageFns": cell(db_names),
        "utmDb": utm_db.T,
        "qImageFns": cell(q_names),
        "utmQ": utm_q.T,
        "numImages": float(len(db_names)),
        "numQueries": float(len(q_names)),
        "posDistThr": 25.0,
        "posDistSqThr": 625.0,
        "nonTrivPosDistSqThr": 100.0,
    }
    savemat(str(path), {"dbStruct": s})


def test_dbstruct_mat(tmp_path: Path) -> None:
    from scipy.io import loadmat

    db, qs = walk(*PITTSBURGH, 4, 6.0), walk(*PITTSBURGH, 2, 9.0)
    utm_db = np.array([utm_of(*p)[:2] for p in db])
    utm_q = np.array([utm_of(*p)[:2] for p in qs])
    db_names = [f"000/00000{i}_pitch1_yaw1.jpg" for i in range(4)]
    q_names = [f"000/00000{i}_pitch1_yaw3.jpg" for i in range(2)]
    mat = tmp_path / "pitts30k_test.mat"
    _write_dbstruct(mat, db_names, utm_db, q_names, utm_q)
    s = loadmat(str(mat))["dbStruct"].item()  # the shape VPR-datasets-downloader reads
    assert s[1][0][0].item() == db_names[0] and s[2].shape == (2, 4)
    touch(tmp_path / db_names[1].replace(".jpg", ".png"))  # shipped as PNG (Tokyo 24/7)
    touch(tmp_path / "queries_real" / q_names[0])  # Pittsburgh's query folder
    assert detect_layout(mat) == "dbstruct"
    with pytest.raises(ValueError, match="--utm-zone .*17T for Pittsburgh"):
        read_dbstruct(mat, None)
    m = read_dbstruct(mat, "17T")
    ref, q = m.traversals
    assert (ref.name, q.name, ref.role, q.role) == ("test_db", "test_q", "reference", "query")
    assert ref.paths[1].endswith(".png") and q.paths[0].startswith("queries_real/")
    assert ref.paths[0] == db_names[0]  # not on disk: kept as listed (the image check names it)
    frame = LocalFrame(float(db[0, 0]), float(db[0, 1]))
    np.testing.assert_allclose(ref.xy, frame.to_xy(db[:, 0], db[:, 1]), atol=1e-6)
    np.testing.assert_allclose(q.xy, frame.to_xy(qs[:, 0], qs[:, 1]), atol=1e-6)
    assert ref.heading_source == "none" and np.all(ref.t == np.arange(4))
    with pytest.raises(ValueError, match="outside band R"):
        read_dbstruct(mat, "17R")  # Pittsburgh is band T (40-48 N; R is 24-32 N)
    from scipy.io import savemat

    savemat(str(tmp_path / "other.mat"), {"x": 1.0})
    with pytest.raises(ValueError, match="no variable 'dbStruct'"):
        read_layout(tmp_path / "other.mat", utm_zone="17T")


# -- the CLI on a VPR folder ---------------------------------------------------------------------


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A grey texture with structure at several scales (blobs SIFT finds again)."""
    img = np.zeros((h, w), np.float32)
    for s in (3, 7, 15):
        noise = rng.normal(size=(h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(noise, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)[:h, :w]
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


@pytest.mark.filterwarnings("ignore:no semantic labels")
def test_cli_index_and_match_a_vpr_folder(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    """kse index / kse match take the VPR folder itself; kse match prints Recall@N and writes
    it into match_summary.json; the dataset's query positions are the names' (pyproj)."""
    root = tmp_path / "toy"
    pano = _texture(rng, 200, 1400)
    db, qs = walk(*PITTSBURGH, 8, 30.0), walk(*PITTSBURGH, 4, 60.0)
    for i, (la, lo) in enumerate(db):
        f = root / "database" / vg_name(la, lo)
        f.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(f), pano[:, 160 * i : 160 * i + 200])
    for j, (la, lo) in enumerate(qs):  # the place of database image 2j, shifted and noisier
        crop = pano[:, 320 * j + 6 : 320 * j + 206].astype(np.float32)
        crop += rng.normal(0, 4, crop.shape)
        f = root / "queries" / vg_name(la, lo)
        f.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(f), np.clip(crop, 0, 255).astype(np.uint8))
    idx, out = tmp_path / "idx", tmp_path / "ds"
    common = ["--no-progress", "--jobs", "1"]
    assert kse_main(["index", "--manifest", str(root), "--out", str(idx), "--clusters", "8",
                     "--pca", "0", *common]) == 0  # fmt: skip
    assert kse_main(["match", "--index", str(idx), "--manifest", str(root), "--out", str(out),
                     "--top-n", "5", "--min-inliers", "10", *common]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "toy_queries: retrieval R@1/5 25 m" in text
    summary = json.loads((out / "match_summary.json").read_text())["traversals"]["toy_queries"]
    assert summary["n_queries"] == 4
    rec = summary["recall_verified"]["recall"]
    assert rec["25"]["20"] is None and rec["25"]["10"] is None  # only 5 candidates
    assert rec["25"]["1"] == 1.0  # every query verifies its own place first
    assert summary["recall_retrieval"]["recall"]["25"]["5"] == 1.0  # all 8 places: the top 5
    from kse.io.dataset import Dataset

    tr = Dataset.open(out).load("toy_queries")
    frame = LocalFrame(float(db[0, 0]), float(db[0, 1]))
    np.testing.assert_allclose(tr.gt_xy, frame.to_xy(qs[:, 0], qs[:, 1]), atol=0.05)
