# SPDX-License-Identifier: Apache-2.0
"""kse experiment --engine ray: the trainings (per K and seed) and Table I's rows as Ray tasks
on a local cluster of 2 CPUs write table1.md, table1.csv and summary.json as the serial engine
does, byte for byte (up to summary.json's clock readings); without ray, a one-line error."""

from kse.net.repro import pin_cpu_kernels

pin_cpu_kernels()  # before this process's torch runs a kernel (docs/kse-net.md)

import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402

from kse.cli import main as kse_main  # noqa: E402
from kse.experiment import ExperimentConfig, run_experiment  # noqa: E402
from kse.experiment.config import CONFIG_DIR  # noqa: E402

# the quick profile, smaller: no VAPOR, K = 1 only, one epoch, no gating level; one torch
# thread (2 threads stall each other on a shared 2-core machine, docs/experiment.md)
FAST: dict[str, Any] = {
    "vapor": False,
    "components": [1],
    "train.epochs": 1,
    "levels": [0.0],
    "threads": 1,
}
VOLATILE = ("timings", "wall_s")  # summary.json's clock readings


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from kse.sim import SimConfig, simulate

    d = tmp_path_factory.mktemp("world") / "dataset"
    sim = SimConfig.load(profile="quick")
    sim.seed = 0
    simulate(sim, d, progress=False)
    return d


def _stable(out: Path) -> dict[str, Any]:
    d = json.loads((out / "summary.json").read_text())
    return {k: v for k, v in d.items() if k not in VOLATILE}


def test_ray_engine_writes_the_serial_engines_files(
    cluster: Any, world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two seeds, one K: 2 trainings and 8 + 6 rows as Ray tasks; the same files; summary.json
    records the same numeric environment (the driver's, though it trained nothing itself)."""
    cfg = ExperimentConfig.load(profile="quick", overrides={**FAST, "dataset": str(world)})
    serial, ray_out = tmp_path / "serial", tmp_path / "ray"
    for out, engine in ((ray_out, "ray"), (serial, "serial")):
        monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)  # a training sets it
        run_experiment(cfg, out, progress=False, seeds=2, engine=engine)
    for name in ("table1.md", "table1.csv", "seeds/seed1/table1.json", "table1.json"):
        assert (ray_out / name).read_bytes() == (serial / name).read_bytes(), name
    assert _stable(ray_out) == _stable(serial)
    assert "±" in (ray_out / "table1.md").read_text()
    for run in (serial, ray_out):  # each seed's checkpoints in its own folder
        assert (run / "models" / "k1" / "checkpoint.pt").is_file()
        assert (run / "seeds" / "seed1" / "models" / "k1" / "checkpoint.pt").is_file()
    state = json.loads((ray_out / "seeds" / "seed1" / "state.json").read_text())
    assert {"train_k1", "predict", "table1"} <= set(state["done"])


def test_ray_engine_without_ray_names_the_extra(
    world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    from kse.experiment.engine import make_map

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as where it is absent
    msg = "--engine ray needs the optional package ray: pip install 'kse[ray]'"
    with pytest.raises(ImportError) as info:
        make_map("ray")
    assert str(info.value) == msg
    argv = ["experiment", str(CONFIG_DIR / "experiment.json"), "--profile", "quick",
            "--dataset", str(world), "--out", str(tmp_path / "x"), "--engine", "ray",
            "--no-progress"]  # fmt: skip
    assert kse_main(argv) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing ran
    with pytest.raises(ValueError, match="--address: only with --engine ray"):
        make_map("serial", address="auto")
    assert kse_main([*argv[:-3], "--address", "auto", "--no-progress"]) == 2
