# SPDX-License-Identifier: Apache-2.0
"""Reproducible training (kse.net.repro): the pinned CPU kernels give the bits of an AVX2-only
machine, the caller's thread count does not change them, the run records its numeric environment
(checkpoints, summary.json), and a pin that comes after torch says so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import kse
from kse.experiment import ExperimentConfig
from kse.experiment.run import _summary
from kse.experiment.steps import State
from kse.net import repro
from kse.net.train import TrainConfig

HERE = Path(__file__).resolve().parent
PIN_VARS = ("KSE_CPU_KERNELS", "ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS",
            "ONEDNN_MAX_CPU_ISA")  # fmt: skip
# What an x86-64 machine without AVX-512 would select, written out here (not read from
# kse.net.repro), set before torch loads: the oracle of "another x86 machine".
AVX2_MACHINE = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "MKL_CBWR": "COMPATIBLE",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
}

# A tiny training in a fresh process: argv = out folder, "pin" (call kse's pin before torch is
# imported) or "-", the torch threads the caller sets before train(). Saves the state dict, the
# loss history and the checkpoint's numerics to out/result.pt.
CHILD = """
import sys
out, pin, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
if pin == "pin":
    from kse.net.repro import pin_cpu_kernels
    pin_cpu_kernels()
import torch
sys.path.insert(0, sys.argv[4])
from test_train import toy_data
from kse.net.model import ModelConfig
from kse.net.train import TrainConfig, load_checkpoint, train
torch.set_num_threads(threads)
data, _ = toy_data(300, 1)
model = ModelConfig(k=3, len=32, point_widths=(32, 64), head_widths=(64,))
cfg = TrainConfig(model=model, batch_size=16, epochs=2, seed=0, progress=False)
res = train(cfg, data, out_dir=out)
numerics = load_checkpoint(out + "/checkpoint.pt")["numerics"]
torch.save({"state": res.model.state_dict(), "history": res.history, "numerics": numerics},
           out + "/result.pt")
"""


def _child_env(extra: dict[str, str]) -> dict[str, str]:
    """This process's environment without any pin variable (an earlier train() in this process
    may have set them), plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in PIN_VARS}
    return {**env, **extra}


def _train_child(out: Path, pin: bool, threads: int, extra: dict[str, str]) -> dict[str, Any]:
    out.mkdir(parents=True)
    args = [sys.executable, "-c", CHILD, str(out), "pin" if pin else "-", str(threads), str(HERE)]
    subprocess.run(args, env=_child_env(extra), check=True, capture_output=True, text=True)
    result: dict[str, Any] = torch.load(out / "result.pt", weights_only=False)
    return result


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    root = tmp_path_factory.mktemp("repro")
    return {
        "pinned_t1": _train_child(root / "pinned_t1", True, 1, {}),
        "pinned_t2": _train_child(root / "pinned_t2", True, 2, {}),
        "avx2_machine": _train_child(root / "avx2_machine", False, 2, AVX2_MACHINE),
        "native": _train_child(root / "native", False, 1, {"KSE_CPU_KERNELS": "native"}),
    }


def _same_bits(a: dict[str, Any], b: dict[str, Any]) -> bool:
    sa, sb = a["state"], b["state"]
    assert sa.keys() == sb.keys()
    return all(torch.equal(sa[k], sb[k]) for k in sa) and a["history"] == b["history"]


def test_pinned_training_gives_the_bits_of_an_avx2_only_machine(runs: dict[str, Any]) -> None:
    pinned, other = runs["pinned_t2"], runs["avx2_machine"]
    assert pinned["numerics"]["cpu_capability"] == "AVX2"
    assert other["numerics"]["cpu_capability"] == "AVX2"
    assert pinned["numerics"]["pin"] == "pinned" and other["numerics"]["pin"] == "pinned"
    assert len(pinned["history"]["train"]) == 2
    assert _same_bits(pinned, other)


def test_the_callers_thread_count_does_not_change_the_pinned_bits(runs: dict[str, Any]) -> None:
    one, two = runs["pinned_t1"], runs["pinned_t2"]
    for r in (one, two):  # train() ran on its own thread count, deterministic
        assert r["numerics"]["intra_op_threads"] == 1 and r["numerics"]["train_threads"] == 1
        assert r["numerics"]["deterministic"] is True
    assert _same_bits(one, two)


def test_without_the_pin_the_machines_own_mkl_path_gives_other_bits(runs: dict[str, Any]) -> None:
    native = runs["native"]
    assert native["numerics"]["pin"] == "native"
    assert all(native["numerics"]["env"][k] is None for k in AVX2_MACHINE)
    # the pin matters: MKL's own dispatch (not its COMPATIBLE branch) rounds the products
    # otherwise. (ATen's AVX512 and AVX2 kernels give the same bits for this model on this
    # machine: docs/kse-net.md, "Reproducible training".)
    assert not _same_bits(native, runs["pinned_t1"])


