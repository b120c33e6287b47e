# SPDX-License-Identifier: Apache-2.0
"""Validation of dataset manifests and traversal files (issue 11), and of the image manifest
CSV's optional gps_sigma column (issue 27): every bad file is a
ValueError naming the file and the field, never a KeyError / TypeError / OSError traceback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from kse.io.dataset import Dataset
from test_train import make_toy_dataset


@pytest.fixture
def ds_dir(tmp_path: Path) -> Path:
    make_toy_dataset(tmp_path / "ds", 3)
    return tmp_path / "ds"


def edit_manifest(root: Path, edit: Any) -> None:
    mf = root / "manifest.json"
    manifest = json.loads(mf.read_text())
    edit(manifest)
    mf.write_text(json.dumps(manifest))


def test_the_fixture_dataset_opens(ds_dir: Path) -> None:
    ds = Dataset.open(ds_dir)
    assert ds.references() == ["ref"] and ds.names(role="query") == ["q_train", "q_val"]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.pop("traversals"), r"traversals: missing"),
        (lambda m: m.update(traversals=None), r"traversals: must be a list, got None"),
        (lambda m: m.update(traversals={"a": 1}), r"traversals: must be a list"),
        (lambda m: m["traversals"][1].pop("file"), r"traversals\[1\]\.file: missing"),
        (lambda m: m["traversals"][0].pop("role"), r"traversals\[0\]\.role: missing"),
        (lambda m: m["traversals"][2].pop("split"), r"traversals\[2\]\.split: missing"),
        (lambda m: m["traversals"][0].pop("name"), r"traversals\[0\]\.name: missing"),
        (lambda m: m["traversals"][0].pop("condition"), r"traversals\[0\]\.condition: missing"),
        (lambda m: m["traversals"][0].update(file=3), r"traversals\[0\]\.file: must be a non-"),
        (lambda m: m["traversals"][1].update(role="x"), r"traversals\[1\]\.role: must be one of"),
        (lambda m: m["traversals"][1].update(split="x"), r"traversals\[1\]\.split: must be one"),
        (lambda m: m["traversals"][1].update(count=-1), r"traversals\[1\]\.count: must be a non"),
        (lambda m: m["traversals"].append(m["traversals"][0]), r"traversals\[3\]\.name: must be "),
        (lambda m: m["traversals"].__setitem__(0, "x"), r"traversals\[0\]: must be an object"),
        (lambda m: m.update(version=99), r"version: must be <= 1 \(newer than this kse\), got 99"),
        (lambda m: m.update(version="1"), r"version: must be a positive integer, got '1'"),
        (lambda m: m.pop("version"), r"version: must be a positive integer, got None"),
        (lambda m: m.update(format="other"), r"not a kse-dataset manifest"),
        (lambda m: m.update(class_table="x"), r"class_table: must be 'cityscapes-19'"),
    ],
)
def test_bad_manifest_is_a_value_error_naming_file_and_field(
    ds_dir: Path, edit: Any, message: str
) -> None:
    edit_manifest(ds_dir, edit)
    with pytest.raises(ValueError, match=r"ds/manifest\.json: " + message):
        Dataset.open(ds_dir)


@pytest.mark.parametrize("text", ["{not json", "", "[1, 2", "\xff\xfe"])
def test_manifest_that_is_not_json_names_the_file(ds_dir: Path, text: str) -> None:
    (ds_dir / "manifest.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(ValueError, match=r"ds/manifest\.json: not valid JSON"):
        Dataset.open(ds_dir)
    (ds_dir / "manifest.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"ds/manifest\.json: not a kse-dataset manifest"):
        Dataset.open(ds_dir)


def test_corrupt_hdf5_chunk_is_a_value_error_naming_file_and_dataset(ds_dir: Path) -> None:
    path = ds_dir / "q_train.h5"
    before = Dataset.open(ds_dir).load("q_train").kp_q
    with h5py.File(path, "r") as f:
        d = f["kp_q"]
        assert d.compression == "gzip"
        info = d.id.get_chunk_info(0)
    data = bytearray(path.read_bytes())
    data[info.byte_offset + info.size // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"ds/q_train\.h5: kp_q: cannot read the data"):
        Dataset.open(ds_dir).load("q_train")
    assert before is not None and before.shape[0] > 2048  # the chunk held real matches


def test_traversal_file_rule_and_attribute_errors_name_the_file(ds_dir: Path) -> None:
    path = ds_dir / "q_val.h5"
    with h5py.File(path, "r+") as f:
        del f.attrs["condition"]
    with pytest.raises(ValueError, match=r"ds/q_val\.h5: attribute 'condition': missing"):
        Dataset.open(ds_dir).load("q_val")
    with h5py.File(path, "r+") as f:
        f.attrs["condition"] = "night"
        t = f["t"][()]
        del f["t"]
        f["t"] = t[::-1]
    with pytest.raises(ValueError, match=r"ds/q_val\.h5: t must be strictly increasing"):
        Dataset.open(ds_dir).load("q_val")
    with h5py.File(path, "r+") as f:
        del f["t"]
        f["t"] = t
        f.attrs["image_size"] = np.array([1, 2, 3], np.int32)
    with pytest.raises(ValueError, match=r"ds/q_val\.h5: attribute 'image_size': must be"):
        Dataset.open(ds_dir).load("q_val")


# -- the image manifest CSV's optional gps_sigma column (kse.frontend.manifest) ----------------


def test_image_manifest_gps_sigma_column_round_trips(tmp_path: Path) -> None:
    """gps_sigma: metres per image, an empty cell unknown (NaN), rows sorted by time with it;
    write_manifest writes it back (empty where NaN); a manifest without it reads as before."""
    from kse.frontend.manifest import read_manifest, write_manifest

    src = tmp_path / "drive.csv"
    src.write_text(
        "path,timestamp,x,y,heading,gps_sigma\n"
        "b.jpg,2.0,1.0,0.0,0.0,\n"
        "a.jpg,1.0,0.0,0.0,0.0,2.5\n"
        "c.jpg,3.0,2.0,0.0,0.0,0.75\n"
    )
    (tr,) = read_manifest(src).traversals
    assert tr.paths == ["a.jpg", "b.jpg", "c.jpg"]
    assert tr.gps_sigma is not None
    np.testing.assert_array_equal(tr.gps_sigma, [2.5, np.nan, 0.75])
    out = tmp_path / "again.csv"
    write_manifest(out, [tr])
    assert out.read_text().splitlines()[0].endswith(",gps_sigma")
    assert out.read_text().splitlines()[2].endswith(",")  # b.jpg: unknown
    (back,) = read_manifest(out).traversals
    np.testing.assert_array_equal(back.gps_sigma, [2.5, np.nan, 0.75])
    old = tmp_path / "old.csv"
    old.write_text("path,timestamp,x,y\na.jpg,1.0,0.0,0.0\nb.jpg,2.0,1.0,0.0\n")
    (o,) = read_manifest(old).traversals
    assert o.gps_sigma is None
    write_manifest(tmp_path / "old2.csv", [o])
    assert "gps_sigma" not in (tmp_path / "old2.csv").read_text()


@pytest.mark.parametrize(
    ("cell", "message"),
    [
        ("-1", r"drive.csv:3: column 5 'GPS_Sigma': must be metres > 0 \(or empty: unknown\), "
               r"got -1.0"),
        ("0", r"drive.csv:3: column 5 'GPS_Sigma': must be metres > 0"),
        ("inf", r"drive.csv:3: column 5 'GPS_Sigma': must be finite, got 'inf'"),
        ("two", r"drive.csv:3: column 5 'GPS_Sigma': must be a number, got 'two'"),
    ],
)  # fmt: skip
def test_image_manifest_bad_gps_sigma_names_file_line_and_column(
    tmp_path: Path, cell: str, message: str
) -> None:
    from kse.frontend.manifest import read_manifest

    src = tmp_path / "drive.csv"
    src.write_text(f"path,timestamp,x,y,GPS_Sigma\na.jpg,1,0,0,1\nb.jpg,2,1,0,{cell}\n")
    with pytest.raises(ValueError, match=message):
        read_manifest(src)


def test_write_manifest_checks_gps_sigma(tmp_path: Path) -> None:
    from kse.frontend.manifest import ManifestTraversal, write_manifest

    tr = ManifestTraversal("d", "unknown", None, ["a.jpg", "b.jpg"], np.array([0.0, 1.0]),
                           np.zeros((2, 2)), np.zeros(2), "manifest", np.array([1.0]))  # fmt: skip
    with pytest.raises(ValueError, match=r"traversal 'd': gps_sigma must have one value per "
                       r"image \(2,\), got shape \(1,\)"):  # fmt: skip
        write_manifest(tmp_path / "m.csv", [tr])
    tr.gps_sigma = np.array([1.0, -2.0])
    with pytest.raises(ValueError, match=r"gps_sigma of b.jpg must be metres > 0 or NaN"):
        write_manifest(tmp_path / "m.csv", [tr])
    assert not (tmp_path / "m.csv").exists()
