# SPDX-License-Identifier: Apache-2.0
"""The recommended filter configuration, and a TrackConfig's fix-error state from the
``error_correlation.json`` that ``kse experiment`` writes beside each model (docs/filters.md,
"Time-correlated fix errors"; docs/experiment.md, "The recommended configuration").

``kse localize``, ``kse track`` and the experiment's recommended row all read RECOMMENDED from
here; the CLI's ``--error-correlation`` / ``--error-share`` / ``--error-tau`` map onto
``error_settings``'s ``path`` / ``share`` / ``tau``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["RECOMMENDED", "REGIME_KEYS", "configuration_line", "error_settings"]

# The Gaussian-sum filter with the mixture chi2 gate at 1 %, and the time-correlated fix-error
# state of error_correlation.json: the defaults of kse localize and kse track, Table I's
# recommended row.
RECOMMENDED: dict[str, Any] = {"filter": "gsf", "gating": "mixture_chi2", "level": 0.01}

# keys of error_correlation.json beside share and tau: the per-regime sizes (their filters need
# each fix's recalibration regime, so `kse localize` reads them and `kse track` does not), their
# fit, and the error model the experiment's val drives chose ("correlated": the share model;
# "regime": the per-regime sizes)
REGIME_KEYS = (
    "regime_sigma", "regime_scale", "regime_fit", "regime_base", "regime_scales",
    "regime_refine", "share_loss", "regime_loss", "error_model",
)  # fmt: skip


def configuration_line(
    filt: str, gating: str, level: float, errors: str, noise_scale: int = 0
) -> str:
    """One line naming the filter configuration a run uses, and whether it is the recommended
    one (printed at the start of kse localize and kse track); noise_scale: the online noise
    scale's window (0 = off)."""
    gate = "no gate" if gating == "none" else f"{gating} gate at {100 * level:g} %"
    if noise_scale > 0:
        errors += f", noise scale online over {noise_scale} fixes"
    same = (filt, gating, level) == (
        RECOMMENDED["filter"],
        RECOMMENDED["gating"],
        RECOMMENDED["level"],
    )
    correlated = not errors.startswith("white")
    if same and correlated:
        tag = "the recommended configuration"
    elif same:
        tag = "the recommended configuration without its correlated fix-error state"
    else:
        tag = "not the recommended gsf + mixture_chi2 at 1 % (docs/experiment.md)"
    return f"configuration: {filt}, {gate}, {errors} -- {tag}"


def _regime_sizes(raw: dict[str, Any], path: str) -> tuple[list[float] | None, str]:
    """The per-regime sizes the file's val drives chose (None: the share model) and a note."""
    regime = raw.get("regime_sigma")
    choice = raw.get("error_model", "regime")
    if choice not in ("regime", "correlated"):
        raise ValueError(f"{path}: error_model: must be 'regime' or 'correlated', got {choice!r}")
    if choice == "correlated" and regime is not None:
        return None, " (the share model: the val drives' choice)"
    if regime is not None and not (
        isinstance(regime, list)
        and regime
        and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in regime)
    ):
        raise ValueError(f"{path}: regime_sigma: must be a list of sizes > 0 m, got {regime!r}")
    return regime, ""


def _from_file(cfg: Any, path: str) -> tuple[str, list[float] | None]:
    from kse.track.error_correlation import ErrorCorrelation

    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--error-correlation: cannot read {path}: {e}") from e
    regime: list[float] | None = None
    note_choice = ""
    max_sigma = None
    if isinstance(raw, dict):
        max_sigma = raw.pop("max_sigma", None)
        regime, note_choice = _regime_sizes(raw, path)
        for key in REGIME_KEYS:
            raw.pop(key, None)
    c = ErrorCorrelation.from_json(raw)
    cfg.error_share, cfg.error_tau = c.share, c.tau
    if max_sigma is not None:
        cfg.error_max_sigma = float(max_sigma)
    return f"fix-error correlation from {path}{note_choice}", regime


def error_settings(
    cfg: Any,
    path: str | os.PathLike[str] | None = None,
    share: float | None = None,
    tau: float | None = None,
    model: str | os.PathLike[str] | None = None,
    per_regime: bool = False,
) -> tuple[str, list[float] | None]:
    """Sets ``cfg`` (a kse.TrackConfig) error_share / error_tau / error_max_sigma from
    error_correlation.json at ``path`` (default: the one beside ``model``, when there is one);
    ``share`` and ``tau`` win over the file. Returns a note saying where they came from and,
    with ``per_regime`` (kse localize: it has each fix's D_kpm, so the model's recalibration
    regime), the experiment's per-regime sizes of the correlated part when the file holds them,
    its val drives chose them (error_model "regime", or no choice recorded) and ``share`` is not
    given: then cfg.error_share = 0, tau from the file, and the sizes are for run_track's
    error_sigma (docs/filters.md)."""
    note = "white fix errors"
    file = None if path is None else str(path)
    if file is None and model is not None:
        beside = Path(model).with_name("error_correlation.json")
        file = str(beside) if beside.is_file() else None
        if file is None and share is None:
            note = (
                f"white fix errors: no {beside.name} beside the model (kse experiment writes "
                "it; or give --error-correlation FILE), so the correlated fix-error state is off"
            )
    regime: list[float] | None = None
    if file is not None:
        note, regime = _from_file(cfg, file)
    if share is not None:
        cfg.error_share = share
        note = "fix-error correlation from the options"
        regime = None
    if tau is not None:
        cfg.error_tau = tau
    if per_regime and regime is not None:
        cfg.error_share = 0.0
        cfg.error_max_sigma = math.inf
        sizes = ", ".join(f"{v:.2f}" for v in regime)
        note = f"{note} (per regime: {sizes} m, tau {cfg.error_tau:g} s)"
        return note, [float(v) for v in regime]
    return f"{note} (share {cfg.error_share:g}, tau {cfg.error_tau:g} s)", None
