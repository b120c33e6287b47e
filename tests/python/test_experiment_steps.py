# SPDX-License-Identifier: Apache-2.0
"""kse.experiment as named steps (issue 25): the registry's order and names, the nested config
sections (train: TrainConfig, vapor_config: VaporConfig) with the old flat keys still loading
(a DeprecationWarning naming the new place), a run folder of the old layout resuming, and
`--from STEP` rerunning one step on a finished run with the same artifact."""

from kse.net.repro import pin_cpu_kernels

pin_cpu_kernels()  # before this process's torch runs a kernel (docs/kse-net.md)

import json  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402

from kse.cli import main as kse_main  # noqa: E402
from kse.experiment import STEP_NAMES, STEPS, ExperimentConfig, run_experiment  # noqa: E402
from kse.experiment.config import CONFIG_DIR, LEGACY_KEYS  # noqa: E402
from kse.experiment.steps import State  # noqa: E402

# the small run of test_experiment_seeds (its world and one-seed run, fixtures of this module too)
from test_experiment_seeds import FAST, one_seed, world  # noqa: E402, F401, I001

# the profiles of python/kse/configs/experiment.json in the flat layout before the sections
OLD_PROFILES: dict[str, Any] = {
    "base": {
        "seed": 0, "components": [1, 3], "len": 256, "epochs": 80, "batch_size": 16,
        "lr": 0.001, "lambda_reg": 0.0005, "val_fraction": 0.15, "levels": [0.0, 0.01, 0.025],
        "nkpm_bins": 10, "track": {}, "plot_every": 10, "grad_clip": 5.0,
    },
    "profiles": {
        "quick": {"sim_profile": "quick", "epochs": 3, "len": 64, "batch_size": 32,
                  "nkpm_bins": 4, "vapor_options": {"ref_stride": 4, "epochs": 20, "samples": 32}},
        "demo": {"sim_profile": "demo", "epochs": 20, "len": 128, "batch_size": 32,
                 "packed_training": True},
        "paper": {"sim_profile": "paper", "packed_training": True,
                  "vapor_options": {"ref_stride": 4, "epochs": 20}},
    },
}  # fmt: skip
# state.json's config of a quick run written before the sections (as that code wrote it)
OLD_QUICK_RECORD: dict[str, Any] = {
    "name": "quick", "seed": 0, "sim_profile": "quick", "sim_config": None, "dataset": None,
    "components": [1, 3], "len": 64, "epochs": 3, "batch_size": 32, "lr": 0.001,
    "lambda_reg": 0.0005, "grad_clip": 5.0, "point_widths": None, "val_fraction": 0.15,
    "levels": [0.0, 0.01, 0.025], "nkpm_bins": 4, "recalibrate": True, "track": {},
    "plot_every": 10, "vapor": True,
    "vapor_options": {"ref_stride": 4, "epochs": 20, "samples": 32},
    "device": "cpu", "packed_training": False, "threads": 0,
}  # fmt: skip
VOLATILE = ("timings", "wall_s")  # summary.json's clock readings


def _stable(out: Path) -> dict[str, Any]:
    d = json.loads((out / "summary.json").read_text())
    return {k: v for k, v in d.items() if k not in VOLATILE}


def _old_record(cfg: ExperimentConfig, vapor_options: dict[str, Any]) -> dict[str, Any]:
    """cfg's record in the flat layout (what state.json held before the sections)."""
    d = cfg.to_dict()
    train = d.pop("train")
    d.pop("vapor_config")
    for old, new in LEGACY_KEYS.items():
        if new.startswith("train."):
            value: Any = train
            for key in new.split(".")[1:]:
                value = value[key]
            d[old] = value
    d["point_widths"] = None  # the default widths
    d["vapor_options"] = vapor_options
    return d


