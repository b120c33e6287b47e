# SPDX-License-Identifier: Apache-2.0
"""The experiment's figures and report: Fig. 3 (measurement-level calibration), the filter
consistency and trajectory plots, and report.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from kse import _core
from kse.eval import measurement as ev
from kse.experiment.config import ExperimentConfig
from kse.experiment.steps import Query, State
from kse.experiment.table import (
    RECOMMENDED_LABELS,
    recommended_row,
    recommended_spec,
    row_error_sigma,
    track_config,
    write_csv,
)
from kse.io.atomic import write_text_atomic
from kse.io.dataset import Dataset

__all__ = ["confidence_section", "plot_fig3"]


def confidence_section(
    eval_q: list[Query], fit_q: list[Query], mixtures: Any, cfg: ExperimentConfig, out: Path
) -> dict[str, Any]:
    """Beside Table I: is this fix right? AUC-PR, R@100P and ECE of KSE-Net's mass within tau
    and -trace (per K, the largest first) and the baselines per evaluation drive
    (kse.eval.confidence, docs/confidence.md); SUE's slope and the primary KSE-Net score
    (choose_primary) fitted on ``fit_q`` (the val drives), never on ``eval_q``. Writes
    confidence.json, confidence.md, pr_<condition>.png; returns the summary."""
    from kse.eval.confidence import (
        ConfidenceInputs,
        evaluate_confidence,
        format_confidence_table,
        plot_pr_curves,
    )
    from kse.io.atomic import write_json_atomic

    ks = sorted(cfg.components, reverse=True)

    def inputs(q: Query) -> ConfidenceInputs:
        return ConfidenceInputs.from_traversal(
            q.tr, {f"KSE-Net K={k}": mixtures(q, f"k{k}") for k in ks}
        )

    res = evaluate_confidence([inputs(q) for q in eval_q], [inputs(q) for q in fit_q])
    md = format_confidence_table(res)
    figures = plot_pr_curves(res, out)
    write_json_atomic(out / "confidence.json", {**res.to_json(), "figures": figures})
    write_text_atomic(out / "confidence.md", md)
    return {"table": "confidence.md", "json": "confidence.json", "figures": figures,
            "goal": res.goal, "markdown": md}  # fmt: skip


def plot_fig3(
    eval_q: list[Query],
    mixtures: Any,
    cov_const: np.ndarray,
    cfg: ExperimentConfig,
    out: Path,
    raw: Any = None,
    vapor: Any = None,
) -> list[dict[str, Any]]:
    """Fig. 3: one row of calibration histograms per uncertainty model (the constant
    covariance, the n_kpm baseline, and the largest KSE-Net mixture three ways, plus its exact
    level before the recalibration when ``raw(q)`` gives that output, and the exact level of
    VAPOR's mixture for its own fixes' errors when ``vapor`` (kse.experiment.vapor.VaporModel)
    is given); writes fig3_calibration.png and fig3_coverage.csv and returns the coverage rows."""
    kfig = max(cfg.components)
    panels: list[ev.CalibrationPanel] = []
    for q in eval_q:
        ok = np.all(np.isfinite(q.err), axis=1)
        e = q.err[ok]
        panels.append(
            ev.CalibrationPanel("constant covariance", q.tr.condition, ev.d2_gaussian(e, cov_const))
        )
        panels.append(
            ev.CalibrationPanel(
                "n_kpm baseline",
                q.tr.condition,
                _core.mahalanobis2_batch(mixtures(q, "nkpm")[ok], e),
            )
        )
        gm = mixtures(q, f"k{kfig}")[ok]
        panels.append(
            ev.CalibrationPanel(
                f"GM condensed (K={kfig})", q.tr.condition, _core.mahalanobis2_batch(gm, e)
            )
        )
        panels.append(
            ev.CalibrationPanel(
                f"GM marginalised (K={kfig})", q.tr.condition, ev.d2_marginalised(e, gm)
            )
        )
        panels.append(
            ev.CalibrationPanel(f"GM 2-D HPD level (K={kfig})", q.tr.condition, ev.d2_hpd(e, gm))
        )
        gm_raw = raw(q)[ok] if raw is not None else gm
        if not np.array_equal(gm_raw, gm):
            panels.append(
                ev.CalibrationPanel(
                    f"GM 2-D HPD level (K={kfig}, not recalibrated)",
                    q.tr.condition,
                    ev.d2_hpd(e, gm_raw),
                )
            )
        if vapor is not None:
            ev_v, gm_v = vapor.errors(q), vapor.params(q)
            ok_v = np.all(np.isfinite(ev_v), axis=1)
            k_v = gm_v.shape[1]
            panels.append(
                ev.CalibrationPanel(
                    f"VAPOR 2-D HPD level (K={k_v})",
                    q.tr.condition,
                    ev.d2_hpd(ev_v[ok_v], gm_v[ok_v]),
                )
            )
    ev.plot_calibration(panels, out / "fig3_calibration.png")
    calib_rows = [
        {
            "model": p.model,
            "condition": p.condition,
            **{
                f"cov_{lv}": round(float(c) * 100, 1)
                for lv, c in zip(("68.3", "95.4", "99.7"), p.coverage, strict=True)
            },
        }
        for p in panels
    ]
    write_text_atomic(out / "fig3_coverage.csv", write_csv(calib_rows))
    return calib_rows


def plot_consistency_panels(
    table: list[dict[str, Any]],
    eval_q: list[Query],
    mixtures: Any,
    corr: dict[str, Any],
    cfg: ExperimentConfig,
    out: Path,
    sigmas: Any = None,
) -> list[str]:
    """Per condition: error over time against the filter's 68.3 / 95.4 / 99.7 % radius and the
    windowed NEES with its band, for the baseline (its first row), the paper's K=max row with the
    lowest mean d_err, and the recommended row."""
    import kse
    from kse.track.consistency import ConsistencyPanel, plot_consistency

    kmax = max(cfg.components)
    paper = [r for r in table if r["mixture"] == f"k{kmax}" and "error_model" not in r]
    best = min(paper, key=lambda r: np.mean([v["d_err"] for v in r["results"].values()]))
    picks = [next(r for r in table if r["mixture"] == "nkpm"), best]
    rec = recommended_row(table, corr)
    if rec is not None:
        picks.append(table[rec - 1])
    files = []
    for q in eval_q:
        assert q.tr.fix_xy is not None and q.tr.gt_xy is not None
        panels = []
        for r in picks:
            res = kse.run_track(
                q.tr.t,
                q.tr.fix_xy,
                mixtures(q, r["mixture"]),
                track_config(r, cfg, corr),
                ground_truth=q.tr.gt_xy,
                error_sigma=row_error_sigma(r, q, sigmas),
            )
            on = np.asarray(res.initialized)
            gate = "" if r["level"] == 0 else f", {r['gating']} {r['level'] * 100:g}%"
            panels.append(
                ConsistencyPanel(
                    label=f"row {r['row']}: {r['group']} {r['label']}{gate}",
                    condition=q.tr.condition,
                    t=q.tr.t[on],
                    covs=np.asarray(res.covs)[on, :2, :2],
                    error_xy=(q.tr.gt_xy - np.asarray(res.states)[:, :2])[on],
                    nees=np.asarray(res.nees)[on],  # the track's own (kse.evaluate_track)
                    rejected=np.asarray(res.rejected)[on],
                    restarts=np.asarray(res.restarted)[on],
                )
            )
        name = f"consistency_{q.tr.condition}.png"
        plot_consistency(panels, out / name, title=f"{q.tr.condition}: filter consistency")
        files.append(name)
    return files


def plot_trajectories(
    eval_q: list[Query],
    mixtures: Any,
    method: str,
    cfg: ExperimentConfig,
    out: Path,
    corr: dict[str, Any],
    sigmas: Any = None,
) -> list[str]:
    import kse
    from kse.io.plotting import plot_track

    spec = recommended_spec(int(method[1:]), corr)
    label = RECOMMENDED_LABELS[spec["error_model"]]
    files = []
    for q in eval_q:
        assert q.tr.fix_xy is not None
        res = kse.run_track(
            q.tr.t,
            q.tr.fix_xy,
            mixtures(q, method),
            track_config(spec, cfg, corr),
            ground_truth=q.tr.gt_xy,
            error_sigma=row_error_sigma(spec, q, sigmas),
        )
        name = f"trajectory_{q.tr.condition}.png"
        plot_track(
            out / name,
            q.tr.t,
            np.asarray(res.states),
            np.asarray(res.covs),
            gt=q.tr.gt_xy,
            fixes=q.tr.fix_xy,
            rejected=np.asarray(res.rejected),
            every=cfg.plot_every,
            title=f"{q.tr.condition}: recommended {label} with KSE-Net "
            f"{method.upper()} (d_err {res.d_err:.2f} m)",
        )
        files.append(name)
    return files


def _vapor_md(vapor: dict[str, Any] | None) -> str:
    """The report's VAPOR section: its fixes' error per condition and its Table I rows."""
    if not vapor:
        return "- (not run: `vapor` is off, or the dataset is not simulated)\n"
    return "".join(
        f"- {c}: its fixes' error mean {v['mean']:.1f} m, median {v['median']:.1f} m\n"
        for c, v in vapor["fix_error"].items()
    ) + (
        f"\nTable I row {', '.join(str(r) for r in vapor['rows'])}; Fig. 3's last row. "
        "Trained on the reference drives' low-resolution renders only (docs/experiment.md, "
        '"VAPOR").\n'
    )


def _coverage_md(calib: list[dict[str, Any]]) -> str:
    """Fig. 3's observed coverage per model and condition, a Markdown table."""
    return "| model | condition | 68.3 % | 95.4 % | 99.7 % |\n|---|---|---|---|---|\n" + "".join(
        f"| {r['model']} | {r['condition']} | {r['cov_68.3']} | {r['cov_95.4']} | "
        f"{r['cov_99.7']} |\n"
        for r in calib
    )


