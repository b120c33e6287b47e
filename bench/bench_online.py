# SPDX-License-Identifier: Apache-2.0
"""Online latency (issue 30): kse.app.localizer.Localizer.localize per frame at 960x600 over a
rendered drive (p50 / p99, and the share of each stage: the front end's decoding, SIFT,
retrieval, matching and verification from the same images' stage profile, D_kpm + KSE-Net, the
filter), with KSE-Net at the paper's size (K = 3, Len 256; random weights: inference costs the
same as trained ones). The peer of Tracker.step (FilterPy's UKF step) is in bench_filters."""

from __future__ import annotations

import importlib
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np


def _model(path: Path) -> Path:
    import torch

    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model

    torch.manual_seed(0)
    return export_model(KseNet(ModelConfig(k=3, len=256)), path)


def _frames(loc, m, paths) -> tuple[np.ndarray, dict[str, float]]:  # type: ignore[no-untyped-def]
    """(per-frame seconds, summed seconds per Localizer stage) of one pass over the drive."""
    import time

    qs = m.select("query")[0]
    per = []
    stages: dict[str, float] = {}
    for rel, t in zip(paths, qs.t[: len(paths)], strict=True):
        t0 = time.perf_counter()
        r = loc.localize(rel, float(t), root=m.root)
        per.append(time.perf_counter() - t0)
        for k, v in r.timings.items():
            stages[k] = stages.get(k, 0.0) + v
        loc.final_rows()
    return np.array(per), stages


def run(quick: bool) -> str:
    import kse
    from kse.app.localizer import Localizer
    from kse.frontend import ReferenceIndex

    front = importlib.import_module("bench_frontend")  # its rendered drive and stage profile
    n_q = 8 if quick else 40
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the VLAD PCA cap on this short index
        m, labels, root = front._drive(tmp, n_q)
        model = kse.load_model(_model(Path(tmp) / "kse_net.pt"))
        qs = m.select("query")[0]
        load0 = os.getloadavg()[0]
        loc = Localizer(ReferenceIndex.load(root), model, labels=labels)
        _frames(loc, m, qs.paths[:2])  # warm-up: caches, torch's first call
        loc.reset()
        per, stages = _frames(loc, m, qs.paths)
        load1 = os.getloadavg()[0]
        prof = front._stage_profile(ReferenceIndex.load(root), m, labels, qs.paths)
    p50, p99 = np.percentile(per, [50, 99]) * 1e3
    total = float(per.sum())
    rows = [
        "## online\n",
        f"kse.Localizer.localize, one frame at a time, 960x600, SIFT 2000, top-10, verified, "
        f"KSE-Net K = 3 / Len 256, GSF + mixture chi2; {len(per)} frames (load {load0:.1f} "
        f"before, {load1:.1f} after).\n",
        "| Localizer.localize | ms/frame |",
        "|---|---:|",
        f"| p50 | {p50:.0f} |",
        f"| p99 | {p99:.0f} |",
        f"| p99 / p50 (target < 2) | {p99 / p50:.2f} |",
        "",
        "| stage | share of the frame |",
        "|---|---:|",
        *(f"| {k.replace('_', ' ')} | {100 * v / total:.1f} % |" for k, v in stages.items()),
        "",
        "The front end's own stages, one core, the same images:",
        "",
        prof,
        "",
    ]
    return "\n".join(rows)