def test_the_registry_names_the_steps_in_order() -> None:
    assert STEP_NAMES == (
        "simulate", "train", "predict", "vapor", "correlation", "fig3", "table", "confidence",
        "plots", "report",
    )  # fmt: skip
    assert tuple(s.name for s in STEPS) == STEP_NAMES
    for i, step in enumerate(STEPS):  # a step takes the artifacts of steps before it
        assert set(step.needs) <= set(STEP_NAMES[:i]), step.name
        assert step.doc and callable(step.fn) and isinstance(step.output, type)
    # the issue's pipeline, in its order
    issue = ["simulate", "train", "table", "report"]
    assert [n for n in STEP_NAMES if n in issue] == issue
    from kse.cli.experiment import STEPS as CLI_STEPS

    assert CLI_STEPS == STEP_NAMES  # the names `--from` offers


def test_old_flat_config_loads_with_a_deprecation_warning(tmp_path: Path) -> None:
    old = tmp_path / "old.json"
    old.write_text(json.dumps(OLD_PROFILES))
    for profile in ("quick", "demo", "paper"):
        with pytest.warns(DeprecationWarning) as got:
            cfg = ExperimentConfig.load(old, profile=profile)
        assert cfg == ExperimentConfig.load(profile=profile)
        messages = [str(w.message) for w in got]
        assert any("'epochs' is deprecated: it is now 'train.epochs'" in m for m in messages)
        assert any("'len' is deprecated: it is now 'train.model.len'" in m for m in messages)
        if profile != "demo":
            assert any("'vapor_options' is deprecated: it is now 'vapor_config'" in m
                       for m in messages)  # fmt: skip
    # an override of the old layout: the same config as its dotted and its nested forms
    with pytest.warns(DeprecationWarning, match=r"overrides: experiment key 'epochs'"):
        flat = ExperimentConfig.load(profile="quick", overrides={"epochs": 5})
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        dotted = ExperimentConfig.load(profile="quick", overrides={"train.epochs": 5})
        nested = ExperimentConfig.load(profile="quick", overrides={"train": {"epochs": 5}})
    assert flat == dotted == nested and dotted.train.epochs == 5
    assert dotted.train.model.len == 64  # a section merges key by key
    assert ExperimentConfig.from_dict(OLD_QUICK_RECORD) == ExperimentConfig.load(profile="quick")


