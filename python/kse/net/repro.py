# SPDX-License-Identifier: Apache-2.0
"""The numeric environment of KSE-Net training: the same bits on any x86-64 CPU with AVX2.

Four things decide the bits of a CPU training run besides the data and the seed (docs/kse-net.md,
"Reproducible training", has the measurements):

- the CPU kernel level of the libraries torch calls, chosen when each first runs: ATen's
  vectorised kernels (``ATEN_CPU_CAPABILITY``), MKL's BLAS (``MKL_CBWR``, its conditional
  numerical reproducibility branch; ``MKL_ENABLE_INSTRUCTIONS``) and oneDNN
  (``ONEDNN_MAX_CPU_ISA``). ``pin_cpu_kernels`` sets them (a value the user set wins) before
  torch runs its first kernel; ``KSE_CPU_KERNELS=native`` opts out;
- the number of intra-op threads (a reduction split over 2 threads adds in another order):
  ``training_numerics`` holds it fixed during training, ``TRAIN_THREADS`` by default;
- ``torch.use_deterministic_algorithms(True)`` during training (on the CPU it changed no bits
  here; it makes a non-deterministic kernel an error, on CUDA a warning);
- the seeds of torch, numpy's global generator and Python's ``random`` (``seed_all``).

``record()`` returns all of this as a JSON-able dict (summary.json's ``numerics``, checkpoints).
This module imports torch only inside its functions (never at import).
"""

from __future__ import annotations

import operator
import os
import platform
import random
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache
from typing import Any

__all__ = [
    "KERNELS_ENV",
    "PINNED_ENV",
    "RECORDED_ENV",
    "TRAIN_THREADS",
    "LatePinWarning",
    "cpu_model",
    "pin_cpu_kernels",
    "record",
    "seed_all",
    "train_threads",
    "training_numerics",
]

KERNELS_ENV = "KSE_CPU_KERNELS"  # "avx2" (the default) or "native" (no pin)
KERNEL_MODES = ("avx2", "native")
X86_64 = ("x86_64", "amd64")  # platform.machine() of the CPUs the pin is for
# The settings of the pin. MKL_CBWR=COMPATIBLE: the only CNR branch that MKL documents for
# non-Intel CPUs (its AVX2 branch falls back to the CPU's own dispatch on AMD; MKL_VERBOSE says
# "CNR:AUTO" there). MKL_ENABLE_INSTRUCTIONS and ONEDNN_MAX_CPU_ISA changed no bits of KSE-Net
# training here (MKL ignores the former on AMD; the fp32 training never calls oneDNN): set for
# Intel CPUs and for models that would call oneDNN.
PINNED_ENV = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "MKL_CBWR": "COMPATIBLE",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
}
RECORDED_ENV = (
    KERNELS_ENV,
    *PINNED_ENV,
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "CUBLAS_WORKSPACE_CONFIG",
)
# Intra-op threads of a training run that does not name its own (TrainConfig.num_threads = 0):
# the bits depend on the thread count, and one thread is the count every machine has.
TRAIN_THREADS = 1

# what the last pin_cpu_kernels found: "pinned", "native" or "late" (torch had run first)
_PIN: dict[str, str] = {}


class LatePinWarning(UserWarning):
    """torch ran a kernel before kse could pin the CPU kernels: the run uses others."""


def _mode() -> str:
    mode = os.environ.get(KERNELS_ENV, "avx2").strip().lower() or "avx2"
    if mode not in KERNEL_MODES:
        raise ValueError(
            f"{KERNELS_ENV}: must be one of {list(KERNEL_MODES)}, got {os.environ[KERNELS_ENV]!r}"
        )
    return mode


