# SPDX-License-Identifier: Apache-2.0
"""The papercuts of issue 33 (and issue 27's "say why"), each through the CLI: the ROS 2 bag's
file carries the bag's name."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import numpy as np

from kse.cli import main as kse_main

# -- 1. the ROS 2 bag's file name ------------------------------------------------------------


def _check_bag(bag: Path) -> dict[str, int]:
    """The bag folder holds metadata.yaml and <basename>_0.db3, listed under that name, no
    dotfile (here or beside it); rosbags reads it back. Returns the message count per topic."""
    from rosbags.rosbag2 import Reader
    from ruamel.yaml import YAML

    name = f"{bag.name}_0.db3"
    assert sorted(p.name for p in bag.iterdir()) == sorted([name, "metadata.yaml"])
    assert not [p for p in bag.parent.iterdir() if p.name.startswith(".")]
    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == [name]
    assert [f["path"] for f in info["files"]] == [name]
    with sqlite3.connect(bag / name) as db:  # the copy of the metadata inside the file
        (inner,) = db.execute("SELECT metadata FROM metadata").fetchone()
    assert YAML(typ="safe").load(inner)["relative_file_paths"] == [name]
    counts: dict[str, int] = {}
    with Reader(bag) as r:  # read back by its final name (metadata.yaml lists it)
        for conn, _, _ in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def test_rosbag_file_carries_the_bag_name(tmp_path: Path) -> None:
    rows = ["t,x,y,w0,sx0,sy0,rho0"] + [f"{i},{2.0 * i},{0.1 * i},1,1.5,2.5,0" for i in range(12)]
    (tmp_path / "in.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "runs"
    out.mkdir()
    bag = out / "drive_42"
    args = ["track", str(tmp_path / "in.csv"), str(tmp_path / "o.csv"), "--filter", "spf"]
    assert kse_main([*args, "--rosbag", str(bag)]) == 0
    track = np.genfromtxt(tmp_path / "o.csv", delimiter=",", names=True)
    n = int(np.sum(track["initialized"] > 0))
    assert n > 0 and _check_bag(bag) == {"/kse/pose": n}
    # written again (replaced in place), and given with a trailing slash: the same name
    assert kse_main([*args, "--rosbag", str(bag) + os.sep]) == 0
    assert _check_bag(bag) == {"/kse/pose": n}