def test_the_cli_names_an_old_key_and_its_new_place(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["experiment", str(CONFIG_DIR / "experiment.json"), "--profile", "quick", "--set",
            "epochs=0"]  # fmt: skip
    assert kse_main(argv) == 2
    err = capsys.readouterr().err
    warning = "overrides: experiment key 'epochs' is deprecated: it is now 'train.epochs'"
    assert f"kse experiment: warning: {warning}" in err
    assert "kse experiment: error: train.epochs, train.model.len and train.batch_size" in err


def test_config_sections_errors() -> None:
    for key in ("epoch", "train.epoch", "train.model.lenn", "vapor_config.sample"):
        with pytest.raises(ValueError, match=rf"unknown experiment keys \['{key}'\]"):
            ExperimentConfig.load(profile="quick", overrides={key: 1})
    with pytest.raises(ValueError, match=r"train\.seed: set by the experiment from its seed"):
        ExperimentConfig.load(profile="quick", overrides={"train.seed": 3})
    with pytest.raises(ValueError, match=r"train\.device: set by the experiment from its device"):
        ExperimentConfig(train={"device": "auto"}).validate()  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^train: need batch_size >= 1"):
        ExperimentConfig.load(profile="quick", overrides={"train.lr": -1.0})
    with pytest.raises(ValueError, match="train.epochs, train.model.len and train.batch_size"):
        ExperimentConfig.load(profile="quick", overrides={"train.epochs": 0})
    with pytest.raises(ValueError, match=r"vapor_config\.objective"):
        ExperimentConfig.load(profile="quick", overrides={"vapor_config.objective": "x"})
    cfg = ExperimentConfig.load(profile="demo")
    tc = cfg.train_config(3, seed=4, progress=False)  # the TrainConfig of one net
    assert (tc.model.k, tc.model.len, tc.seed, tc.epochs, tc.packed) == (3, 128, 7, 20, True)
    assert "seed" not in cfg.to_dict()["train"] and "k" not in cfg.to_dict()["train"]["model"]


def test_an_old_layout_state_resumes(tmp_path: Path) -> None:
    """state.json's config in the flat layout is read onto the sections: the run it describes
    resumes (RESUME_IGNORED as before, now dotted: train.packed), a changed setting is named in
    the new layout, and the next mark writes the new layout."""
    (tmp_path / "state.json").write_text(
        json.dumps({"config": OLD_QUICK_RECORD, "done": {"dataset": {}}, "timings": {}})
    )
    cfg = ExperimentConfig.load(profile="quick")
    assert State(tmp_path, cfg).done("dataset")
    moved = ExperimentConfig.load(profile="quick", overrides={"train.packed": True, "threads": 1,
                                                               "name": "x"})  # fmt: skip
    assert State(tmp_path, moved).done("dataset")
    for over, key in (({"train.epochs": 4}, "train.epochs"),
                      ({"vapor_config.samples": 8}, "vapor_config.samples")):  # fmt: skip
        other = ExperimentConfig.load(profile="quick", overrides=over)
        with pytest.raises(ValueError, match=rf"setting '{key}' differs: stored"):
            State(tmp_path, other)
    State(tmp_path, cfg).mark("train_k1", 1.0)
    stored = json.loads((tmp_path / "state.json").read_text())
    assert stored["config"] == cfg.to_dict() and set(stored["done"]) == {"dataset", "train_k1"}


def test_finished_run_resumes_and_reruns_one_step(
    one_seed: Path,  # noqa: F811
    world: Path,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A finished run (its state.json in the old layout) again: nothing runs, the same summary.
    `--from table`: Table I runs again (its marker and files dropped), byte for byte the same,
    the models and the fix-error correlations are not touched; `--from correlation` the same."""
    out = one_seed
    cfg = ExperimentConfig.load(profile="quick", overrides={**FAST, "dataset": str(world)})
    state = json.loads((out / "state.json").read_text())
    state["config"] = _old_record(cfg, {"ref_stride": 4, "epochs": 20, "samples": 32})
    (out / "state.json").write_text(json.dumps(state))
    # the checkpointed artifacts (table1.md and .csv are rendered again every run)
    kept = ("table1.json", "error_correlation.json", "models/k1/kse_net.pt", "predictions.npz")
    files = (*kept, "table1.md", "table1.csv")
    before = {f: (out / f).read_bytes() for f in files}
    mtime = {f: (out / f).stat().st_mtime_ns for f in kept}
    summary = _stable(out)
    run_experiment(cfg, out, progress=False)  # resumed: every step done
    assert {f: (out / f).stat().st_mtime_ns for f in kept} == mtime
    assert {f: (out / f).read_bytes() for f in files} == before
    assert _stable(out) == summary
    sets = [x for k, v in FAST.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    argv = ["experiment", str(CONFIG_DIR / "experiment.json"), "--profile", "quick", "--out",
            str(out), "--dataset", str(world), "--no-progress", "--from", "table",
            *sets]  # fmt: skip
    capsys.readouterr()
    assert kse_main(argv) == 0
    assert "--from table: runs again table, confidence, plots, report" in capsys.readouterr().out
    assert {f: (out / f).read_bytes() for f in files} == before
    new = {f: (out / f).stat().st_mtime_ns for f in kept}
    assert new["table1.json"] != mtime["table1.json"]  # run again
    assert all(new[f] == mtime[f] for f in kept[1:])  # the steps before it: resumed
    assert _stable(out) == summary
    run_experiment(cfg, out, progress=False, rerun_from="correlation")
    assert {f: (out / f).read_bytes() for f in files} == before
    assert (out / "error_correlation.json").stat().st_mtime_ns != mtime["error_correlation.json"]
    assert _stable(out) == summary


def test_from_needs_a_run_and_a_step(tmp_path: Path) -> None:
    cfg = ExperimentConfig.load(profile="quick")
    with pytest.raises(ValueError, match=r"no step 'tabel': the steps are simulate, train, "):
        run_experiment(cfg, tmp_path, progress=False, rerun_from="tabel")
    with pytest.raises(ValueError, match=r"--from table: .* holds no run \(no state\.json\)"):
        run_experiment(cfg, tmp_path / "none", progress=False, rerun_from="table")
    assert not (tmp_path / "none").exists()
