# SPDX-License-Identifier: Apache-2.0
"""TorchScript export of KSE-Net and the predictor that loads it (``kse.load_model``).

The exported file is a TorchScript module with ``forward(dkpm (B, Len, 7), mask (B, Len) bool)
-> (B, K, 4)`` rows (w, sigma_x, sigma_y, rho), integer attributes ``k`` and ``len``, and the JSON
metadata ``kse_meta.json`` inside (torch.jit ``_extra_files``). The metadata may hold a
``recalibration`` object (kse.calibration.Recalibration.to_dict()): Predictor.predict applies it
unless ``calibrated=False``; files without it load and predict as before (raw output).
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kse._core import __version__
from kse._io import atomic_write
from kse.calibration import Recalibration
from kse.checkpoint import load_checkpoint, model_from_checkpoint
from kse.dkpm import build_dkpm
from kse.model import KseNet
from kse.semantics import CLASS_TABLE_VERSION

META_FILE = "kse_meta.json"
MODEL_FORMAT = "kse-net"
MODEL_VERSION = 1
NORMALISATION = "x/(W-1), y/(H-1) per image; ms in [0,1]; classes as trainIds (255 unknown)"

__all__ = ["Predictor", "export_model", "export_checkpoint", "load_model"]


def _metadata(
    model: KseNet,
    extra: dict[str, Any] | None = None,
    recalibration: Recalibration | None = None,
) -> dict[str, Any]:
    meta = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "k": model.k,
        "len": model.len,
        "columns": ["xq", "yq", "xr", "yr", "ms", "class_q", "class_r"],
        "normalisation": NORMALISATION,
        "class_table": CLASS_TABLE_VERSION,
        "output": "(B, K, 4) rows (w, sigma_x, sigma_y, rho), car frame (x lateral right, "
        "y forward), metres",
        "kse_version": __version__,
        "model_config": model.config.to_dict(),
        **(extra or {}),
    }
    if recalibration is not None:
        meta["recalibration"] = recalibration.to_dict()
    return meta


def export_model(
    model: KseNet,
    path: str | os.PathLike[str],
    extra: dict[str, Any] | None = None,
    recalibration: Recalibration | None = None,
) -> Path:
    """Script the model (eval mode, CPU) and write it with its metadata, atomically; a
    ``recalibration`` (kse.calibration) is stored in the metadata and applied by the Predictor."""
    path = Path(path)
    if recalibration is not None and not isinstance(recalibration, Recalibration):
        raise ValueError(
            f"recalibration must be a kse.calibration.Recalibration, got {type(recalibration)}"
        )
    model = model.eval()
    meta = json.dumps(_metadata(model, extra, recalibration), indent=2)
    # TorchScript is deprecated upstream in favour of torch.export, but it is what libtorch
    # loads from C++ without Python; silence the notice.
    with atomic_write(path, "path") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(model)
        torch.jit.save(scripted, str(tmp), _extra_files={META_FILE: meta})
    return path


def export_checkpoint(
    checkpoint: str | os.PathLike[str],
    path: str | os.PathLike[str],
    recalibration: Recalibration | None = None,
) -> Path:
    """`kse export`: a training checkpoint (best.pt or checkpoint.pt) -> TorchScript file."""
    ck = load_checkpoint(checkpoint)
    model = model_from_checkpoint(ck)
    return export_model(
        model,
        path,
        {"trained_epochs": ck["epoch"], "best_epoch": ck["best_epoch"]},
        recalibration=recalibration,
    )


class Predictor:
    """A loaded KSE-Net: D_kpm arrays -> mixture arrays (float64, car frame)."""

    def __init__(self, module: torch.jit.ScriptModule, metadata: dict[str, Any]) -> None:
        self.module = module
        self.metadata = metadata
        self.k: int = int(metadata["k"])
        self.len: int = int(metadata["len"])
        rc = metadata.get("recalibration")
        self.recalibration: Recalibration | None = (
            Recalibration.from_dict(rc) if rc is not None else None
        )

    def __repr__(self) -> str:
        return (
            f"Predictor(k={self.k}, len={self.len}, kse_version={self.metadata['kse_version']!r}, "
            f"recalibrated={self.recalibration is not None})"
        )

    def predict(self, dkpm: np.ndarray, mask: np.ndarray, calibrated: bool = True) -> np.ndarray:
        """dkpm (B, Len, 7) or (Len, 7), mask (B, Len) or (Len,) -> (B, K, 4) or (K, 4).
        With a stored recalibration the output is recalibrated unless ``calibrated=False``
        (the raw network output); without one both give the raw output."""
        x = np.asarray(dkpm, np.float32)
        m = np.asarray(mask, bool)
        single = x.ndim == 2
        if single:
            x, m = x[None], m[None]
        if x.ndim != 3 or x.shape[1:] != (self.len, 7):
            raise ValueError(f"dkpm must have shape (B, {self.len}, 7), got {np.shape(dkpm)}")
        if m.shape != x.shape[:2]:
            raise ValueError(f"mask must have shape {x.shape[:2]}, got {np.shape(mask)}")
        if not np.all(np.isfinite(x)):
            raise ValueError("dkpm must be finite")
        with torch.no_grad():
            out = self.module(torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(m))
        res = out.numpy().astype(np.float64)
        # float32 softmax weights sum to 1 within ~1e-7; renormalise in float64 so that the
        # mixture API's 1e-9 rule holds for what the predictor hands out.
        res[..., 0] /= res[..., 0].sum(axis=-1, keepdims=True)
        if calibrated and self.recalibration is not None:
            res = self.recalibration.apply(res, x, m)
        return res[0] if single else res

    def predict_matches(
        self,
        kp_q: np.ndarray,
        kp_r: np.ndarray,
        scores: np.ndarray,
        image_size_q: Sequence[int],
        image_size_r: Sequence[int],
        calibrated: bool = True,
        **classes_or_labels: Any,
    ) -> np.ndarray:
        """(K, 4) from the raw matches of one pair: builds D_kpm with the C++ builder
        (pass class_q / class_r or labels_q / labels_r, as for kse.build_dkpm)."""
        rows, mask, _ = build_dkpm(
            kp_q, kp_r, scores, image_size_q, image_size_r, len=self.len, **classes_or_labels
        )
        return self.predict(rows, mask, calibrated=calibrated)


def load_model(path: str | os.PathLike[str]) -> Predictor:
    """Load a file written by `kse export`; ValueError for a wrong or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    extra = {META_FILE: ""}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable TorchScript file ({type(exc).__name__})") from exc
    try:
        meta = json.loads(extra[META_FILE] or "null")
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt {META_FILE}") from exc
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path}: not a {MODEL_FORMAT} export (no {META_FILE} inside)")
    if int(meta.get("version", 0)) > MODEL_VERSION:
        raise ValueError(f"{path}: model format version {meta['version']} is newer than this kse")
    if meta.get("class_table") != CLASS_TABLE_VERSION:
        raise ValueError(
            f"{path}: class table {meta.get('class_table')!r} != {CLASS_TABLE_VERSION}"
        )
    module.eval()
    try:
        return Predictor(module, meta)
    except ValueError as exc:
        raise ValueError(f"{path}: corrupt recalibration in {META_FILE} ({exc})") from exc
