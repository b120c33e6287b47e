# SPDX-License-Identifier: Apache-2.0
"""Table I over several KSE-Net training seeds (``kse experiment --seeds N``): every cell of a
row that trains (KSE-Net's) as mean ± sd over the seeds, the sample standard deviation
(ddof = 1); the rows that do not train (VAPOR, trained once with its own seed, and the n_kpm
baseline) are the same for every seed and run once. summary.json's ``seeds`` (version
SEEDS_VERSION) holds every row's per-seed values, mean, sd, min and max; its ``table1`` holds
the means in the layout of a one-seed run, so that its readers keep working.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["SEEDS_VERSION", "aggregate_seeds", "seed_cells", "seeds_note"]

SEEDS_VERSION = 1
SD = "sample standard deviation over the seeds (ddof = 1)"


def _plain(x: Any) -> Any:
    return x.tolist() if isinstance(x, np.ndarray) else float(x)


def _stats(values: list[Any]) -> dict[str, Any]:
    """mean, sd (ddof = 1; 0 for one value), min, max and the values of a metric over the
    seeds; a list-valued metric (credibility) element by element."""
    a = np.asarray(values, dtype=np.float64)
    sd = a.std(axis=0, ddof=1) if len(a) > 1 else np.zeros_like(a[0])
    return {
        "mean": _plain(a.mean(axis=0)),
        "sd": _plain(sd),
        "min": _plain(a.min(axis=0)),
        "max": _plain(a.max(axis=0)),
        "values": list(values),
    }


def aggregate_seeds(
    tables: dict[int, list[dict[str, Any]]], seeds: list[int]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(table, info): Table I with each trained row's metrics the mean over the seeds (the first
    seed's table gives the rows; a row the other seeds did not run is taken as it is), and
    summary.json's ``seeds`` record: per row the seeds it ran with and per condition and metric
    the statistics of _stats."""
    by_seed = {s: {r["row"]: r for r in tables[s]} for s in seeds}
    table, rows = [], []
    for r in tables[seeds[0]]:
        used = [s for s in seeds if r["row"] in by_seed[s]]
        stats: dict[str, Any] = {}
        means: dict[str, Any] = {}
        for c, res in r["results"].items():
            stats[c] = {m: _stats([by_seed[s][r["row"]]["results"][c][m] for s in used])
                        for m in res}  # fmt: skip
            means[c] = {m: st["mean"] for m, st in stats[c].items()}
        trains = len(used) > 1
        table.append({**r, "results": means if trains else r["results"]})
        rows.append({"row": r["row"], "trains": trains, "seeds": used, "results": stats})
    info = {
        "version": SEEDS_VERSION,
        "seeds": list(seeds),
        "sd": SD,
        "rows": rows,
    }
    return table, info


def seeds_note(seeds: list[int]) -> str:
    """table1.md's line above the table of a run with several seeds."""
    return (
        f"KSE-Net rows: mean ± sd over {len(seeds)} training seeds ({', '.join(map(str, seeds))};"
        " sd: the sample standard deviation, ddof = 1; every seed's values, min and max in "
        "summary.json's seeds); the rows without ± do not train KSE-Net and are run once."
    )


def _pm(st: dict[str, Any], fmt: str) -> str:
    if isinstance(st["mean"], list):
        return (
            "/".join(f"{x:{fmt}}" for x in st["mean"])
            + " ± "
            + "/".join(f"{x:{fmt}}" for x in st["sd"])
        )
    return f"{st['mean']:{fmt}} ± {st['sd']:{fmt}}"


def seed_cells(
    info: dict[str, Any], plain: Callable[[dict[str, Any]], list[str]]
) -> Callable[[dict[str, Any], str], list[str]]:
    """format_table's cells of row r and condition c: "mean ± sd" where the row trains, else
    ``plain(results)`` (the one-seed cells)."""
    by_row = {ri["row"]: ri for ri in info["rows"]}
    nan = {"mean": float("nan"), "sd": float("nan")}
    nan3 = {"mean": [float("nan")] * 3, "sd": [float("nan")] * 3}

    def cells(r: dict[str, Any], c: str) -> list[str]:
        ri = by_row[r["row"]]
        if not ri["trains"]:
            return plain(r["results"][c])
        st = ri["results"][c]
        return [
            _pm(st["d_err"], ".3f"),
            _pm(st["credibility"], ".1f"),
            _pm(st.get("credibility_exact", nan3), ".1f"),
            _pm(st.get("anees", nan), ".2f"),
            _pm(st["n_r"], ".1f"),
        ]

    return cells
