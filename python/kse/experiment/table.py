# SPDX-License-Identifier: Apache-2.0
"""Table I: its layout as data (``TABLE_SECTIONS``), the filter runs of every row, and the
Markdown / CSV renderings.

A section names the uncertainty models it covers (the n_kpm baseline and/or KSE-Net per K), its
group title and its row templates; a template is (label, filter, gating at level 0, gating at a
level > 0), None where the row is not run at that level. ``order`` says how rows are laid out:
``"level"`` = for each level, every template that applies; ``"template"`` = for each template,
every level. The result is the paper's Table I (§IV-C) followed by the same models with the
time-correlated fix-error state (docs/filters.md). Row 1 is the VAPOR-style pose regressor
(kse.net.vapor) in the GSF, as in the paper; it is the one model with fixes of its own (``fixes``),
and it is left out with ``vapor: false`` or on a dataset that kse.sim did not write.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from kse.eval.metrics import track_metrics
from kse.experiment.config import ExperimentConfig
from kse.experiment.steps import Query
from kse.track.configure import RECOMMENDED

__all__ = [
    "RECOMMENDED",
    "RECOMMENDED_LABELS",
    "TABLE_SECTIONS",
    "RowTemplate",
    "Section",
    "format_table",
    "recommended_spec",
]


@dataclass(frozen=True)
class RowTemplate:
    label: str
    filter: str  # "spf" | "gsf"
    gating_at_zero: str | None  # gating of the row at level 0 (None: no such row)
    gating_gated: str | None  # gating of the row at a level > 0 (None: no such row)
    multi_component: bool = False  # only for mixtures of several components (the GSF of one
    # Gaussian is the SPF)
    max_components: int | None = None  # the GSF bank's cap (1: one Gaussian, the ADF rows)


@dataclass(frozen=True)
class Section:
    models: tuple[str, ...]  # "vapor", "nkpm" (the baseline) and/or "kse" (KSE-Net, every K)
    group: str  # title; {model} = the model's group name
    rows: tuple[RowTemplate, ...]
    order: str = "level"  # "level" or "template" (see the module doc)
    # "correlated": the rows carry the fix-error state, its size a share of each fix's covariance;
    # "regime": its size per recalibration regime (run_track's error_sigma)
    error_model: str | None = None


TABLE_SECTIONS: tuple[Section, ...] = (
    # the paper's row 1: the pose regressor's K = 3 mixture in the GSF, no gating
    Section(("vapor",), "{model}", (RowTemplate("VAPOR GSF", "gsf", "none", None),)),
    Section(("nkpm",), "{model}", (RowTemplate("baseline SPF", "spf", "none", "chi2"),)),
    Section(
        ("kse",),
        "{model}",
        (
            RowTemplate("SPF", "spf", "none", None),
            RowTemplate("GSF", "gsf", "none", None),
            RowTemplate("SPF", "spf", None, "chi2"),
            RowTemplate("SPF w/ GM gating", "spf", None, "gm"),
            RowTemplate("GSF", "gsf", None, "gm"),
        ),
    ),
    # Beyond the paper: the same uncertainty models with the time-correlated fix-error state,
    # SPF with chi2 gating and GSF with the mixture chi2 gate.
    Section(
        ("nkpm", "kse"),
        "{model}, correlated fix errors",
        (
            RowTemplate("SPF + corr.", "spf", "none", "chi2"),
            RowTemplate("GSF + corr.", "gsf", "none", "mixture_chi2", multi_component=True),
        ),
        order="template",
        error_model="correlated",
    ),
    # The correlated part per fix: its size per recalibration regime, fitted on the held-out
    # drives (regime._regime_error_sigma; docs/filters.md "The correlated part per fix")
    Section(
        ("kse",),
        "{model}, correlated fix errors per regime",
        (
            RowTemplate("SPF + regime corr.", "spf", "none", "chi2"),
            RowTemplate("GSF + regime corr.", "gsf", "none", "mixture_chi2", multi_component=True),
        ),
        order="template",
        error_model="regime",
    ),
    # One Gaussian whose update respects the mixture (docs/filters.md, "One Gaussian, mixture
    # update"): the sigma-point filter updated with every noise component and collapsed back to
    # one Gaussian by moment matching (the GSF with its bank capped at 1: an assumed-density
    # filter), instead of updated with the condensed noise of eq. 9; white and per regime.
    Section(
        ("kse",),
        "{model}, one Gaussian, mixture update",
        (RowTemplate("SPF, mixture update", "gsf", "none", "mixture_chi2", True, 1),),
        order="template",
    ),
    Section(
        ("kse",),
        "{model}, one Gaussian, mixture update, correlated fix errors per regime",
        (
            RowTemplate(
                "SPF, mixture update + regime corr.", "gsf", "none", "mixture_chi2", True, 1
            ),
        ),
        order="template",
        error_model="regime",
    ),
)


def _section_models(section: Section, cfg: ExperimentConfig, vapor: bool) -> list[tuple[str, str]]:
    """(group name, mixture key) of each uncertainty model the section covers."""
    out: list[tuple[str, str]] = []
    for m in section.models:
        if m == "vapor":
            if vapor:
                out.append(("VAPOR [zangeneh2023]", "vapor"))
        elif m == "nkpm":
            out.append(("baseline [chen2023]", "nkpm"))
        else:
            out += [(f"KSE-Net K={k}", f"k{k}") for k in cfg.components]
    return out


def table_rows(cfg: ExperimentConfig, vapor: bool | None = None) -> list[dict[str, Any]]:
    """Table I's layout: one spec (group, mixture, label, filter, gating, level[, error_model])
    per row, from TABLE_SECTIONS; vapor: whether the VAPOR row is run (default cfg.vapor)."""
    vapor = cfg.vapor if vapor is None else vapor
    rows: list[dict[str, Any]] = []
    for section in TABLE_SECTIONS:
        for group, mix in _section_models(section, cfg, vapor):
            cells = [(t, lv) for lv in cfg.levels for t in section.rows]
            if section.order == "template":
                cells = [(t, lv) for t in section.rows for lv in cfg.levels]
            for t, lv in cells:
                gating = t.gating_at_zero if lv == 0 else t.gating_gated
                if gating is None or (t.multi_component and mix == "nkpm"):
                    continue
                if t.max_components is not None and mix == "k1":
                    continue  # one component: the capped bank is the SPF row itself
                row = {
                    "group": section.group.format(model=group),
                    "mixture": mix,
                    "label": t.label,
                    "filter": t.filter,
                    "gating": gating,
                    "level": lv,
                }
                if section.error_model is not None:
                    row["error_model"] = section.error_model
                if t.max_components is not None:
                    row["max_components"] = t.max_components
                rows.append(row)
    return rows


def track_config(spec: dict[str, Any], cfg: ExperimentConfig, corr: Any = None) -> Any:
    import kse

    tc = kse.TrackConfig(filter=spec["filter"], gating=spec["gating"], reject_level=spec["level"])
    if spec.get("max_components") is not None:
        tc = tc.with_overrides({"gsf": {"max_components": int(spec["max_components"])}})
    if spec.get("error_model") == "correlated" and corr is not None:
        c = corr[spec["mixture"]]
        tc.error_share = c["share"]
        tc.error_tau = float("inf") if c["tau"] is None else c["tau"]
        if c.get("max_sigma"):
            tc.error_max_sigma = c["max_sigma"]
    if spec.get("error_model") == "regime" and corr is not None:
        c = corr[spec["mixture"]]
        tc.error_tau = float("inf") if c["tau"] is None else c["tau"]
    return tc.with_overrides(cfg.track, prefix="track")


def row_error_sigma(spec: dict[str, Any], q: Query, sigmas: Any) -> np.ndarray | None:
    """run_track's error_sigma for a row: the per-regime sizes of its model for q's fixes
    (``sigmas(q, mixture)``) on "regime" rows, None elsewhere."""
    if spec.get("error_model") != "regime":
        return None
    if sigmas is None:
        raise ValueError(f"row {spec.get('label')!r}: the per-regime fix-error sizes are missing")
    return np.asarray(sigmas(q, spec["mixture"]), np.float64)


def run_table(
    rows_spec: list[dict[str, Any]],
    eval_q: list[Query],
    mixtures: Any,
    corr: dict[str, Any],
    cfg: ExperimentConfig,
    progress: bool,
    fixes: Any = None,
    sigmas: Any = None,
    done: dict[tuple[Any, ...], dict[str, Any]] | None = None,
    on_row: Any = None,
) -> list[dict[str, Any]]:
    """Every row's filter run on every evaluation query; ``fixes(q, mixture)`` gives a model's
    own fixes (default: the retrieval's, q.tr.fix_xy), ``sigmas(q, mixture)`` the per-fix size
    of its correlated part on "regime" rows. ``done``: results of rows already run, by
    ``row_key`` (an interrupted table resumes; rows are renumbered by the layout);
    ``on_row(table)`` after each row."""
    from tqdm import tqdm

    import kse

    done = done or {}
    table = []
    bar = tqdm(
        total=len(rows_spec) * len(eval_q),
        desc="table I: filters",
        unit="run",
        disable=not progress,
    )
    for i, spec in enumerate(rows_spec, start=1):
        row = {"row": i, **spec, "results": {}}
        prev = done.get(row_key(spec))
        if prev is not None and set(prev) == {q.tr.condition for q in eval_q}:
            row["results"] = prev
            table.append(row)
            bar.update(len(eval_q))
            continue
        for q in eval_q:
            fix = fixes(q, spec["mixture"]) if fixes is not None else q.tr.fix_xy
            assert fix is not None
            res = kse.run_track(
                q.tr.t,
                fix,
                mixtures(q, spec["mixture"]),
                track_config(spec, cfg, corr),
                ground_truth=q.tr.gt_xy,
                error_sigma=row_error_sigma(spec, q, sigmas),
            )
            row["results"][q.tr.condition] = track_metrics(res)
            bar.update(1)
        table.append(row)
        if on_row is not None:
            on_row(table)
    bar.close()
    return table


ROW_KEY = ("group", "mixture", "label", "filter", "gating", "level", "error_model")


def row_key(spec: dict[str, Any]) -> tuple[Any, ...]:
    """What identifies a Table I row apart from its number (which the layout assigns)."""
    return tuple(spec.get(k) for k in ROW_KEY)


# The recommended configuration (docs/experiment.md, "The recommended configuration"): the
# largest KSE-Net mixture in the GSF with the time-correlated fix-error state and the mixture
# chi2 gate at 1 % (a gate whose false-rejection rate is at most its level, plus the lost-track
# restart). Its error model (the share model or the size per recalibration regime) is the one
# each run's held-out val drives choose (regime._choose_error_model, corr[key]["error_model"]);
# "regime" when the file does not say.
RECOMMENDED_LABELS = {"correlated": "GSF + corr.", "regime": "GSF + regime corr."}


def recommended_spec(kmax: int, corr: dict[str, Any] | None) -> dict[str, Any]:
    """The recommended row's spec for KSE-Net K = kmax: RECOMMENDED and the error model the
    val drives chose for it."""
    key = f"k{kmax}"
    model = ((corr or {}).get(key) or {}).get("error_model", "regime")
    if model not in RECOMMENDED_LABELS:
        raise ValueError(
            f"error_correlation[{key!r}].error_model: must be one of "
            f"{sorted(RECOMMENDED_LABELS)}, got {model!r}"
        )
    return {**RECOMMENDED, "mixture": key, "error_model": model}


def recommended_row(table: list[dict[str, Any]], corr: dict[str, Any] | None) -> int | None:
    kmax = max((int(r["mixture"][1:]) for r in table if r["mixture"].startswith("k")), default=0)
    spec = recommended_spec(kmax, corr)
    for r in table:
        if all(r.get(k) == v for k, v in spec.items()):
            return int(r["row"])
    return None


def _mean_fix_error(q: Query) -> float:
    e = q.err[np.all(np.isfinite(q.err), axis=1)]
    return float(np.mean(np.linalg.norm(e, axis=1)))


def row_cells(res: dict[str, Any]) -> list[str]:
    """A row's cells for one condition: d_err, credibility, exact credibility, ANEES, n_r."""
    cred = "/".join(f"{x:.1f}" for x in res["credibility"])
    exact = "/".join(f"{x:.1f}" for x in res.get("credibility_exact", [np.nan] * 3))
    anees = f"{res.get('anees', np.nan):.2f}"
    return [f"{res['d_err']:.3f}", cred, exact, anees, f"{res['n_r']:.1f}"]


def format_table(
    table: list[dict[str, Any]],
    conditions: list[str],
    eval_q: list[Query],
    cov_const: np.ndarray | None = None,
    own_fix_error: dict[str, dict[str, float]] | None = None,
    cells: Callable[[dict[str, Any], str], list[str]] | None = None,
    note: str | None = None,
) -> str:
    """Table I as Markdown: one line per row, per condition d_err / credibility / n_r.
    own_fix_error: {mixture: {condition: mean |e| (m)}} of the models with fixes of their own
    (VAPOR), printed in their group's title as the paper does. cells(row, condition): the
    row's cells (default row_cells of its results; kse.experiment.seeds: mean ± sd); note: a
    paragraph above the table."""
    cells = cells or (lambda r, c: row_cells(r["results"][c]))
    head = "| Row | Method | Gating (1-α) | " + " | ".join(
        f"{c} d_err (m) | {c} Cov-cred. 68.3/95.4/99.7 (%) | {c} exact cred. (%) | {c} ANEES | "
        f"{c} n_r (%)"
        for c in conditions
    )
    sep = "|" + "---|" * (3 + 5 * len(conditions))
    errs = " / ".join(f"{q.tr.condition} {_mean_fix_error(q):.3f} m" for q in eval_q)
    whose = " (the retrieval's fixes)" if own_fix_error else ""
    lines = [f"Average measurement error{whose}: {errs}.", "", *([note, ""] if note else []),
             head, sep]  # fmt: skip
    group = None
    for r in table:
        if r["group"] != group:
            group = r["group"]
            title = f"**{group}**"
            own = (own_fix_error or {}).get(r["mixture"])
            if own is not None:
                title += (
                    " (its own fixes, average measurement error: "
                    + " / ".join(f"{c} {own[c]:.3f} m" for c in conditions)
                    + ")"
                )
            lines.append(f"| | {title} |" + " |" * (1 + 5 * len(conditions)))
        row = [x for c in conditions for x in cells(r, c)]
        gate = "0" if r["level"] == 0 else f"{r['level'] * 100:g}%"
        lines.append(f"| {r['row']} | {r['label']} | {gate} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def table_csv(table: list[dict[str, Any]], conditions: list[str]) -> str:
    rows = []
    for r in table:
        for c in conditions:
            res = r["results"][c]
            rows.append(
                {
                    "row": r["row"],
                    "group": r["group"],
                    "method": r["label"],
                    "filter": r["filter"],
                    "gating": r["gating"],
                    "level": r["level"],
                    "error_model": r.get("error_model", "white"),
                    "condition": c,
                    "d_err_m": round(res["d_err"], 4),
                    "cred_68.3": res["credibility"][0],
                    "cred_95.4": res["credibility"][1],
                    "cred_99.7": res["credibility"][2],
                    "exact_68.3": res["credibility_exact"][0],
                    "exact_95.4": res["credibility_exact"][1],
                    "exact_99.7": res["credibility_exact"][2],
                    "anees": res["anees"],
                    "n_r_pct": res["n_r"],
                    "n_restarts": res["n_restarts"],
                }
            )
    return write_csv(rows)
