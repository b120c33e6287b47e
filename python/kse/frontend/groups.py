# SPDX-License-Identifier: Apache-2.0
"""Traversals listed by a dataset layout (:mod:`kse.frontend.layouts`, :mod:`kse.frontend.exif`)
made into a kse :class:`~kse.frontend.manifest.Manifest`: sorted by time, mapped to the kse
frame (azimuthal equidistant at the first reference image unless a frame is given), headings
from the layout, else from the GPS track where there are times, else none (0, heading_source
``none``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kse.frontend.geodesy import LocalFrame, check_latlon, heading_from_track
from kse.frontend.manifest import Manifest, ManifestTraversal

__all__ = ["Group", "assemble"]


# -- the common assembly -----------------------------------------------------------------------


@dataclass
class Group:
    """One traversal as a layout lists it, before the frame: image paths (relative to the root),
    WGS84 positions, times (None: the listing order stands in) and headings (radians CCW from
    east; None: from the track when there are times, else none)."""

    name: str
    role: str | None
    condition: str
    paths: list[str]
    lat: np.ndarray
    lon: np.ndarray
    t: np.ndarray | None = None
    heading: np.ndarray | None = None


def _check_times(g: Group, t: np.ndarray, order: np.ndarray, source: str) -> None:
    d = np.diff(t[order])
    if len(d) and np.any(d <= 0):
        k = int(np.flatnonzero(d <= 0)[0])
        a, b = g.paths[order[k]], g.paths[order[k + 1]]
        raise ValueError(
            f"{source}: traversal {g.name!r}: times must be distinct, {a} and {b} share "
            f"{float(t[order[k]])!r}"
        )


def _traversal(g: Group, frame: LocalFrame, source: str) -> ManifestTraversal:
    n = len(g.paths)
    t = np.arange(n, dtype=np.float64) if g.t is None else np.asarray(g.t, np.float64)
    order = np.argsort(t, kind="stable")
    _check_times(g, t, order, source)
    xy = frame.to_xy(g.lat, g.lon)[order]
    frame.check_extent(xy, f"{source}: traversal {g.name!r}")
    if g.heading is not None:
        heading, hs = np.asarray(g.heading, np.float64)[order], "manifest"
    else:  # a heading from the track only where the images are in time order
        heading, hs = np.zeros(n), "none"
        if g.t is not None and n > 1:
            try:
                heading, hs = heading_from_track(xy), "track"
            except ValueError:
                pass
    heading = np.arctan2(np.sin(heading), np.cos(heading))
    paths = [g.paths[i] for i in order]
    return ManifestTraversal(g.name, g.condition, g.role, paths, t[order], xy, heading, hs)


def assemble(
    groups: list[Group],
    root: Path,
    source: str,
    frame: LocalFrame | None = None,
    extra: dict[str, str] | None = None,
) -> Manifest:
    """A Manifest of the groups; ``frame`` defaults to the first image (in time order) of the
    first reference group (or the first group)."""
    groups = [g for g in groups if len(g.paths)]
    if not groups:
        raise ValueError(f"{source}: no images")
    for g in groups:
        check_latlon(g.lat, g.lon, f"{source}: traversal {g.name!r}")
    if frame is None:
        first = next((g for g in groups if g.role == "reference"), groups[0])
        k = 0 if first.t is None else int(np.argmin(first.t))
        frame = LocalFrame(float(first.lat[k]), float(first.lon[k]))
    travs = [_traversal(g, frame, source) for g in groups]
    return Manifest(root=root, traversals=travs, frame=frame, source=source, extra=extra or {})
