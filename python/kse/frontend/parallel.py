# SPDX-License-Identifier: Apache-2.0
"""Frames in parallel for ``kse index`` / ``kse match`` / ``kse localize`` (``--jobs N``).

A thread pool over frames is enough: OpenCV's SIFT and USAC, numpy's BLAS and h5py reads
release the GIL. While more than one frame runs at once OpenCV's own thread pool and numpy's
BLAS threads are switched off (one thread per frame instead of frames x library threads on the
same cores: OpenBLAS's spinning threads more than doubled the matching time on a 2-core
machine, bench/bench_frontend.py). Results come back in input order and do not depend on the
number of jobs.
"""

from __future__ import annotations

import ctypes
import functools
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any, TypeVar

import cv2

from kse.frontend.features import Extractor, SiftExtractor

__all__ = ["ThreadExtractors", "blas_threads", "default_jobs", "ordered_map"]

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


@functools.cache
def _numpy_openblas() -> tuple[Any, Any] | None:
    """(get, set) of the number of threads of numpy's OpenBLAS where numpy uses the
    scipy-openblas build of its wheels and it is loaded in this process (Linux), else None."""
    try:
        with open("/proc/self/maps") as fh:
            paths = {ln.split()[-1] for ln in fh if "scipy_openblas" in ln}
    except OSError:
        return None
    for path in sorted(paths):
        lib = ctypes.CDLL(path)
        for suffix in ("64_", ""):
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                get.restype, put.restype, put.argtypes = ctypes.c_int, None, [ctypes.c_int]
                return get, put
    return None


@contextmanager
def blas_threads(n: int) -> Iterator[None]:
    """numpy's BLAS limited to n threads inside the block (threadpoolctl where installed, else
    numpy's own OpenBLAS through its C API; nothing where neither is found)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        with threadpool_limits(n, user_api="blas"):
            yield
        return
    ob = _numpy_openblas()
    if ob is None:
        yield
        return
    get, put = ob
    before = int(get())
    put(n)
    try:
        yield
    finally:
        put(before)


@contextmanager
def ordered_map(jobs: int) -> Iterator[Callable[[Callable[[T], R], Iterable[T]], Iterator[R]]]:
    """A ``map`` over ``jobs`` threads (results in input order), with OpenCV's own threads and
    numpy's BLAS threads off while jobs > 1 (restored afterwards); jobs = 1 is the plain serial
    map."""
    if jobs <= 1:
        yield map
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with blas_threads(1), ThreadPoolExecutor(max_workers=jobs) as pool:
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
            c = {k: v for k, v in ex.config().items() if k != "name"}
            mine = SiftExtractor(**c)  # every setting, the resolution policy included
            self._local.extractor = mine
        return mine  # type: ignore[no-any-return]