def test_record_holds_versions_kernel_level_and_threads() -> None:
    import numpy

    rec = repro.record(0)
    json.dumps(rec)  # JSON-able
    assert rec["torch"] == torch.__version__ and rec["numpy"] == numpy.__version__
    assert rec["kse"] == kse.__version__
    assert rec["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert rec["train_threads"] == repro.TRAIN_THREADS == 1
    assert rec["inter_op_threads"] == torch.get_num_interop_threads()
    assert set(rec["env"]) >= set(AVX2_MACHINE)
    before = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    with repro.training_numerics(3):
        inside = repro.record()
        assert inside["intra_op_threads"] == 3 and inside["deterministic"] is True
    assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == before
    assert repro.record(2)["train_threads"] == 2


def test_summary_json_carries_the_numerics(tmp_path: Path) -> None:
    cfg = ExperimentConfig(threads=2)
    state = State(tmp_path, cfg)
    summary = _summary(
        cfg, state, time.time(), tmp_path, [], [], [], [], [], {}, None, {}, [], []
    )  # fmt: skip
    got = json.loads(json.dumps(summary))["numerics"]
    assert got["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert got["torch"] == torch.__version__ and got["train_threads"] == 2
    assert got["env"].keys() == set(repro.RECORDED_ENV)


def test_a_pin_after_torch_warns_and_respects_the_users_values(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(repro, "_PIN", {})
    for k in PIN_VARS:  # set, then removed: monkeypatch restores what the pin sets, too
        monkeypatch.setenv(k, "")
        monkeypatch.delenv(k)
    torch.ones(4).sum()  # torch has run: ATen's level is chosen
    assert torch.backends.cpu.get_cpu_capability() != "DEFAULT"
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")  # the user's value wins
    with pytest.warns(repro.LatePinWarning, match="ATen uses .* before importing torch"):
        assert repro.pin_cpu_kernels() == "late"
    assert os.environ["ATEN_CPU_CAPABILITY"] == "default"
    assert "MKL_CBWR" not in os.environ  # unset again: children run the kernels this process runs
    assert repro.record()["pin"] == "late"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: a second late pin is quiet, and still "late"
        assert repro.pin_cpu_kernels() == "late"
    monkeypatch.setattr(repro, "_PIN", {})
    monkeypatch.setenv("KSE_CPU_KERNELS", "native")
    assert repro.pin_cpu_kernels() == "native" and "MKL_CBWR" not in os.environ
    monkeypatch.setenv("KSE_CPU_KERNELS", "avx512")
    with pytest.raises(ValueError, match=r"^KSE_CPU_KERNELS: must be one of"):
        repro.pin_cpu_kernels()


LATE = """
import sys, warnings
import torch
from kse.net.repro import pin_cpu_kernels, record
if sys.argv[1] == "ran":
    torch.ones(4).sum()  # a kernel: ATen chooses its level now
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    status = pin_cpu_kernels()
print(status, record()["cpu_capability"], len(caught))
"""


def test_a_pin_after_import_torch_applies_until_torch_runs_a_kernel() -> None:
    def child(arg: str) -> list[str]:
        args = [sys.executable, "-c", LATE, arg]
        out = subprocess.run(args, env=_child_env({}), check=True, capture_output=True, text=True)
        return out.stdout.split()

    native = subprocess.run(
        [sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
        env=_child_env({}), check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    # imported only (as `from kse.net.train import train` does): the pin still applies, quietly
    assert child("imported") == ["pinned", "AVX2", "0"]
    # a kernel ran first: ATen keeps the machine's level, and the pin says so (on a machine whose
    # own level is AVX2 the ATen kernels are the pinned ones anyway)
    assert child("ran") == (["late", native, "1"] if native != "AVX2" else ["pinned", "AVX2", "0"])


def test_bad_settings_are_value_errors_naming_the_argument() -> None:
    with pytest.raises(ValueError, match=r"^threads: must be an integer >= 0"):
        repro.train_threads(-1)
    with pytest.raises(ValueError, match=r"^num_threads must be >= 0"):
        TrainConfig(num_threads=-1)
    with pytest.raises(ValueError, match=r"^threads:"), repro.training_numerics(True):
        pass
    with pytest.raises(ValueError, match=r"^seed: must be an integer"):
        repro.seed_all(1.5)  # type: ignore[arg-type]


def test_seed_all_seeds_every_global_stream() -> None:
    import random

    repro.seed_all(7)
    a = (torch.rand(3), np.random.random(3), random.random())
    repro.seed_all(7)
    b = (torch.rand(3), np.random.random(3), random.random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    repro.seed_all(8)
    assert not torch.equal(torch.rand(3), a[0])
