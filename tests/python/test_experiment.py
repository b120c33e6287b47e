# SPDX-License-Identifier: Apache-2.0
"""The experiment's --quick path end to end: every Table I row and figure, resume, config guard."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kse.experiment import ExperimentConfig, run_experiment, table_rows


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
    assert "| 1 | VAPOR GSF | 0 |" in proc.stdout  # Table I printed at the end
    assert "| 2 | baseline SPF | 0 |" in proc.stdout
    # the confidence section (docs/confidence.md) printed after Table I, as written
    assert "Confidence of the fixes against the place-recognition scores" in proc.stdout
    assert (out / "confidence.md").read_text().strip() in proc.stdout
    return out, json.loads((out / "summary.json").read_text())


def test_quick_produces_every_row_and_figure(quick_run: tuple[Path, dict]) -> None:
    out, summary = quick_run
    cfg = ExperimentConfig.load(profile="quick")
    rows = table_rows(cfg)
    # paper layout: VAPOR, 3 baseline rows + per K: 2 (no gating) + 3 per gating level; then
    # the correlated-error rows: the baseline SPF and per K the SPF and GSF, at every level; then
    # per K the SPF and GSF with the correlated part per regime, at every level; then per K > 1
    # one Gaussian with the mixture update, white and per regime, at every level
    paper = 1 + 3 + len(cfg.components) * (2 + 3 * 2)
    corr_rows = 3 + len(cfg.components) * 2 * 3
    regime_rows = len(cfg.components) * 2 * 3
    one = sum(k > 1 for k in cfg.components) * 2 * 3
    assert len(rows) == paper + corr_rows + regime_rows + one
    assert all("error_model" not in r for r in rows[:paper])
    assert all(r["error_model"] == "correlated" for r in rows[paper : paper + corr_rows])
    tail = rows[paper + corr_rows :]
    assert all(r["error_model"] == "regime" for r in tail[:regime_rows])
    assert all(r.get("max_components") == 1 for r in tail[regime_rows:])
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
            if r["level"] == 0 and r["mixture"] != "vapor":
                assert res["n_r"] == 0.0  # no gating, nothing rejected (VAPOR's jumping fixes
                # can trip the runner's speed gate, which counts as a rejection)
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
    # its error model: the one of lower filtered-credibility loss on the val drives
    k3 = corr["k3"]
    assert k3["regime_loss"] == min(f["loss"] for f in k3["regime_fit"] + k3["regime_refine"])
    chosen = "regime" if k3["regime_loss"] < k3["share_loss"] else "correlated"
    assert (rec["error_model"], rec["level"]) == (k3["error_model"], 0.01) == (chosen, 0.01)
    for key in ("k1", "k3"):  # the per-regime sizes: one per recalibration regime, > 0
        c = corr[key]
        state = json.loads((out / "state.json").read_text())
        n_reg = len(state["done"][f"train_{key}"]["recalibration"]["scale"])
        assert len(c["regime_sigma"]) == n_reg and min(c["regime_sigma"]) > 0
        assert c["regime_scale"] in [f["scale"] for f in c["regime_fit"]]
        assert c["regime_scale"] == min(c["regime_fit"], key=lambda f: f["loss"])["scale"]
        # refined per regime from that scale: the sizes are the chosen scales x the base, and
        # the choice is the lowest loss evaluated
        chosen = min(c["regime_refine"], key=lambda f: f["loss"])
        np.testing.assert_allclose(chosen["scales"], c["regime_scales"], rtol=1e-12)
        np.testing.assert_allclose(
            c["regime_sigma"], np.multiply(c["regime_scales"], c["regime_base"]), rtol=1e-12
        )
        beside = json.loads((out / "models" / key / "error_correlation.json").read_text())
        assert beside == c
    # Recall@N of the simulated retrieval per evaluation drive (its candidates are stored)
    assert set(summary["recall"]) == {"sunny", "night", "snowy"}
    for rec in summary["recall"].values():
        r25, r10 = rec["recall"]["25"], rec["recall"]["10"]
        assert 0 <= r10["1"] <= r25["1"] <= r25["5"] <= r25["10"] <= 1
    assert "Recall@N" in (out / "report.md").read_text()
    models = {r["model"] for r in summary["calibration"]}
    assert len(models) == 7 and len(summary["calibration"]) == 21
    assert "GM 2-D HPD level (K=3, not recalibrated)" in models
    assert "VAPOR 2-D HPD level (K=3)" in models


def test_quick_has_the_vapor_row(quick_run: tuple[Path, dict]) -> None:
    """Row 1 is VAPOR in the GSF without gating, on its own fixes (not the retrieval's), with
    finite numbers; Fig. 3 has its row; its renders, model and predictions are in the folder."""
    from kse.io.dataset import Dataset

    out, summary = quick_run
    row = summary["table1"][0]
    assert (row["row"], row["mixture"], row["filter"], row["gating"], row["level"]) == (
        1, "vapor", "gsf", "none", 0.0,
    )  # fmt: skip
    assert row["group"] == "VAPOR [zangeneh2023]"
    assert [r for r in summary["table1"] if r["mixture"] == "vapor"] == [row]
    for res in row["results"].values():
        assert np.isfinite(res["d_err"]) and res["d_err"] > 0 and 0 <= res["n_r"] < 100
        assert all(np.isfinite(c) for c in res["credibility"] + res["credibility_exact"])
    cal = [r for r in summary["calibration"] if r["model"].startswith("VAPOR")]
    assert {r["condition"] for r in cal} == {"sunny", "night", "snowy"}
    assert all(0 <= r[f"cov_{lv}"] <= 100 for r in cal for lv in ("68.3", "95.4", "99.7"))
    assert "VAPOR" in (out / "fig3_coverage.csv").read_text()
    vap = summary["vapor"]
    assert vap["rows"] == [1] and set(vap["fix_error"]) == {"sunny", "night", "snowy"}
    md = (out / "table1.md").read_text()
    assert "**VAPOR [zangeneh2023]** (its own fixes, average measurement error: sunny " in md
    assert "VAPOR (row 1)" in (out / "report.md").read_text()
    state = json.loads((out / "state.json").read_text())
    assert {"vapor_render", "vapor_train", "vapor_predict"} <= set(state["done"])
    ds = Dataset.open(out / "dataset")
    stride = summary["config"]["vapor_config"]["ref_stride"]
    with np.load(out / "vapor" / "predictions.npz") as z:
        for q in ds.queries("eval"):
            fix, params = z[f"{q.name}/fix_xy"], z[f"{q.name}/params"]
            assert fix.shape == (len(q), 2) and params.shape == (len(q), 3, 4)
            assert not np.allclose(fix, q.fix_xy)  # its own fixes, not the retrieval's
            np.testing.assert_allclose(params[..., 0].sum(axis=1), 1.0, atol=1e-9)
            assert np.all(params[..., 1:3] >= 1.0 - 1e-9)  # the 1 m floor
            e = np.linalg.norm(q.gt_xy - fix, axis=1).mean()
            assert e == pytest.approx(vap["fix_error"][q.condition]["mean"])
    for name in ds.references():  # the training images: every stride-th reference frame only
        with np.load(out / "vapor" / "renders" / f"{name}.npz") as z:
            assert z["images"].shape[1:] == (40, 64, 3) and z["images"].dtype == np.uint8
            np.testing.assert_array_equal(z["frames"], np.arange(0, len(ds.load(name)), stride))
    names = sorted(p.stem for p in (out / "vapor" / "renders").glob("*.npz"))
    assert names == sorted([*ds.references(), *(q.name for q in ds.queries("eval"))])


def test_vapor_renders_do_not_depend_on_the_number_of_processes(
    quick_run: tuple[Path, dict], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The render step in 1 and in 2 worker processes, in chunks that cut the traversals, writes
    the quick run's files again; a frame equals kse.sim.render_traversals' image of it (the
    independent path, PNG lossless); a drive the World does not build is refused by name."""
    import cv2

    from kse.experiment import vapor as ev
    from kse.experiment.config import ExperimentConfig
    from kse.experiment.steps import State
    from kse.io.dataset import Dataset
    from kse.sim.render import render_traversals

    out, summary = quick_run
    ds = Dataset.open(out / "dataset")
    cfg = ExperimentConfig(**summary["config"])
    trs = [ds.load(ds.references()[0]), next(iter(ds.queries("eval")))]
    monkeypatch.setattr(ev, "RENDER_CHUNK", 37)
    got = {}
    for jobs in (1, 2):
        d = tmp_path / f"j{jobs}"
        d.mkdir()
        model = ev.VaporModel(cfg, d, State(d, cfg), progress=False)
        model.jobs = jobs
        got[jobs] = model._renders(ds, trs)
    for tr in trs:
        with np.load(out / "vapor" / "renders" / f"{tr.name}.npz") as z:
            np.testing.assert_array_equal(got[1][tr.name], z["images"])
            np.testing.assert_array_equal(got[2][tr.name], z["images"])
            frames = z["frames"]
    world = ev.simulated_world(ds)
    q = trs[1]
    pick = np.array([0, len(frames) // 2, len(frames) - 1])
    render_traversals(world, tmp_path / "ref", names=[q.name], frames={q.name: pick},
                      image_size=(64, 40), progress=False)  # fmt: skip
    for i in pick:
        img = cv2.imread(str(tmp_path / "ref" / "images" / q.name / f"{i:06d}.png"))
        np.testing.assert_array_equal(got[2][q.name][i], img)
    moved = ds.load(q.name)
    moved.gt_xy = moved.gt_xy + 3.0
    d = tmp_path / "moved"
    d.mkdir()
    model = ev.VaporModel(cfg, d, State(d, cfg), progress=False)
    model.jobs = 1
    with pytest.raises(ValueError, match=f"{q.name}: the dataset's drive is not the one"):
        model._renders(ds, [moved])
    assert not (d / "vapor" / "renders" / f"{q.name}.npz").exists()


def test_localize_reads_the_experiments_error_correlation_file(
    quick_run: tuple[Path, dict], tmp_path: Path
) -> None:
    """The file beside each model holds the per-regime sizes too; `kse localize` / `kse track`
    read its share, tau and bound from it (the regime keys are the experiment's own)."""
    import argparse

    import kse
    from kse.cli.track import apply_error_args, error_settings

    out, summary = quick_run
    model = out / "models" / "k3" / "kse_net.pt"
    c = summary["error_correlation"]["k3"]
    cfg = kse.TrackConfig()
    args = argparse.Namespace(error_correlation=None, error_share=None, error_tau=None)
    note = apply_error_args(cfg, args, str(model))
    assert cfg.error_share == pytest.approx(c["share"])
    assert cfg.error_tau == pytest.approx(c["tau"] if c["tau"] is not None else float("inf"))
    assert cfg.error_max_sigma == pytest.approx(c["max_sigma"])
    assert "error_correlation.json" in note
    # kse localize (it has each fix's regime): the error model the val drives chose, read from
    # the file beside the model (the per-regime sizes, no share) or given by --error-correlation
    cfg = kse.TrackConfig()
    note, regime = error_settings(cfg, args, str(model), per_regime=True)
    assert (regime is not None) == (c["error_model"] == "regime")
    for choice in ("regime", "correlated"):
        f = tmp_path / f"{choice}.json"
        f.write_text(json.dumps({**c, "error_model": choice}))
        a = argparse.Namespace(error_correlation=str(f), error_share=None, error_tau=None)
        cfg = kse.TrackConfig()
        note, regime = error_settings(cfg, a, str(model), per_regime=True)
        assert cfg.error_tau == pytest.approx(c["tau"] if c["tau"] is not None else float("inf"))
        if choice == "regime":
            assert regime == pytest.approx(c["regime_sigma"]) and cfg.error_share == 0.0
            assert "per regime" in note
        else:
            assert regime is None and c["share"] > 0
            assert cfg.error_share == pytest.approx(c["share"])
            assert "the val drives' choice" in note
    f.write_text(json.dumps({**c, "error_model": "share"}))
    with pytest.raises(ValueError, match=r"error_model: must be 'regime' or 'correlated'"):
        error_settings(kse.TrackConfig(), a, str(model), per_regime=True)
    # an explicit --error-share wins over the file's per-regime sizes
    args.error_share = 0.3
    note, regime = error_settings(kse.TrackConfig(), args, str(model), per_regime=True)
    assert regime is None and "from the options" in note


def test_the_error_model_choice_is_the_val_drives_loss(quick_run: tuple[Path, dict]) -> None:
    """share_loss recomputed from the saved val predictions: the K=3 GSF with the mixture chi2
    gate at 1 % and the share model, on every val drive, its exact credibility's mean squared
    distance from 68.3 / 95.4 / 99.7 (track_metrics; the same formula written out here)."""
    import kse
    from kse.eval.metrics import track_metrics
    from kse.io.dataset import Dataset

    out, summary = quick_run
    c = summary["error_correlation"]["k3"]
    tc = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    tc.error_share = c["share"]
    tc.error_tau = float("inf") if c["tau"] is None else c["tau"]
    tc.error_max_sigma = c["max_sigma"]
    ds = Dataset.open(out / "dataset")
    d2 = []
    with np.load(out / "predictions.npz") as z:
        for tr in ds.queries("val"):
            mix = z[f"{tr.name}/k3"].astype(np.float64)
            res = kse.run_track(tr.t, tr.fix_xy, mix, tc, ground_truth=tr.gt_xy)
            exact = np.asarray(track_metrics(res)["credibility_exact"])
            d2 += list((exact - np.array([68.3, 95.4, 99.7])) ** 2)
    assert len(d2) == 3 * len(list(ds.queries("val"))) >= 9
    assert c["share_loss"] == pytest.approx(float(np.mean(d2)), rel=1e-9)


def test_kse_net_is_recalibrated_on_the_held_out_drives_only(
    quick_run: tuple[Path, dict], tmp_path: Path
) -> None:
    """Each KSE-Net export carries a recalibration fitted on every fix of the val drives (none
    of the evaluation drives'), load_model applies it, and the best validation epoch is the one
    exported."""
    from kse.dkpm import dkpm_for_traversal
    from kse.io.dataset import Dataset
    from kse.net.predictor import export_checkpoint, load_model
    from kse.net.recalibration import Recalibration

    out, _ = quick_run
    tmp = tmp_path
    state = json.loads((out / "state.json").read_text())
    ds = Dataset.open(out / "dataset")
    n_val = sum(int(np.all(np.isfinite(tr.error_car()), axis=1).sum()) for tr in ds.queries("val"))
    assert n_val >= 100
    with np.load(out / "predictions.npz") as z:
        for k in (1, 3):
            info = state["done"][f"train_k{k}"]
            rc = Recalibration.from_dict(info["recalibration"])
            # regimes by reference: one per reference traversal (each with its val fixes), then
            # "*", fitted on all of them
            assert rc.by == "reference" and rc.references == [*sorted(ds.references()), "*"]
            assert sum(rc.n_fit[:-1]) == n_val and rc.n_fit[-1] == n_val
            pred = load_model(out / "models" / f"k{k}" / "kse_net.pt")
            assert pred.recalibration == rc
            key = f"eval_sunny/k{k}"
            assert not np.allclose(z[key], z[key + "/raw"])
            # the raw predictions are those of the best validation epoch's weights
            best = load_model(export_checkpoint(out / "models" / f"k{k}" / "best.pt", tmp / "b.pt"))
            sizes = [ds.load(name).frame_sizes() for name in ds.references()]
            tr = ds.load("eval_sunny")
            rows, mask, _ = dkpm_for_traversal(tr, pred.len, sizes)
            # the experiment predicted under kse.net.repro's settings (MKL's COMPATIBLE branch, one
            # thread); this process may run another MKL branch or thread count: float32 rounding,
            # ~1e-6 relative
            np.testing.assert_allclose(best.predict(rows, mask), z[key + "/raw"], rtol=1e-5)
            refs = tr.fix_references(ds.references())
            np.testing.assert_allclose(pred.predict(rows, mask, references=refs), z[key], rtol=1e-5)


def test_resume_skips_finished_steps_and_reproduces(quick_run: tuple[Path, dict]) -> None:
    out, summary = quick_run
    ckpt = out / "models" / "k3" / "kse_net.pt"
    mtime = ckpt.stat().st_mtime_ns
    vmodel = out / "vapor" / "model.pt"
    vtime = vmodel.stat().st_mtime_ns
    state = json.loads((out / "state.json").read_text())
    del state["done"]["table1"]  # as if the run had been interrupted during Table I
    (out / "state.json").write_text(json.dumps(state))
    again = run_experiment(ExperimentConfig.load(profile="quick"), out, progress=False)
    assert ckpt.stat().st_mtime_ns == mtime  # the models were not trained again
    assert vmodel.stat().st_mtime_ns == vtime  # nor VAPOR
    assert again["table1"] == summary["table1"]  # deterministic filters: same Table I
    # interrupted inside Table I: the rows in table1.partial.json are taken, not run again
    # (marked here so that a rerun would show), the rest are run; the partial file goes
    state = json.loads((out / "state.json").read_text())
    del state["done"]["table1"]
    (out / "state.json").write_text(json.dumps(state))
    first = json.loads(json.dumps(summary["table1"][:5]))
    for r in first:
        r["row"] += 100  # numbers are the layout's, not the file's
        for res in r["results"].values():
            res["d_err"] = 999.0
    (out / "table1.partial.json").write_text(json.dumps(first))
    third = run_experiment(ExperimentConfig.load(profile="quick"), out, progress=False)
    assert [r["row"] for r in third["table1"]] == [r["row"] for r in summary["table1"]]
    assert all(v["d_err"] == 999.0 for r in third["table1"][:5] for v in r["results"].values())
    assert third["table1"][5:] == summary["table1"][5:]
    assert not (out / "table1.partial.json").exists()
    state = json.loads((out / "state.json").read_text())
    del state["done"]["table1"]
    (out / "state.json").write_text(json.dumps(state))
    assert (
        run_experiment(ExperimentConfig.load(profile="quick"), out, progress=False)["table1"]
        == summary["table1"]
    )


def test_other_config_in_same_folder_is_refused(quick_run: tuple[Path, dict]) -> None:
    out, _ = quick_run
    cfg = ExperimentConfig.load(profile="quick", overrides={"train.epochs": 4})
    with pytest.raises(ValueError, match=r"state\.json: setting 'train.epochs' differs: stored "
                       r"\d+, now 4; use a fresh --out folder"):  # fmt: skip
        run_experiment(cfg, out, progress=False)


def test_state_ignores_settings_that_change_no_result(tmp_path: Path) -> None:
    from kse.experiment.steps import State

    cfg = ExperimentConfig.load(profile="quick")
    State(tmp_path, cfg).mark("dataset", 1.0)
    renamed = ExperimentConfig.load(
        profile="quick",
        overrides={"name": "x", "plot_every": 3, "device": "auto", "train.packed": True,
                   "threads": 1},
    )  # fmt: skip
    # "auto": valid with or without CUDA; the device, the packed training path and the thread
    # count change results within float tolerance
    assert State(tmp_path, renamed).done("dataset")  # resumed, finished step kept
    other = ExperimentConfig.load(profile="quick", overrides={"seed": 7, "levels": [0.0]})
    with pytest.raises(ValueError, match=r"setting 'levels' differs: stored \[.*\], now \[0.0\]; "
                       r"setting 'seed' differs: stored 0, now 7"):  # fmt: skip
        State(tmp_path, other)


def test_demo_and_paper_profiles_train_packed() -> None:
    """The demo and paper profiles train through the packed path; the quick one (make test's run)
    keeps the padded path end to end; the default is the padded path."""
    assert ExperimentConfig.load(profile="paper").train.packed
    assert ExperimentConfig.load(profile="demo").train.packed
    assert not ExperimentConfig.load(profile="quick").train.packed
    assert not ExperimentConfig().train.packed
    with pytest.raises(ValueError, match="threads must be >= 0"):
        ExperimentConfig.load(profile="quick", overrides={"threads": -1})


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match="unknown experiment keys"):
        ExperimentConfig.load(profile="quick", overrides={"epoch": 3})
    with pytest.raises(ValueError, match="profile"):
        ExperimentConfig.load(profile="huge")
    with pytest.raises(ValueError, match="levels"):
        ExperimentConfig.load(profile="quick", overrides={"levels": [0.0, 1.5]})


def test_coverage_spread_resimulates_the_world_with_more_drives(
    quick_run: tuple[Path, dict], tmp_path: Path
) -> None:
    """scripts/coverage_spread.py: the run's world again (its seed and settings: the first val
    drives are planned as the run's), with 2 val drives per condition; the per-condition
    statistics are those of the listed drives."""
    from kse.io.dataset import Dataset

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    from coverage_spread import spread

    out, _ = quick_run
    res = spread(out, 2, tmp_path)
    names = [r["name"] for r in res["drives"]]
    assert names == [
        "val_sunny", "val_night", "val_snowy", "val_sunny_2", "val_night_2", "val_snowy_2",
        "eval_sunny", "eval_night", "eval_snowy",
    ]  # fmt: skip
    old, new = Dataset.open(out / "dataset"), Dataset.open(tmp_path / "dataset")
    for name in ("val_sunny", "eval_night"):
        np.testing.assert_array_equal(old.load(name).gt_xy, new.load(name).gt_xy)
    for c, stat in res["conditions"].items():
        v = np.array([r["coverage"] for r in res["drives"] if r["condition"] == c][:2])
        np.testing.assert_allclose(stat["mean"], v.mean(axis=0), atol=0.051)
        np.testing.assert_allclose(stat["sd"], v.std(axis=0, ddof=1), atol=0.051)
        assert stat["min"] == v.min(axis=0).tolist() and stat["max"] == v.max(axis=0).tolist()
    for r in res["drives"]:
        assert 0 <= r["coverage"][0] <= r["coverage"][1] <= r["coverage"][2] <= 100
    with pytest.raises(ValueError, match="drives: must be >= 2"):
        spread(out, 1, tmp_path)


def test_track_spread_runs_the_recommended_row_on_fresh_drives(
    quick_run: tuple[Path, dict], tmp_path: Path
) -> None:
    """scripts/track_spread.py: on the run's evaluation drives its cells are Table I's
    recommended row (the same filter, mixtures and error sizes); the fresh drives are planned
    after the run's own val drives and are none of the run's; the pooled cells are the
    step-weighted means of the drives'."""
    from kse.io.dataset import Dataset

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    from track_spread import track_spread

    out, summary = quick_run
    res = track_spread(out, 1, tmp_path)
    rec = summary["table1"][summary["recommended_row"] - 1]
    evals = [d for d in res["drives"] if d["split"] == "eval"]
    assert [d["condition"] for d in evals] == ["sunny", "night", "snowy"]
    for d in evals:
        want = rec["results"][d["condition"]]
        assert d["credibility_exact"] == want["credibility_exact"], d["name"]
        assert d["d_err"] == pytest.approx(want["d_err"], abs=5e-4)
    own = {tr.name for tr in Dataset.open(out / "dataset").queries()}
    fresh = [d["name"] for d in res["drives"] if d["split"] == "fresh"]
    assert len(fresh) == 3 and not set(fresh) & own
    assert all(n.startswith("val_") for n in fresh)
    for c, stat in res["conditions"].items():
        mine = [d for d in res["drives"] if d["condition"] == c]
        steps = np.array([d["steps"] for d in mine], float)
        cells = np.array([d["credibility_exact"] for d in mine])
        assert stat["drives"] == 2
        np.testing.assert_allclose(stat["pooled"], steps @ cells / steps.sum(), atol=0.11)
    with pytest.raises(ValueError, match="drives: must be >= 1"):
        track_spread(out, 0, tmp_path)


def test_regime_scale_walk_finds_the_grid_minimum() -> None:
    """_walk_scale on losses with a known minimum: the grid point nearest it (log scale), a
    minimum beyond the grid stops at its end, few evaluations; the result is the lowest seen."""
    import math

    from kse.experiment.regime import REGIME_SCALE_RATIO, REGIME_SCALE_STEPS, _walk_scale

    for target, want in ((0.7, -2), (1.0, 0), (1.5, 2), (100.0, REGIME_SCALE_STEPS),
                         (0.01, -REGIME_SCALE_STEPS)):  # fmt: skip
        calls: list[float] = []

        def loss(s: float, target: float = target, calls: list[float] = calls) -> float:
            calls.append(s)
            return (math.log(s) - math.log(target)) ** 2

        k, fit = _walk_scale(loss)
        assert k == want, (target, k)
        assert len(calls) == len(set(calls)) <= REGIME_SCALE_STEPS + 3
        assert [f["scale"] for f in fit] == sorted(f["scale"] for f in fit)
        assert min(fit, key=lambda f: f["loss"])["scale"] == REGIME_SCALE_RATIO**k


def test_vertex_is_the_parabolas_minimum() -> None:
    """_vertex on a parabola a (x - m)^2 + b sampled at -1, 0, 1: m itself where 0 is the
    lowest sample (|m| <= 1/2), 0 where it is not or the samples are not convex."""
    from kse.experiment.regime import _vertex

    for a, m, b in ((1.0, 0.3, 2.0), (5.0, -0.45, 0.0), (0.2, 0.0, 7.0), (3.0, 0.5, 1.0)):
        q = [a * (x - m) ** 2 + b for x in (-1.0, 0.0, 1.0)]
        assert _vertex(*q) == pytest.approx(m, abs=1e-12)
    assert _vertex(1.0, 2.0, 3.0) == 0.0  # the middle is not the lowest: no bracket
    assert _vertex(1.0, 1.0, 1.0) == 0.0  # flat


def test_refine_per_regime_finds_each_regimes_minimum() -> None:
    """_refine_per_regime on a separable quadratic in the exponents with a known minimum per
    regime: the grid walk lands on the nearest grid point of each, the vertex on the minimum
    itself (exact for a parabola); a regime without val fixes keeps k0; the evaluations are
    unique, in order, and the result is the lowest of them."""
    from kse.experiment.regime import REGIME_SCALE_RATIO, _refine_per_regime

    target = np.array([1.3, -0.4, 2.0, 0.0])
    active = np.array([True, True, True, False])
    calls: list[tuple[float, ...]] = []

    def loss(x: np.ndarray) -> float:
        calls.append(tuple(x))
        return float(np.sum(((x - target) * [1.0, 2.0, 0.5, 1.0]) ** 2))

    x, fit = _refine_per_regime(loss, 1, active)
    np.testing.assert_allclose(x[:3], target[:3], atol=1e-9)
    assert x[3] == 1.0  # inactive: k0
    assert len(calls) == len(set(calls)) == len(fit)
    best = min(fit, key=lambda e: e["loss"])
    np.testing.assert_allclose(best["scales"], REGIME_SCALE_RATIO**x, rtol=1e-12)
    again, fit2 = _refine_per_regime(loss, 1, active)
    assert np.array_equal(again, x) and fit2 == fit  # deterministic


def test_table_layout_is_the_papers() -> None:
    """Table I's rows for K = 2 and levels 0 / 1 %, written out by hand from the paper's layout
    (§IV-C) and the correlated-error rows (docs/experiment.md)."""
    cfg = ExperimentConfig(components=[2], levels=[0.0, 0.01])
    b, k = "baseline [chen2023]", "KSE-Net K=2"
    cb, ck = f"{b}, correlated fix errors", f"{k}, correlated fix errors"
    kr = f"{k}, correlated fix errors per regime"
    k1 = f"{k}, one Gaussian, mixture update"
    k1r = f"{k1}, correlated fix errors per regime"
    want = [
        ("VAPOR [zangeneh2023]", "vapor", "VAPOR GSF", "gsf", "none", 0.0),
        (b, "nkpm", "baseline SPF", "spf", "none", 0.0),
        (b, "nkpm", "baseline SPF", "spf", "chi2", 0.01),
        (k, "k2", "SPF", "spf", "none", 0.0),
        (k, "k2", "GSF", "gsf", "none", 0.0),
        (k, "k2", "SPF", "spf", "chi2", 0.01),
        (k, "k2", "SPF w/ GM gating", "spf", "gm", 0.01),
        (k, "k2", "GSF", "gsf", "gm", 0.01),
        (cb, "nkpm", "SPF + corr.", "spf", "none", 0.0),
        (cb, "nkpm", "SPF + corr.", "spf", "chi2", 0.01),
        (ck, "k2", "SPF + corr.", "spf", "none", 0.0),
        (ck, "k2", "SPF + corr.", "spf", "chi2", 0.01),
        (ck, "k2", "GSF + corr.", "gsf", "none", 0.0),
        (ck, "k2", "GSF + corr.", "gsf", "mixture_chi2", 0.01),
        (kr, "k2", "SPF + regime corr.", "spf", "none", 0.0),
        (kr, "k2", "SPF + regime corr.", "spf", "chi2", 0.01),
        (kr, "k2", "GSF + regime corr.", "gsf", "none", 0.0),
        (kr, "k2", "GSF + regime corr.", "gsf", "mixture_chi2", 0.01),
        (k1, "k2", "SPF, mixture update", "gsf", "none", 0.0),
        (k1, "k2", "SPF, mixture update", "gsf", "mixture_chi2", 0.01),
        (k1r, "k2", "SPF, mixture update + regime corr.", "gsf", "none", 0.0),
        (k1r, "k2", "SPF, mixture update + regime corr.", "gsf", "mixture_chi2", 0.01),
    ]
    rows = table_rows(cfg)
    got = [
        (r["group"], r["mixture"], r["label"], r["filter"], r["gating"], r["level"]) for r in rows
    ]
    assert got == want
    assert [r.get("error_model") for r in rows] == (
        [None] * 8 + ["correlated"] * 6 + ["regime"] * 4 + [None] * 2 + ["regime"] * 2
    )
    # the one-Gaussian rows cap the GSF's bank at one component; no other row sets it
    assert [r.get("max_components") for r in rows] == [None] * 18 + [1] * 4
    # for K = 1 they would be the SPF rows themselves: not laid out
    assert not any(
        "mixture update" in r["label"] for r in table_rows(ExperimentConfig(components=[1]))
    )
    # vapor off (or a dataset kse.sim did not write): the same rows without row 1
    assert table_rows(ExperimentConfig(components=[2], levels=[0.0, 0.01], vapor=False)) == (
        table_rows(cfg, vapor=False)
    )
    assert [r["label"] for r in table_rows(cfg, vapor=False)] == [w[2] for w in want[1:]]


def test_uncertainty_models_follow_the_protocol(tmp_path: Path) -> None:
    """The constant covariance and the n_kpm baseline fitted on synthetic rows give the
    mixtures their definitions say (an oracle independent of kse.eval.measurement's fit code)."""
    from types import SimpleNamespace

    from kse.experiment import (
        ConstantCovariance,
        FitData,
        KseNetModel,
        NkpmBaseline,
        UncertaintyModel,
    )

    rng = np.random.default_rng(7)
    n = 400
    err = rng.normal(0.0, 1.0, (n, 2)) * [2.0, 0.5]
    n_kpm = np.where(np.arange(n) < n // 2, 10, 200)
    err[n // 2 :] *= 0.1  # many matches: small errors

    class Trav:  # what the models read of a kse.io.dataset.Traversal
        condition, name = "sunny", "train_sunny"

        def __len__(self) -> int:
            return n

    q = SimpleNamespace(tr=Trav(), err=err, n_kpm=n_kpm)
    data = FitData([(q, np.arange(n))], [], None, SimpleNamespace(err=err.astype(np.float32)))
    const, nk = ConstantCovariance(), NkpmBaseline(bins=2)
    assert isinstance(const, UncertaintyModel) and isinstance(nk, UncertaintyModel)
    const.fit(data)
    nk.fit(data)
    pc = const.params(q)
    assert pc.shape == (n, 1, 4) and np.all(pc == pc[0])
    # 68.3 % of the validation errors inside the constant covariance's 68.3 % ellipse
    w, sx, sy, rho = pc[0, 0]
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    d2 = np.einsum("ni,ij,nj->n", err, np.linalg.inv(cov), err)
    assert w == 1.0 and abs(np.mean(d2 <= -2 * np.log(1 - 0.683)) - 0.683) < 0.01
    pn = nk.params(q)
    # per bin: the ML isotropic sigma, sqrt(mean |e|^2 / 2)
    for sel in (n_kpm == 10, n_kpm == 200):
        sigma = np.sqrt(np.mean(np.sum(err[sel] ** 2, axis=1)) / 2)
        np.testing.assert_allclose(pn[sel, 0, 1:3], sigma, rtol=1e-12)
        np.testing.assert_array_equal(pn[sel, 0, 3], 0.0)
    from kse.experiment.steps import State

    cfg = ExperimentConfig()
    net = KseNetModel(3, cfg, tmp_path, State(tmp_path, cfg), progress=False)
    assert isinstance(net, UncertaintyModel) and net.key == "k3"
    net.predictions = {"train_sunny/k3": np.ones((n, 3, 4), np.float32)}
    assert net.params(q).dtype == np.float64 and net.params(q).shape == (n, 3, 4)
