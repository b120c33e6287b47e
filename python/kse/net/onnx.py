# SPDX-License-Identifier: Apache-2.0
"""KSE-Net as ONNX (``kse export --format onnx``; needs the optional packages onnx and, to run
it, onnxruntime: ``pip install 'kse[onnx]'``).

The graph is the eager model's per-chunk forward (``KseNet._forward``: the TorchScript export's
chunking over the batch is a cache optimisation, not part of the function) exported with
torch.onnx's TorchScript-based exporter (``dynamo=False``; no onnxscript needed), opset 17:
inputs ``dkpm`` float32 (batch, Len, 7) and ``mask`` bool (batch, Len), output ``mixture``
float32 (batch, K, 4) rows (w, sigma_x, sigma_y, rho), car frame, metres; the batch is
dynamic, Len fixed. The kse metadata of the TorchScript export (kse.net.predictor: format, k, len,
columns, normalisation, class table, model config, ...) is stored as JSON in the model's
``metadata_props`` under ``kse_meta``, with ``k`` and ``len`` also as keys of their own. A
stored recalibration is carried in the metadata but not applied by the graph (its output is
the raw network's).
"""

from __future__ import annotations

import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch

from kse.io.atomic import atomic_write
from kse.net.model import KseNet

__all__ = ["ONNX_META_KEY", "OPSET", "export_onnx", "export_onnx_checkpoint", "read_onnx_meta"]

ONNX_META_KEY = "kse_meta"
OPSET = 17


def _onnx() -> Any:
    try:
        import onnx
    except ImportError:
        raise ImportError(
            "ONNX export needs the optional package onnx: pip install 'kse[onnx]' "
            "(onnxruntime too, to run the model)"
        ) from None
    return onnx


class _Unchunked(torch.nn.Module):
    def __init__(self, net: KseNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, dkpm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.net._forward(dkpm, mask)


def export_onnx(
    model: KseNet,
    path: str | os.PathLike[str],
    extra: dict[str, Any] | None = None,
    recalibration: Any = None,
) -> Path:
    """Export ``model`` (eval mode, a CPU copy when it is on another device) to ONNX with the
    kse metadata; written atomically after onnx.checker accepts it."""
    from kse.net.predictor import model_metadata

    onnx = _onnx()
    from kse.net.device import cpu_copy

    model = cpu_copy(model.eval())
    meta = model_metadata(model, {"exported_as": "onnx", **(extra or {})}, recalibration)
    b = 2
    dkpm = torch.zeros(b, model.len, 7)
    mask = torch.ones(b, model.len, dtype=torch.bool)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(  # the legacy exporter writes to a file object too
            _Unchunked(model), (dkpm, mask), buf,  # type: ignore[arg-type]
            input_names=["dkpm", "mask"],
            output_names=["mixture"], opset_version=OPSET, dynamo=False,
            dynamic_axes={"dkpm": {0: "batch"}, "mask": {0: "batch"}, "mixture": {0: "batch"}},
        )  # fmt: skip
    proto = onnx.load_from_string(buf.getvalue())
    for key, value in ((ONNX_META_KEY, json.dumps(meta)), ("k", model.k), ("len", model.len)):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, str(value)
    proto.doc_string = "KSE-Net (kse): D_kpm (batch, Len, 7) + mask -> (batch, K, 4) mixture"
    onnx.checker.check_model(proto)
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fh.write(proto.SerializeToString())
    return path


def export_onnx_checkpoint(
    checkpoint: str | os.PathLike[str], path: str | os.PathLike[str], recalibration: Any = None
) -> Path:
    """`kse export --format onnx`: a training checkpoint -> ONNX file."""
    from kse.net.checkpoint import load_checkpoint, model_from_checkpoint

    ck = load_checkpoint(checkpoint)
    extra = {"trained_epochs": ck["epoch"], "best_epoch": ck["best_epoch"]}
    return export_onnx(model_from_checkpoint(ck), path, extra, recalibration)


def read_onnx_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The kse metadata stored in an ONNX file by export_onnx; ValueError when there is none."""
    onnx = _onnx()
    proto = onnx.load(os.fspath(path), load_external_data=False)
    props = {p.key: p.value for p in proto.metadata_props}
    if ONNX_META_KEY not in props:
        raise ValueError(f"{path}: not a kse ONNX export (no {ONNX_META_KEY!r} metadata)")
    meta: dict[str, Any] = json.loads(props[ONNX_META_KEY])
    return meta
