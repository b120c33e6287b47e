# SPDX-License-Identifier: Apache-2.0
"""TorchScript export of KSE-Net and the predictor that loads it (``kse.load_model``).

The exported file is a TorchScript module with ``forward(dkpm (B, Len, 7), mask (B, Len) bool)
-> (B, K, 4)`` rows (w, sigma_x, sigma_y, rho), integer attributes ``k`` and ``len``, and the JSON
metadata ``kse_meta.json`` inside (torch.jit ``_extra_files``). The metadata may hold a
``recalibration`` object (kse.net.recalibration.Recalibration.to_dict()): Predictor.predict applies
it unless ``calibrated=False``; files without it load and predict as before (raw output).

Integrity (format version 2): the metadata's ``payload_sha256`` is the SHA-256 of every record
of the file except the metadata itself and torch's per-save ``.data/serialization_id`` (record
names without the archive folder, sorted, each as ``name NUL size(8 bytes LE) bytes`` as stored
in the zip) followed by ``kse_meta.json NUL`` and the metadata without that key as compact
sorted-key JSON. ``load_model`` checks it before torch reads the file, then validates every
metadata field and the module's output shape; version-1 files (no digest) load with a warning.

Devices (kse.net.device): ``load_model(path, device="cuda")`` or ``Predictor.to(device)`` runs the
module there (inputs moved to it, outputs back as float64 numpy); exports always script a CPU
copy of the model, so the file loads anywhere (libtorch in C++ included).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import warnings
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kse._core import __version__
from kse.dkpm import build_dkpm
from kse.io.atomic import atomic_write, check_sha256
from kse.net.checkpoint import load_checkpoint, model_from_checkpoint
from kse.net.device import cpu_copy, resolve_device
from kse.net.model import KseNet, flush_denormals
from kse.net.recalibration import Recalibration
from kse.semantics import CLASS_TABLE_VERSION

META_FILE = "kse_meta.json"
MODEL_FORMAT = "kse-net"
MODEL_VERSION = 2  # 2: payload_sha256 in the metadata; 1: no digest (loads with a warning)
DIGEST_KEY = "payload_sha256"
COLUMNS = ["xq", "yq", "xr", "yr", "ms", "class_q", "class_r"]
_UNHASHED = (f"extra/{META_FILE}", ".data/serialization_id")  # the metadata; a per-save id
NORMALISATION = "x/(W-1), y/(H-1) per image; ms in [0,1]; classes as trainIds (255 unknown)"

__all__ = ["Predictor", "export_model", "export_checkpoint", "load_model"]


def model_metadata(
    model: KseNet,
    extra: dict[str, Any] | None = None,
    recalibration: Recalibration | None = None,
) -> dict[str, Any]:
    meta = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "k": model.k,
        "len": model.len,
        "columns": list(COLUMNS),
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
    """Script the model (eval mode, a CPU copy when it is on another device) and write it with
    its metadata, atomically; a ``recalibration`` (kse.net.recalibration) is stored in the metadata
    and
    applied by the Predictor."""
    path = Path(path)
    if recalibration is not None and not isinstance(recalibration, Recalibration):
        raise ValueError(
            f"recalibration must be a kse.net.recalibration.Recalibration, got "
            f"{type(recalibration)}"
        )
    model = cpu_copy(model.eval())
    # TorchScript is deprecated upstream in favour of torch.export, but it is what libtorch
    # loads from C++ without Python; silence the notice.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(model)
    _write_model_file(scripted, path, model_metadata(model, extra, recalibration))
    return path


def _write_model_file(
    module: torch.jit.ScriptModule, path: str | os.PathLike[str], meta: dict[str, Any]
) -> None:
    """Save ``module`` with ``meta`` (plus its payload_sha256) atomically. The digest is taken
    from a first save into memory and checked again on the written file."""
    meta = {k: v for k, v in meta.items() if k != DIGEST_KEY}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        buf = io.BytesIO()
        torch.jit.save(module, buf, _extra_files={META_FILE: json.dumps(meta)})
        digest = _payload_sha256(_zip_records(path, buf.getvalue())[0], meta)
        meta[DIGEST_KEY] = digest
        with atomic_write(path, "path") as tmp:
            torch.jit.save(module, str(tmp), _extra_files={META_FILE: json.dumps(meta, indent=2)})
            if _payload_sha256(_zip_records(path, tmp.read_bytes())[0], meta) != digest:
                raise RuntimeError(f"{path}: TorchScript serialisation is not reproducible")


def _zip_records(path: str | os.PathLike[str], data: bytes) -> tuple[dict[str, bytes], str]:
    """The records of a TorchScript zip as stored (no CRC check, which torch does not do either:
    the digest must see a flipped byte), keyed without the archive folder, and the text of its
    kse_meta.json ('' when there is none)."""
    try:
        infos = zipfile.ZipFile(io.BytesIO(data)).infolist()
        records: dict[str, bytes] = {}
        meta = ""
        for info in infos:
            off = info.header_offset
            if data[off : off + 4] != b"PK\x03\x04":
                raise zipfile.BadZipFile(f"bad local header of {info.filename}")
            n_name, n_extra = struct.unpack("<HH", data[off + 26 : off + 30])
            start = off + 30 + n_name + n_extra
            raw = data[start : start + info.compress_size]
            name = info.filename.split("/", 1)[-1]
            records[name] = raw
            if name == f"extra/{META_FILE}":
                text = (
                    zlib.decompressobj(-15).decompress(raw)
                    if info.compress_type == zipfile.ZIP_DEFLATED
                    else raw
                )
                meta = text.decode("utf-8")
    except (zipfile.BadZipFile, struct.error, zlib.error, ValueError, OSError) as exc:
        raise ValueError(
            f"{path}: not a readable TorchScript file ({type(exc).__name__}: {exc})"
        ) from exc
    return records, meta


def _payload_sha256(records: dict[str, bytes], meta: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for name in sorted(records):
        if name in _UNHASHED:
            continue
        raw = records[name]
        h.update(name.encode() + b"\0" + len(raw).to_bytes(8, "little"))
        h.update(raw)
    body = {k: v for k, v in meta.items() if k != DIGEST_KEY}
    h.update(f"{META_FILE}\0".encode())
    h.update(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()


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

    def __init__(
        self, module: torch.jit.ScriptModule, metadata: dict[str, Any], device: str = "cpu"
    ) -> None:
        self.device = resolve_device(device, "device")
        self.module = module.to(self.device)
        self.metadata = metadata
        self.k: int = int(metadata["k"])
        self.len: int = int(metadata["len"])
        rc = metadata.get("recalibration")
        self.recalibration: Recalibration | None = (
            Recalibration.from_dict(rc) if rc is not None else None
        )

    def __repr__(self) -> str:
        return (
            f"Predictor(k={self.k}, len={self.len}, "
            f"kse_version={self.metadata.get('kse_version')!r}, "
            f"recalibrated={self.recalibration is not None}, device={str(self.device)!r})"
        )

    def to(self, device: str) -> Predictor:
        """Run on ``device`` (kse.net.device) from now on; returns self. ValueError naming
        ``device`` when it is unknown or not available."""
        self.device = resolve_device(device, "device")
        self.module = self.module.to(self.device)
        return self

    def predict(
        self,
        dkpm: np.ndarray,
        mask: np.ndarray,
        calibrated: bool = True,
        references: Any = None,
    ) -> np.ndarray:
        """dkpm (B, Len, 7) or (Len, 7), mask (B, Len) or (Len,) -> (B, K, 4) or (K, 4).
        With a stored recalibration the output is recalibrated unless ``calibrated=False``
        (the raw network output); without one both give the raw output. A recalibration with
        regimes by reference (kse.net.recalibration) needs ``references``: the name of the reference
        traversal that gave each fix (B,), or one name for all."""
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
        with flush_denormals(), torch.no_grad():
            xt = torch.from_numpy(np.ascontiguousarray(x)).to(self.device)
            out = self.module(xt, torch.from_numpy(m).to(self.device))
        res = out.cpu().numpy().astype(np.float64)
        # float32 softmax weights sum to 1 within ~1e-7; renormalise in float64 so that the
        # mixture API's 1e-9 rule holds for what the predictor hands out.
        res[..., 0] /= res[..., 0].sum(axis=-1, keepdims=True)
        if calibrated and self.recalibration is not None:
            res = self.recalibration.apply(res, x, m, references)
        return res[0] if single else res

    def predict_matches(
        self,
        kp_q: np.ndarray,
        kp_r: np.ndarray,
        scores: np.ndarray,
        image_size_q: Sequence[int],
        image_size_r: Sequence[int],
        calibrated: bool = True,
        reference: str | None = None,
        **classes_or_labels: Any,
    ) -> np.ndarray:
        """(K, 4) from the raw matches of one pair: builds D_kpm with the C++ builder
        (pass class_q / class_r or labels_q / labels_r, as for kse.build_dkpm); ``reference``:
        the reference traversal of the pair's reference image (see predict)."""
        rows, mask, _ = build_dkpm(
            kp_q, kp_r, scores, image_size_q, image_size_r, len=self.len, **classes_or_labels
        )
        return self.predict(rows, mask, calibrated=calibrated, references=reference)


