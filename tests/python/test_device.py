# SPDX-License-Identifier: Apache-2.0
"""Devices (issue 13): "cpu" is the default and bit-identical to it, an unknown or unavailable
device is a ValueError naming the argument, checkpoints resume whatever device is asked for.
CPU only: CUDA is made unavailable with monkeypatch."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from kse.cli import main
from kse.experiment import ExperimentConfig
from kse.experiment.steps import RESUME_IGNORED
from kse.net.device import cpu_copy, resolve_device
from kse.net.model import KseNet, ModelConfig
from kse.net.predictor import export_model, load_model
from kse.net.train import TrainConfig, _rng_state, _set_rng_state, train
from test_train import SMALL, make_toy_dataset, toy_data

NO_CUDA = "device: 'cuda' requested but torch.cuda.is_available() is False"


@pytest.fixture
def no_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_resolve_device(no_cuda: None) -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cpu")  # auto: cuda if available, else cpu
    with pytest.raises(ValueError, match=f"^{re.escape(NO_CUDA)}$"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match=r"^--device: 'cuda:1' requested but torch\.cuda"):
        resolve_device("cuda:1", "--device")
    for bad in ("tpu", "cuda:x", "", "cuda:-1"):
        with pytest.raises(ValueError, match=r"^device: must be 'cpu', 'cuda', 'cuda:N' or 'auto'"):
            resolve_device(bad)
    with pytest.raises(ValueError, match="^device: must be"):
        resolve_device(0)  # type: ignore[arg-type]


def test_configs_reject_unknown_or_unavailable_devices(no_cuda: None) -> None:
    with pytest.raises(ValueError, match="^device: must be"):
        TrainConfig(device="tpu")
    with pytest.raises(ValueError, match=r"^device: 'cuda' requested"):
        TrainConfig(device="cuda")
    with pytest.raises(ValueError, match=r"^device: 'cuda:0' requested"):
        ExperimentConfig.load(profile="quick", overrides={"device": "cuda:0"})
    assert ExperimentConfig.load(profile="quick", overrides={"device": "auto"}).device == "auto"
    assert "device" in RESUME_IGNORED  # a resumed experiment may run on another device


def test_cpu_is_bit_identical_to_the_default_and_resumes_from_any_device_setting(
    tmp_path: Path, no_cuda: None
) -> None:
    data, _ = toy_data(300, 5)
    kw = {"model": SMALL, "batch_size": 16, "epochs": 4, "seed": 2, "progress": False}
    default = train(TrainConfig(**kw, num_threads=1), data, out_dir=tmp_path / "default")
    on_cpu = train(TrainConfig(**kw, device="cpu"), data, out_dir=tmp_path / "cpu")
    assert on_cpu.history == default.history
    for a, b in zip(default.model.parameters(), on_cpu.model.parameters(), strict=True):
        assert a.device.type == "cpu" and torch.equal(a, b)
    # cut after 2 epochs, resumed with device given explicitly ("cpu", then "auto" = cpu here:
    # the device is not compared on resume) -> the uninterrupted run, bit for bit
    train(TrainConfig(**kw), data, out_dir=tmp_path / "cut", stop_after=1)
    train(
        TrainConfig(**kw, device="cpu"), data, out_dir=tmp_path / "cut", resume=True, stop_after=1
    )
    torch.manual_seed(123)
    resumed = train(TrainConfig(**kw, device="auto"), data, out_dir=tmp_path / "cut", resume=True)
    assert resumed.history == default.history
    for a, b in zip(default.model.parameters(), resumed.model.parameters(), strict=True):
        assert torch.equal(a, b)


def test_rng_state_holds_cuda_only_on_cuda() -> None:
    s = _rng_state(torch.device("cpu"))
    assert set(s) == {"torch", "numpy", "python"} and set(_rng_state()) == set(s)
    first = torch.rand(3)
    _set_rng_state({**s, "cuda": torch.zeros(1, dtype=torch.uint8)}, torch.device("cpu"))
    assert torch.equal(torch.rand(3), first)  # the CUDA entry is left alone off CUDA


def test_predictor_device(tmp_path: Path, no_cuda: None) -> None:
    torch.manual_seed(0)
    net = KseNet(ModelConfig(k=2, len=16, point_widths=(8, 16), head_widths=(8,))).eval()
    assert cpu_copy(net) is net  # a CPU model is exported as it is, no copy
    path = export_model(net, tmp_path / "model.pt")
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (5, 16, 7)).astype(np.float32)
    m = rng.uniform(0, 1, (5, 16)) < 0.7
    ref = load_model(path).predict(x, m)
    pred = load_model(path, device="cpu")
    out = pred.predict(x, m)
    assert out.dtype == np.float64 and np.array_equal(out, ref)
    assert pred.to("auto") is pred and np.array_equal(pred.predict(x, m), ref)
    assert "device='cpu'" in repr(pred)
    with pytest.raises(ValueError, match=r"^device: 'cuda' requested but torch\.cuda"):
        load_model(path, device="cuda")
    with pytest.raises(ValueError, match="^device: must be"):
        pred.to("tpu")
    assert pred.device == torch.device("cpu")  # a refused move leaves the predictor as it was


def test_cli_device_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_cuda: None
) -> None:
    ds = tmp_path / "ds"
    make_toy_dataset(ds, 0, frames=20)
    for argv in (
        ["train", str(ds), "--out", str(tmp_path / "t"), "--device", "cuda", "--no-progress"],
        ["demo", "--quick", "--out", str(tmp_path / "d"), "--device", "tpu", "--no-progress"],
    ):
        assert main(argv) == 2
        lines = capsys.readouterr().err.splitlines()
        assert len(lines) == 1 and "device: " in lines[0] and "Traceback" not in lines[0], lines
    assert not (tmp_path / "t" / "checkpoint.pt").exists()
