# SPDX-License-Identifier: Apache-2.0
"""Atomic file writes: the one temp-file-and-rename of the package.

``atomic_write(path)`` writes to a temporary sibling of ``path`` (same directory, so the final
``os.replace`` is a rename on one file system), fsyncs it and replaces ``path`` only when the
block ends without an exception; on any exception the temporary file is removed and an existing
``path`` is left as it was. Modes: ``"w"`` (text), ``"wb"`` (binary) yield an open file;
``"path"`` yields the temporary path itself (an empty file), for writers that want a file name
(h5py, torch.save, torch.jit.save, matplotlib's savefig); a writer that deletes it and writes
nothing leaves ``path`` untouched. ``check_sha256`` is the one checksum comparison of the
file formats that carry a SHA-256 of their payload (models, checkpoints; docs/kse-net.md). This
module imports only the standard library.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import IO, Any, Literal, overload

__all__ = ["atomic_write", "check_sha256", "write_json_atomic", "write_text_atomic"]


def _temp_sibling(path: Path) -> Path:
    try:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # name the file the caller asked for, not the temporary one
        raise type(exc)(exc.errno, exc.strerror, str(path)) from exc
    os.close(fd)
    umask = os.umask(0o022)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the final file the usual mode
    return Path(tmp)


def _fsync_path(path: Path) -> None:
    if path.is_file():
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@overload
def atomic_write(
    path: str | os.PathLike[str],
    mode: Literal["w"] = ...,
    *,
    encoding: str | None = ...,
    newline: str | None = ...,
) -> AbstractContextManager[IO[str]]: ...
@overload
def atomic_write(
    path: str | os.PathLike[str],
    mode: Literal["wb"],
    *,
    encoding: None = ...,
    newline: None = ...,
) -> AbstractContextManager[IO[bytes]]: ...
@overload
def atomic_write(
    path: str | os.PathLike[str],
    mode: Literal["path"],
    *,
    encoding: None = ...,
    newline: None = ...,
) -> AbstractContextManager[Path]: ...
def atomic_write(
    path: str | os.PathLike[str],
    mode: str = "w",
    *,
    encoding: str | None = None,
    newline: str | None = None,
) -> AbstractContextManager[Any]:
    """Context manager: write ``path`` atomically (see the module doc)."""
    if mode not in ("w", "wb", "path"):
        raise ValueError(f"mode must be 'w', 'wb' or 'path', got {mode!r}")
    return _atomic(Path(path), mode, encoding, newline)


@contextmanager
def _atomic(path: Path, mode: str, encoding: str | None, newline: str | None) -> Iterator[Any]:
    tmp = _temp_sibling(path)
    try:
        if mode == "path":
            yield tmp
            if not tmp.exists():
                return  # the writer removed the file and wrote none: nothing to replace
            _fsync_path(tmp)
        else:
            with open(tmp, mode, encoding=encoding, newline=newline) as f:
                yield f
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    with atomic_write(path) as f:
        f.write(text)


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def check_sha256(
    path: str | os.PathLike[str], expected: object, got: str, field: str = "sha256"
) -> None:
    """ValueError naming ``path`` unless ``expected`` (as stored in the file, under ``field``)
    equals ``got`` (the SHA-256 hex digest computed from the file's payload)."""
    if not (isinstance(expected, str) and len(expected) == 64):
        raise ValueError(f"{path}: {field}: must be a 64-digit hex string, got {expected!r}")
    if expected.lower() != got:
        raise ValueError(
            f"{path}: checksum mismatch (file corrupted or modified): expected {expected}, "
            f"got {got}"
        )
