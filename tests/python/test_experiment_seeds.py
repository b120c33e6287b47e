# SPDX-License-Identifier: Apache-2.0
"""kse experiment --seeds N: KSE-Net trained with N training seeds, Table I's KSE-Net cells as
mean ± sd (sample sd) with every seed's values in summary.json's ``seeds``; one seed is the
output of a run without the option; an interrupted run resumes per seed."""

from kse.net.repro import pin_cpu_kernels

pin_cpu_kernels()  # before this process's torch runs a kernel (docs/kse-net.md)

import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kse.cli import main as kse_main  # noqa: E402
from kse.experiment import ExperimentConfig, run_experiment  # noqa: E402
from kse.experiment.config import CONFIG_DIR  # noqa: E402

# the quick profile, smaller: no VAPOR, K = 1 only, one epoch, two gating levels; one torch
# thread (2 threads stall each other on a shared 2-core machine, docs/experiment.md)
FAST: dict[str, Any] = {
    "vapor": False,
    "components": [1],
    "train.epochs": 1,
    "levels": [0.0, 0.01],
    "threads": 1,
}
VOLATILE = ("timings", "wall_s")  # summary.json's clock readings


def _cfg(world: Path) -> ExperimentConfig:
    return ExperimentConfig.load(profile="quick", overrides={**FAST, "dataset": str(world)})


def _stable(out: Path) -> dict[str, Any]:
    d = json.loads((out / "summary.json").read_text())
    return {k: v for k, v in d.items() if k not in VOLATILE}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick profile's simulated world, as kse experiment simulates it (seed 0)."""
    from kse.sim import SimConfig, simulate

    d = tmp_path_factory.mktemp("world") / "dataset"
    sim = SimConfig.load(profile="quick")
    sim.seed = 0
    simulate(sim, d, progress=False)
    return d