def pin_cpu_kernels() -> str:
    """Set PINNED_ENV's variables that the user has not set, unless KSE_CPU_KERNELS=native (or
    the CPU is not x86-64). Call it before torch runs its first kernel: the libraries read the
    variables once, when they first run (importing torch runs none). Returns "pinned",
    "native" or "late": torch had already chosen another ATen level than the pinned one, so the
    pin came too late; it then leaves the variables unset (this process's children run the
    same kernels as it does) and warns once with LatePinWarning, naming what to do."""
    if _mode() == "native" or platform.machine().lower() not in X86_64:
        _PIN["status"] = "native"
        return "native"
    missing = [k for k in PINNED_ENV if os.environ.get(k) is None]
    for k in missing:
        os.environ[k] = PINNED_ENV[k]
    if _PIN.get("status") == "late" or (missing and _aten_level_differs()):
        for k in missing:  # too late for this process: unset, as its kernels are, for children
            del os.environ[k]
        if _PIN.get("status") != "late":
            warnings.warn(
                "kse: torch ran before kse pinned the CPU kernels ("
                + ", ".join(f"{k}={PINNED_ENV[k]}" for k in missing)
                + f"; ATen uses {_aten_level()}): the training bits may differ between "
                "machines. Call kse.net.repro.pin_cpu_kernels() before importing torch, "
                f"or export those variables, or set {KERNELS_ENV}=native to opt out.",
                LatePinWarning,
                stacklevel=2,
            )
        _PIN["status"] = "late"
        return "late"
    _PIN["status"] = "pinned"
    return "pinned"


def _aten_level() -> str:
    import torch

    return str(torch.backends.cpu.get_cpu_capability())


def _aten_level_differs() -> bool:
    """True when torch is loaded and ATen's CPU level is not ATEN_CPU_CAPABILITY's: it chose
    its level (at its first kernel) before the variable was set. MKL reads MKL_CBWR at its
    first call, which comes after ATen's first kernel."""
    if "torch" not in sys.modules:
        return False
    return _aten_level().lower() != os.environ.get("ATEN_CPU_CAPABILITY", "").lower()


def seed_all(seed: int) -> None:
    """Seed every random stream training draws from: torch (CPU and CUDA), numpy's global
    generator and Python's ``random``. kse's own draws use generators seeded from the run's
    seed (the epoch order, the validation split); these cover library code that uses the
    global ones."""
    import numpy as np
    import torch

    try:
        seed = operator.index(seed)
    except TypeError:
        raise ValueError(f"seed: must be an integer, got {seed!r}") from None
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


@contextmanager
def training_numerics(threads: int = 0, warn_only: bool = False) -> Iterator[None]:
    """Inside the block: ``threads`` intra-op threads (0: TRAIN_THREADS) and
    ``torch.use_deterministic_algorithms(True, warn_only=warn_only)``; the caller's settings
    come back afterwards. CUBLAS_WORKSPACE_CONFIG defaults to ":4096:8", which deterministic
    cuBLAS needs (it is read when CUDA first runs a matrix product)."""
    import torch

    n = train_threads(threads)
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    was = (
        torch.get_num_threads(),
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    torch.set_num_threads(n)
    torch.use_deterministic_algorithms(True, warn_only=warn_only)
    try:
        yield
    finally:
        torch.set_num_threads(was[0])
        torch.use_deterministic_algorithms(was[1], warn_only=was[2])


def train_threads(threads: int) -> int:
    """The intra-op thread count of a training run asked for ``threads`` (0: TRAIN_THREADS)."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(f"threads: must be an integer >= 0 (0: {TRAIN_THREADS}), got {threads!r}")
    return threads or TRAIN_THREADS


@lru_cache(maxsize=1)
def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else platform.processor()."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip() == "model name":
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def record(threads: int | None = None) -> dict[str, Any]:
    """The run's numeric environment as a JSON-able dict: versions, the CPU kernel level in use,
    the pin's status and variables, the thread counts now, the deterministic flag and the CPU;
    with ``threads`` (a TrainConfig.num_threads) also ``train_threads``, the intra-op threads a
    training run with that setting uses."""
    import numpy as np
    import torch

    from kse._core import __version__

    return {
        "kse": __version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "pin": _PIN.get("status", "not called"),
        "env": {k: os.environ.get(k) for k in RECORDED_ENV},
        "intra_op_threads": torch.get_num_threads(),
        "inter_op_threads": torch.get_num_interop_threads(),
        "deterministic": torch.are_deterministic_algorithms_enabled(),
        **({} if threads is None else {"train_threads": train_threads(threads)}),
    }
