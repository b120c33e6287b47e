# SPDX-License-Identifier: Apache-2.0
"""Is an image file complete? Structural checks of JPEG and PNG files before decoding.

OpenCV decodes a truncated JPEG into a partly grey image and only libjpeg's stderr line
("Premature end of JPEG file") tells, and a truncated PNG may decode partially as well. So
before decoding, the file's structure is walked:

- **JPEG**: the marker segments from SOI, each skipped by its length (so an EXIF thumbnail,
  which has its own end-of-image marker, is not mistaken for the end), through the
  entropy-coded data of every scan (stuffed ``FF 00`` and restart markers skipped), up to the
  end-of-image marker ``FF D9``. Bytes after it (a phone's "motion photo" video) are allowed,
  and stray bytes before a marker are skipped as libjpeg skips them.
- **PNG**: the signature, then every chunk's length, type and CRC-32 up to ``IEND``, so a cut
  file and a flipped byte anywhere are both found.

Other formats are left to the decoder. Not detected: flipped bits inside a JPEG's compressed
data (JPEG has no checksum).
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

__all__ = ["decode_checked", "image_file_problem"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_TRUNCATED = "truncated JPEG: the file ends before its end-of-image marker (FF D9)"


def _skip_scan(b: bytes, i: int) -> int | None:
    """Index of the marker that ends the entropy-coded data starting at i, or None at EOF."""
    n = len(b)
    while True:
        j = b.find(b"\xff", i)
        if j < 0 or j + 1 >= n:
            return None
        nxt = b[j + 1]
        if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:  # stuffed byte or restart marker
            i = j + 2
            continue
        return j


def _jpeg_problem(b: bytes) -> str | None:
    n = len(b)
    i = 2  # after SOI
    while True:
        if i >= n:
            return _JPEG_TRUNCATED
        if b[i] != 0xFF:  # extraneous bytes before a marker: libjpeg skips them, so do we
            i = b.find(b"\xff", i)
            if i < 0:
                return _JPEG_TRUNCATED
        while i < n and b[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            return _JPEG_TRUNCATED
        marker = b[i]
        i += 1
        if marker == 0xD9:
            return None
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # standalone markers
            continue
        if i + 2 > n:
            return _JPEG_TRUNCATED
        length = (b[i] << 8) | b[i + 1]
        if length < 2:
            return f"corrupt JPEG: segment FF {marker:02X} at byte {i - 2} has length {length}"
        i += length
        if marker == 0xDA:  # start of scan: entropy-coded data up to the next marker
            if i > n:
                return _JPEG_TRUNCATED
            j = _skip_scan(b, i)
            if j is None:
                return _JPEG_TRUNCATED
            i = j


def _png_problem(b: bytes) -> str | None:
    n = len(b)
    i = len(_PNG_SIGNATURE)
    while True:
        if i + 12 > n:
            return "truncated PNG: the file ends before its IEND chunk"
        length = int.from_bytes(b[i : i + 4], "big")
        kind = b[i + 4 : i + 8]
        if length > 0x7FFFFFFF:
            return f"corrupt PNG: chunk at byte {i} has length {length}"
        end = i + 8 + length
        if end + 4 > n:
            return "truncated PNG: the file ends before its IEND chunk"
        crc = int.from_bytes(b[end : end + 4], "big")
        if zlib.crc32(b[i + 4 : end]) != crc:
            name = kind.decode("latin-1")
            return f"corrupt PNG: chunk {name!r} at byte {i} fails its CRC check"
        if kind == b"IEND":
            return None
        i = end + 4


def image_file_problem(data: bytes) -> str | None:
    """Why the bytes of a JPEG or PNG file are not a complete image (truncated, corrupt
    structure, failed CRC), or None (also for other formats, which the decoder judges)."""
    if data[:2] == b"\xff\xd8":
        return _jpeg_problem(data)
    if data[:8] == _PNG_SIGNATURE:
        return _png_problem(data)
    return None


def decode_checked(path: Path, flags: int, what: str, unreadable: str) -> Any:
    """The image file at ``path`` decoded by OpenCV with ``flags``, its bytes read once and
    checked first (image_file_problem); ValueError ``"{what}{problem}: {path}"`` for a
    truncated or corrupt file and ``"{unreadable}: {path}"`` when OpenCV cannot decode it."""
    import cv2
    import numpy as np

    data = path.read_bytes()
    problem = image_file_problem(data)
    if problem is not None:
        raise ValueError(f"{what}{problem}: {path}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise ValueError(f"{unreadable}: {path}")
    return img
