# SPDX-License-Identifier: Apache-2.0
"""kse.io.atomic.atomic_write: the content lands on success; on an exception the old file stays as
it was and no temporary file is left in the folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from kse.io.atomic import atomic_write, write_json_atomic, write_text_atomic


class Boom(Exception):
    pass


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_text_and_binary_success(tmp_path: Path) -> None:
    with atomic_write(tmp_path / "a.txt") as f:
        f.write("héllo\n")
    with atomic_write(tmp_path / "b.bin", "wb") as fb:
        fb.write(b"\x00\x01\xff")
    assert (tmp_path / "a.txt").read_text() == "héllo\n"
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01\xff"
    assert _listing(tmp_path) == ["a.txt", "b.bin"]


def test_newline_argument_is_passed_on(tmp_path: Path) -> None:
    with atomic_write(tmp_path / "c.csv", newline="") as f:
        f.write("a\r\nb\n")
    assert (tmp_path / "c.csv").read_bytes() == b"a\r\nb\n"


@pytest.mark.parametrize("mode", ["w", "wb", "path"])
def test_exception_keeps_old_file_and_leaves_no_temp(tmp_path: Path, mode: str) -> None:
    target = tmp_path / "keep.dat"
    target.write_bytes(b"old content")
    with pytest.raises(Boom), atomic_write(target, mode) as f:  # type: ignore[call-overload]
        if mode == "path":
            Path(f).write_bytes(b"new, half written")
        else:
            f.write("new" if mode == "w" else b"new")
        raise Boom
    assert target.read_bytes() == b"old content"
    assert _listing(tmp_path) == ["keep.dat"]


def test_exception_without_old_file_creates_nothing(tmp_path: Path) -> None:
    with pytest.raises(Boom), atomic_write(tmp_path / "new.json") as f:
        f.write("{")
        raise Boom
    assert _listing(tmp_path) == []


def test_path_mode_for_h5py_and_numpy(tmp_path: Path) -> None:
    a = np.arange(12.0).reshape(3, 4)
    with atomic_write(tmp_path / "x.h5", "path") as tmp:
        assert tmp.parent == tmp_path and tmp.name != "x.h5"
        with h5py.File(tmp, "w") as h:
            h.create_dataset("a", data=a)
    with h5py.File(tmp_path / "x.h5", "r") as h:
        np.testing.assert_array_equal(h["a"][()], a)
    with atomic_write(tmp_path / "y.npy", "wb") as fb:
        np.save(fb, a)
    np.testing.assert_array_equal(np.load(tmp_path / "y.npy"), a)
    assert _listing(tmp_path) == ["x.h5", "y.npy"]


def test_path_mode_writer_that_writes_nothing_replaces_nothing(tmp_path: Path) -> None:
    target = tmp_path / "m.h5"
    target.write_bytes(b"old")
    with atomic_write(target, "path") as tmp:
        tmp.unlink()
    assert target.read_bytes() == b"old"
    assert _listing(tmp_path) == ["m.h5"]


def test_replace_overwrites_and_mode_is_not_0600(tmp_path: Path) -> None:
    target = tmp_path / "s.json"
    write_json_atomic(target, {"a": 1})
    write_json_atomic(target, {"a": [1, 2]})
    assert json.loads(target.read_text()) == {"a": [1, 2]}
    assert target.read_text() == json.dumps({"a": [1, 2]}, indent=2) + "\n"
    umask = os.umask(0o022)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would make it, not 0600
    write_text_atomic(tmp_path / "t.md", "x")
    assert (tmp_path / "t.md").read_text() == "x"


def test_bad_mode(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mode"):
        atomic_write(tmp_path / "z", "a")  # type: ignore[call-overload]