def _confidence_md(confidence: dict[str, Any] | None) -> str:
    """The report's confidence-score section: confidence_section's table and figures."""
    if not confidence:
        return "(not run)\n"
    figs = "".join(f"![{f}]({f})" + chr(10) for f in confidence["figures"])
    return (
        'Does the score tell a right fix ("within tau") from a wrong one? AUC-PR (average '
        "precision), recall at 100 % precision and ECE per evaluation drive "
        "(docs/confidence.md):\n\n" + confidence["markdown"] + "\n" + figs
    )


def write_report(
    cfg: ExperimentConfig,
    table_md: str,
    calib: list[dict[str, Any]],
    traj: list[str],
    consistency: list[str],
    state: State,
    ds: Dataset,
    recall: dict[str, Any] | None = None,
    vapor: dict[str, Any] | None = None,
    confidence: dict[str, Any] | None = None,
) -> str:
    """report.md: Table I (table_md), the confidence scores, Fig. 3 with its coverage table
    (calib), VAPOR's fixes, Recall@N, the trajectory and consistency figures, the config."""
    from kse.frontend.recall import format_recall

    vap = _vapor_md(vapor)
    rec = "".join(f"- {cond}: {format_recall(r)}\n" for cond, r in (recall or {}).items())
    rec = rec or "- (the dataset keeps no retrieval candidates)\n"
    cal = _coverage_md(calib)
    cfg_json = json.dumps(cfg.to_dict(), indent=2)
    timings = ", ".join(f"{k} {v:.0f} s" for k, v in state.d["timings"].items())
    conf = _confidence_md(confidence)
    return f"""# kse experiment `{cfg.name}` (seed {cfg.seed})

Dataset: `{ds.root}`. Step timings: {timings}.

## Table I

{table_md}
## Is this fix right? Confidence scores

{conf}
## Fig. 3: measurement-level calibration

![Fig. 3](fig3_calibration.png)

Observed coverage of the 68.3 / 95.4 / 99.7 % regions (ideal: 68.3 / 95.4 / 99.7):

{cal}
## VAPOR (row 1): the pose regressor's own fixes

{vap}
## Retrieval: Recall@N

Of the global retrieval's ranked candidates (before keypoint matching picks the fix), against
every reference's label, as VPR benchmarks report it (kse.frontend.recall):

{rec}
## Trajectories

{"".join(f"![{t}]({t})" + chr(10) for t in traj)}
## Filter consistency

{"".join(f"![{c}]({c})" + chr(10) for c in consistency)}
Raw fix errors of the dataset: ![raw fix errors](raw_fix_errors.png)

## Config

```json
{cfg_json}
```
"""