@pytest.fixture(scope="module")
def one_seed(world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("one") / "run"
    run_experiment(_cfg(world), out, progress=False)  # as before --seeds existed
    return out


def test_one_seed_is_the_run_without_the_option(
    one_seed: Path, world: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--seeds 1 --engine serial writes table1.md, table1.csv and summary.json byte for byte as
    run_experiment without them (up to summary.json's clock readings), with no seeds field and
    no seeds folder; the one-seed Table I is the plain format of its table1.json."""
    from kse.experiment.table import format_table

    out = tmp_path / "cli"
    sets = [x for k, v in FAST.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    argv = ["experiment", str(CONFIG_DIR / "experiment.json"), "--profile", "quick", "--out",
            str(out), "--dataset", str(world), "--seeds", "1", "--engine", "serial",
            "--no-progress", *sets]  # fmt: skip
    assert kse_main(argv) == 0
    assert (out / "table1.md").read_text() in capsys.readouterr().out
    for name in ("table1.md", "table1.csv"):
        assert (out / name).read_bytes() == (one_seed / name).read_bytes(), name
    raw = (out / "summary.json").read_text()
    assert _stable(out) == _stable(one_seed)
    assert "seeds" not in json.loads(raw) and not (out / "seeds").exists()
    assert "±" not in (out / "table1.md").read_text()
    summary = json.loads(raw)
    table = json.loads((out / "table1.json").read_text())
    assert table == summary["table1"]
    plain = format_table(table, summary["conditions"], [])  # the first line: the fixes' errors
    assert plain.split("\n", 1)[1] == (out / "table1.md").read_text().split("\n", 1)[1]


@pytest.fixture(scope="module")
def two_seeds(one_seed: Path, tmp_path_factory: pytest.TempPathFactory, world: Path) -> Path:
    """--seeds 2 in a copy of the one-seed run: seed 0's steps are resumed, seed 1 trains."""
    out = tmp_path_factory.mktemp("two") / "run"
    shutil.copytree(one_seed, out)
    run_experiment(_cfg(world), out, progress=False, seeds=2)
    return out


def test_two_seeds_report_mean_and_sample_sd(one_seed: Path, two_seeds: Path) -> None:
    """Each KSE-Net cell: the mean and the sample sd (ddof = 1) of the two seeds' values, min and
    max; seed 0's values are the one-seed run's, seed 1's its folder's table1.json; the
    baseline rows ran once (seed 0) and are taken as they are."""
    out = two_seeds
    summary = json.loads((out / "summary.json").read_text())
    info = summary["seeds"]
    assert info["version"] == 1 and info["seeds"] == [0, 1] and "ddof = 1" in info["sd"]
    assert info["folders"] == {"0": ".", "1": "seeds/seed1"}
    t0 = {r["row"]: r for r in json.loads((one_seed / "table1.json").read_text())}
    t1 = {r["row"]: r for r in json.loads((out / "seeds" / "seed1" / "table1.json").read_text())}
    assert set(t1) == {n for n, r in t0.items() if r["mixture"] == "k1"}
    assert len(summary["table1"]) == len(t0) == len(info["rows"])
    spread = []
    for mean_row, ri in zip(summary["table1"], info["rows"], strict=True):
        n = ri["row"]
        assert mean_row["row"] == n and ri["trains"] == (n in t1)
        if not ri["trains"]:
            assert ri["seeds"] == [0] and mean_row == t0[n]
            continue
        assert ri["seeds"] == [0, 1]
        for c, res in t0[n]["results"].items():
            for m, v0 in res.items():
                v = np.array([v0, t1[n]["results"][c][m]], dtype=np.float64)
                st = ri["results"][c][m]
                assert st["values"] == [v0, t1[n]["results"][c][m]]
                np.testing.assert_allclose(st["mean"], v.mean(axis=0), rtol=1e-12)
                np.testing.assert_allclose(st["sd"], v.std(axis=0, ddof=1), rtol=1e-12)
                np.testing.assert_allclose(st["min"], v.min(axis=0))
                np.testing.assert_allclose(st["max"], v.max(axis=0))
                assert mean_row["results"][c][m] == st["mean"]
                spread.append(np.max(st["sd"]))
    assert max(spread) > 0  # the seeds train different nets
    md = (out / "table1.md").read_text()
    assert "mean ± sd over 2 training seeds (0, 1;" in md and "ddof = 1" in md
    k1 = next(r for r in info["rows"] if r["trains"])
    d = k1["results"]["sunny"]["d_err"]
    assert f"| {k1['row']} | " in md and f"{d['mean']:.3f} ± {d['sd']:.3f}" in md
    base = next(r for r in info["rows"] if not r["trains"])
    line = next(x for x in md.splitlines() if x.startswith(f"| {base['row']} | "))
    assert "±" not in line
    assert set(info["training"]) == {"0", "1"} and "k1" in info["training"]["1"]


def test_interrupted_seeds_resume(two_seeds: Path, world: Path, monkeypatch: pytest.MonkeyPatch,
                                  tmp_path: Path) -> None:  # fmt: skip
    """Seed 1 interrupted inside Table I (after 2 of its rows) and, in a second copy, after its
    training's checkpoint but before its export: the rerun resumes in seed 1's folder (seed 0's
    model is not trained again) and writes the uninterrupted run's Table I."""
    import kse.experiment.run as run_mod

    want = _stable(two_seeds)
    out = tmp_path / "a"
    shutil.copytree(two_seeds, out)
    s1 = out / "seeds" / "seed1"
    for st_path in (out / "state.json", s1 / "state.json"):
        st = json.loads(st_path.read_text())
        del st["done"]["table1"]
        st_path.write_text(json.dumps(st))
    (s1 / "table1.json").unlink()
    calls: list[int] = []
    real = run_mod.row_task

    def flaky(job: dict[str, Any], shared: dict[str, Any]) -> dict[str, Any]:
        if job["seed"] == 1:
            if len(calls) == 2:
                raise KeyboardInterrupt
            calls.append(job["row"])
        return real(job, shared)

    monkeypatch.setattr(run_mod, "row_task", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(_cfg(world), out, progress=False, seeds=2)
    assert len(json.loads((s1 / "table1.partial.json").read_text())) == 2
    monkeypatch.setattr(run_mod, "row_task", real)
    mtime = (out / "models" / "k1" / "kse_net.pt").stat().st_mtime_ns
    run_experiment(_cfg(world), out, progress=False, seeds=2)
    assert _stable(out) == want
    assert not (s1 / "table1.partial.json").exists()
    assert (out / "models" / "k1" / "kse_net.pt").stat().st_mtime_ns == mtime
    # interrupted after seed 1's last epoch (its checkpoint) but before the export
    out = tmp_path / "b"
    shutil.copytree(two_seeds, out)
    s1 = out / "seeds" / "seed1"
    st = json.loads((s1 / "state.json").read_text())
    for step in ("train_k1", "predict", "table1"):
        del st["done"][step]
    (s1 / "state.json").write_text(json.dumps(st))
    for name in (
        "models/k1/kse_net.pt",
        "predictions.npz",
        "table1.json",
        "error_correlation.json",
    ):
        (s1 / name).unlink()
    assert (s1 / "models" / "k1" / "checkpoint.pt").is_file()
    run_experiment(_cfg(world), out, progress=False, seeds=2)
    assert _stable(out) == want


def test_seeds_must_be_positive(world: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"seeds: must be an integer >= 1, got 0"):
        run_experiment(_cfg(world), tmp_path / "x", progress=False, seeds=0)
    argv = ["experiment", str(CONFIG_DIR / "experiment.json"), "--seeds", "0"]
    assert kse_main(argv) == 2


def test_the_serial_engine_does_not_import_ray() -> None:
    code = ("import sys, kse.cli.experiment, kse.experiment.run, kse.experiment.engine, "
            "kse.experiment.tasks; print('ray' in sys.modules)")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "False"
