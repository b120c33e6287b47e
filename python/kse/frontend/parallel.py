# SPDX-License-Identifier: Apache-2.0
"""Frames in parallel for ``kse index`` / ``kse match`` / ``kse localize`` (``--jobs N``).

A thread pool over frames is enough: OpenCV's SIFT and USAC, numpy's BLAS and h5py reads
release the GIL. While more than one frame runs at once OpenCV's own thread pool is switched
off (one thread per frame instead of frames x OpenCV threads on the same cores). Results come
back in input order and do not depend on the number of jobs.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

import cv2

from kse.frontend.features import Extractor, SiftExtractor

__all__ = ["ThreadExtractors", "default_jobs", "ordered_map"]

T = TypeVar("T")
R = TypeVar("R")


def default_jobs() -> int:
    """The number of CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def check_jobs(jobs: int | None) -> int:
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    return jobs


@contextmanager
def ordered_map(jobs: int) -> Iterator[Callable[[Callable[[T], R], Iterable[T]], Iterator[R]]]:
    """A ``map`` over ``jobs`` threads (results in input order), with OpenCV's own threads off
    while jobs > 1 (restored afterwards); jobs = 1 is the plain serial map."""
    if jobs <= 1:
        yield map
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            yield pool.map
    finally:
        cv2.setNumThreads(before)


class ThreadExtractors:
    """One SIFT instance per thread (OpenCV's object is not documented thread-safe); other
    extractors are shared (torch modules run concurrently)."""

    def __init__(self, extractor: Extractor) -> None:
        self.extractor = extractor
        self._local = threading.local()

    def get(self) -> Extractor:
        ex = self.extractor
        if not isinstance(ex, SiftExtractor):
            return ex
        mine = getattr(self._local, "extractor", None)
        if mine is None:
            c = ex.config()
            mine = SiftExtractor(
                c["max_keypoints"], c["root_sift"], c["contrast_threshold"], c["edge_threshold"]
            )
            self._local.extractor = mine
        return mine  # type: ignore[no-any-return]
