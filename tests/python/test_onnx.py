# SPDX-License-Identifier: Apache-2.0
"""KSE-Net to ONNX: onnxruntime's output against the eager torch model (<= 1e-5) on random
D_kpm with masks at several batch sizes (dynamic batch, chunked and empty rows included), the
kse metadata in metadata_props, and `kse export --format onnx` from a checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from kse.cli import main
from kse.net.checkpoint import save_checkpoint
from kse.net.model import KseNet, ModelConfig
from kse.net.onnx import export_onnx, read_onnx_meta
from kse.net.predictor import COLUMNS

ort = pytest.importorskip("onnxruntime")  # in the test extra; importorskip for a bare install


def _dkpm(rng: np.random.Generator, b: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = rng.uniform(0, 1, (b, n, 7)).astype(np.float32)
    x[..., 4] = rng.uniform(0, 1, (b, n))
    x[..., 5:7] = rng.choice([*range(19), 255], (b, n, 2))
    mask = np.zeros((b, n), bool)
    for i in range(b):
        mask[i, : rng.integers(0, n + 1)] = True
    mask[0] = False  # an empty D_kpm (n_kpm = 0): the learned embedding
    if b > 1:
        mask[1] = True
    x[~mask] = rng.normal(0, 5, (int((~mask).sum()), 7))  # padding must not matter
    return x, mask


@pytest.fixture
def net() -> KseNet:
    torch.manual_seed(3)
    return KseNet(ModelConfig(k=3, len=48, point_widths=(16, 32), head_widths=(16,))).eval()


def test_onnxruntime_matches_torch(net: KseNet, tmp_path: Path, rng: np.random.Generator) -> None:
    path = export_onnx(net, tmp_path / "m.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["dkpm", "mask"]
    for b in (1, 3, 40):  # 40 > the TorchScript model's chunk of 16
        x, m = _dkpm(rng, b, net.len)
        got = sess.run(None, {"dkpm": x, "mask": m})[0]
        with torch.no_grad():
            want = net(torch.from_numpy(x), torch.from_numpy(m)).numpy()
        assert got.shape == (b, 3, 4)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    meta = read_onnx_meta(path)
    assert meta["k"] == 3 and meta["len"] == 48 and meta["columns"] == COLUMNS
    assert meta["model_config"]["point_widths"] == [16, 32] and meta["exported_as"] == "onnx"
    import onnx

    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert props["k"] == "3" and props["len"] == "48"


def test_cli_export_onnx(net: KseNet, tmp_path: Path, rng: np.random.Generator) -> None:
    ck = tmp_path / "best.pt"
    state = {"config": {"model": net.config.to_dict()}, "model": net.state_dict(),
             "optimizer": {}, "epoch": 4, "history": [], "best_val": 1.0, "best_epoch": 3,
             "rng": None}  # fmt: skip
    save_checkpoint(ck, state)
    out = tmp_path / "net.onnx"
    assert main(["export", str(ck), "--out", str(out), "--format", "onnx"]) == 0
    meta = read_onnx_meta(out)
    assert meta["trained_epochs"] == 4 and meta["best_epoch"] == 3
    x, m = _dkpm(rng, 5, net.len)
    got = ort.InferenceSession(str(out)).run(None, {"dkpm": x, "mask": m})[0]
    with torch.no_grad():
        want = net(torch.from_numpy(x), torch.from_numpy(m)).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    (tmp_path / "other.onnx").write_bytes(b"")
    with pytest.raises(ValueError, match="not a kse ONNX export"):  # an empty ModelProto
        read_onnx_meta(tmp_path / "other.onnx")