def load_model(path: str | os.PathLike[str], device: str = "cpu") -> Predictor:
    """Load a file written by `kse export` to predict on ``device`` (kse.net.device); ValueError
    naming the file (and the field) for a wrong, corrupt or modified file (see the module doc),
    or naming ``device`` when that is unknown or not available."""
    resolve_device(device, "device")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    data = path.read_bytes()
    records, text = _zip_records(path, data)
    if not text:
        raise ValueError(f"{path}: not a {MODEL_FORMAT} export (no {META_FILE} inside)")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: {META_FILE}: must be valid JSON, got {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path}: not a {MODEL_FORMAT} export (no {META_FILE} inside)")
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{path}: version: must be a positive integer, got {version!r}")
    if version > MODEL_VERSION:
        raise ValueError(f"{path}: model format version {version} is newer than this kse")
    if version >= 2:
        check_sha256(path, meta.get(DIGEST_KEY), _payload_sha256(records, meta), DIGEST_KEY)
    else:
        warnings.warn(
            f"{path}: model format version 1 carries no checksum; loaded without an "
            "integrity check",
            stacklevel=2,
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(io.BytesIO(data), map_location="cpu")
    except Exception as exc:
        raise ValueError(f"{path}: not a readable TorchScript file ({type(exc).__name__})") from exc
    module.eval()
    _check_metadata(path, meta, module)
    try:
        return Predictor(module, meta, device=device)
    except ValueError as exc:
        raise ValueError(f"{path}: recalibration: {exc}") from exc


def _must(path: Path, field: str, rule: str, value: Any = None, missing: bool = False) -> None:
    got = "nothing (the key is missing)" if missing else repr(value)
    raise ValueError(f"{path}: {field}: must {rule}, got {got}")


def _check_metadata(path: Path, meta: dict[str, Any], module: torch.jit.ScriptModule) -> None:
    """Every field the Predictor relies on, and the module's output for an empty D_kpm."""
    for key in ("k", "len"):
        v = meta.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            _must(path, key, "be a positive integer", v, key not in meta)
        attr = getattr(module, key, None)
        if attr is not None and attr != v:
            _must(path, key, f"equal the module's attribute {key} = {attr}", v)
    if meta.get("class_table") != CLASS_TABLE_VERSION:
        _must(path, "class_table", f"be {CLASS_TABLE_VERSION!r}", meta.get("class_table"))
    if "columns" in meta and meta["columns"] != COLUMNS:
        _must(path, "columns", f"be {COLUMNS}", meta["columns"])
    rc = meta.get("recalibration")
    if rc is not None and not isinstance(rc, dict):
        _must(path, "recalibration", "be an object", rc)
    k, n = int(meta["k"]), int(meta["len"])
    try:
        with torch.no_grad():
            out = module(torch.zeros(1, n, 7), torch.zeros(1, n, dtype=torch.bool))
        shape = tuple(out.shape)
    except Exception as exc:
        raise ValueError(
            f"{path}: output: the module must run on a (1, {n}, 7) D_kpm, got "
            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from exc
    if shape != (1, k, 4):
        raise ValueError(f"{path}: output: must have shape (B, k = {k}, 4), got {shape}")
