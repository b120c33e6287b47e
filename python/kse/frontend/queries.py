# SPDX-License-Identifier: Apache-2.0
"""Query images for localization: one traversal from a manifest (time stamps, positions, heading)
or from an image folder at a frame rate (docs/frontend.md)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kse.frontend.index import ReferenceIndex
from kse.frontend.manifest import Manifest, ManifestTraversal, read_manifest

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}

__all__ = [
    "IMAGE_SUFFIXES",
    "QueryImages",
    "check_same_frame",
    "list_images",
    "query_images",
    "query_traversals",
    "read_query_images",
]


def check_same_frame(idx_frame: Any, m: Manifest) -> None:
    """ValueError when the index uses local x/y and the manifest gives lat/lon."""
    if idx_frame is None and m.frame is not None:
        raise ValueError(
            f"{m.source}: the index was built from local x/y positions, the queries give "
            "lat/lon: give the queries as x/y in the same frame"
        )


def query_traversals(m: Manifest) -> list[ManifestTraversal]:
    travs = m.select("query")
    if not travs:
        raise ValueError(f"{m.source}: no query traversals")
    return travs


def list_images(folder: Path) -> list[str]:
    """Image files under folder (recursively, sorted), relative to it."""
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder not found: {folder}")
    files = sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
    )
    if not files:
        raise ValueError(f"{folder}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    return files


@dataclass
class QueryImages:
    """One query traversal: paths (relative to root), time stamps, and from a manifest its
    positions (the index's frame) and, when the manifest has a heading column, its heading."""

    paths: list[str]
    root: Path
    t: np.ndarray
    gps: np.ndarray | None = None
    heading: np.ndarray | None = None


def read_query_images(
    index: ReferenceIndex,
    images: str | os.PathLike[str] | None = None,
    manifest: str | os.PathLike[str] | None = None,
    fps: float = 10.0,
) -> QueryImages:
    """One query traversal from a manifest (its time stamps, positions and heading column) or
    else from an image folder at ``fps``."""
    if manifest is not None:
        m = read_manifest(manifest, images, frame=index.frame)
        check_same_frame(index.frame, m)
        qs = query_traversals(m)
        if len(qs) != 1:
            raise ValueError(
                f"{manifest}: kse localize runs one traversal, found {[q.name for q in qs]}"
            )
        q = qs[0]
        heading = q.heading if q.heading_source == "manifest" else None
        return QueryImages(list(q.paths), m.root, q.t, q.xy, heading)
    if images is None:
        raise ValueError("give --images (a folder) or --manifest")
    if not fps > 0:
        raise ValueError(f"--fps must be > 0, got {fps}")
    root = Path(images)
    paths = list_images(root)
    return QueryImages(paths, root, np.arange(len(paths)) / fps)


def query_images(
    index: ReferenceIndex,
    images: str | os.PathLike[str] | None = None,
    manifest: str | os.PathLike[str] | None = None,
    fps: float = 10.0,
) -> tuple[list[str], Path, np.ndarray, np.ndarray | None]:
    """(paths, root, t, gps) of one query traversal (read_query_images without the heading)."""
    q = read_query_images(index, images, manifest, fps)
    return q.paths, q.root, q.t, q.gps
