# SPDX-License-Identifier: Apache-2.0
"""The experiment's --quick path end to end: every Table I row and figure, resume, config guard."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kse.experiment import ExperimentConfig, _table_rows, run_experiment


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("exp") / "quick"
    proc = subprocess.run(
        [sys.executable, "-m", "kse", "demo", "--quick", "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "Table I" in (out / "report.md").read_text()
    assert "| 1 | baseline SPF | 0 |" in proc.stdout  # Table I printed at the end
    return out, json.loads((out / "summary.json").read_text())


def test_quick_produces_every_row_and_figure(quick_run: tuple[Path, dict]) -> None:
    out, summary = quick_run
    cfg = ExperimentConfig.load(profile="quick")
    rows = _table_rows(cfg)
    # paper layout: 3 baseline rows + per K: 2 (no gating) + 3 per gating level; then the
    # correlated-error rows: the baseline SPF and per K the SPF and GSF, at every level
    paper = 3 + len(cfg.components) * (2 + 3 * 2)
    assert len(rows) == paper + 3 + len(cfg.components) * 2 * 3
    assert all("error_model" not in r for r in rows[:paper])
    assert all(r["error_model"] == "correlated" for r in rows[paper:])
    table = summary["table1"]
    assert [r["label"] for r in table] == [r["label"] for r in rows]
    for r in table:
        for cond in ("sunny", "night", "snowy"):
            res = r["results"][cond]
            assert np.isfinite(res["d_err"]) and res["d_err"] >= 0
            assert all(0 <= c <= 100 for c in res["credibility"])
            assert 0 <= res["n_r"] <= 100
            assert all(0 <= c <= 100 for c in res["credibility_exact"])
            assert np.isfinite(res["anees"]) and res["anees"] > 0
            if r["level"] == 0:
                assert res["n_r"] == 0.0  # no gating, nothing rejected
    csv_lines = (out / "table1.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 1 + len(table) * 3
    for name in ["fig3_calibration.png", "raw_fix_errors.png", "table1.md", "fig3_coverage.csv"]:
        assert (out / name).stat().st_size > 0
    for name in summary["figures"]["trajectories"] + summary["figures"]["consistency"]:
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert len(summary["figures"]["consistency"]) == 3
    corr = summary["error_correlation"]
    assert set(corr) == {"nkpm", "k1", "k3"}
    assert all(0 <= c["share"] < 1 for c in corr.values())
    rec = table[summary["recommended_row"] - 1]
    assert (rec["filter"], rec["gating"], rec["mixture"]) == ("gsf", "mixture_chi2", "k3")
    models = {r["model"] for r in summary["calibration"]}
    assert len(models) == 5 and len(summary["calibration"]) == 15


def test_resume_skips_finished_steps_and_reproduces(quick_run: tuple[Path, dict]) -> None:
    out, summary = quick_run
    ckpt = out / "models" / "k3" / "kse_net.pt"
    mtime = ckpt.stat().st_mtime_ns
    state = json.loads((out / "state.json").read_text())
    del state["done"]["table1"]  # as if the run had been interrupted during Table I
    (out / "state.json").write_text(json.dumps(state))
    again = run_experiment(ExperimentConfig.load(profile="quick"), out, progress=False)
    assert ckpt.stat().st_mtime_ns == mtime  # the models were not trained again
    assert again["table1"] == summary["table1"]  # deterministic filters: same Table I


def test_other_config_in_same_folder_is_refused(quick_run: tuple[Path, dict]) -> None:
    out, _ = quick_run
    cfg = ExperimentConfig.load(profile="quick", overrides={"epochs": 4})
    with pytest.raises(ValueError, match="another config"):
        run_experiment(cfg, out, progress=False)


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match="unknown experiment keys"):
        ExperimentConfig.load(profile="quick", overrides={"epoch": 3})
    with pytest.raises(ValueError, match="profile"):
        ExperimentConfig.load(profile="huge")
    with pytest.raises(ValueError, match="levels"):
        ExperimentConfig.load(profile="quick", overrides={"levels": [0.0, 1.5]})
