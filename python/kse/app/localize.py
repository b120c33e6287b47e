# SPDX-License-Identifier: Apache-2.0
"""``kse localize`` as a library call: images + a reference index + KSE-Net -> fixes, mixtures
and the filtered track (docs/frontend.md).

``localize(index, model, paths, root, t)`` returns a :class:`Localization` (the query results,
D_kpm match counts, the (N, K, 4) mixtures and kse.run_track's result); ``write_outputs`` writes
what the CLI writes (fixes.csv, mixtures.csv, track.csv, track.tum, track.geojson, track.png,
summary.json; a ROS 2 bag and a Rerun recording on request). The query images come from
kse.frontend.queries.
"""

from __future__ import annotations

import csv
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kse.dkpm import build_dkpm_batch
from kse.frontend.index import ReferenceIndex, extract_image
from kse.frontend.matching import Matcher, MnnRatioMatcher
from kse.frontend.pipeline import (
    DEFAULT_MIN_INLIERS,
    QueryResults,
    fix_gps_sigma,
    localize_images,
)
from kse.frontend.semantics import LabelSource, NoLabels
from kse.frontend.verify import VerifyConfig
from kse.io.atomic import atomic_write, write_json_atomic
from kse.track.guard import track_guard

__all__ = [
    "Localization",
    "NoFixError",
    "localize",
    "with_label_noise",
    "write_outputs",
]


@dataclass
class Localization:
    """What `localize` computed for one traversal of N query images."""

    paths: list[str]  # image paths, relative to the image root
    t: np.ndarray  # (N,) s
    gps: np.ndarray | None  # (N, 2) the manifest's positions, when given
    results: QueryResults  # fixes, references and matches (kse.frontend.pipeline)
    n_kpm: np.ndarray  # (N,) matches per fix before D_kpm's crop
    mixtures: np.ndarray  # (N, K, 4) KSE-Net mixtures, car frame
    track: Any  # kse.TrackResult
    index: ReferenceIndex
    root: Path | None = None  # the query images' root (paths are relative to it)

    @property
    def states(self) -> np.ndarray:
        return np.asarray(self.track.states)

    @property
    def covs(self) -> np.ndarray:
        return np.asarray(self.track.covs)


class NoFixError(ValueError):
    """No query image got a fix: nothing to track. ``results`` holds the front end's results
    (kse.frontend.QueryResults), so that a caller can say why (kse localize does)."""

    def __init__(self, results: QueryResults) -> None:
        super().__init__(
            f"no fix for any of the {len(results)} query images (every best candidate had "
            "fewer verified inliers than min_inliers): nothing to track -- is the drive inside "
            "the index? (lower --min-inliers to accept weaker fixes)"
        )
        self.results = results


# The manifest heading's spread for the filter's start (rad): a GPS/INS heading is good to a
# few degrees; the speed starts at 0 with max(init_sigma_speed, HEADING_START_SPEED_SIGMA).
HEADING_SIGMA = 0.1
HEADING_START_SPEED_SIGMA = 10.0


def _track_config(
    config: Any, fix_xy: np.ndarray, heading: np.ndarray | None, heading_sigma: float
) -> Any:
    """The track configuration: with a manifest heading, a copy that starts the filter at t[0]
    from the first fix's position and that heading (module doc of docs/frontend.md §5)."""
    ok = np.flatnonzero(np.all(np.isfinite(fix_xy), axis=1))
    if len(ok) == 0:
        raise ValueError(
            "no query image got a fix (every best candidate had fewer verified inliers than "
            "min_inliers): nothing to track -- is the drive inside the index? (lower "
            "--min-inliers to accept weaker fixes)"
        )
    if heading is None or config.initial_state is not None:
        return config
    if not (np.isfinite(heading_sigma) and heading_sigma > 0):
        raise ValueError(f"heading_sigma must be > 0 rad, got {heading_sigma}")
    cfg = config.with_overrides({})
    x, y = fix_xy[ok[0]]
    cfg.initial_state = [x, y, float(heading[0]), 0.0, 0.0]
    sv = max(cfg.init_sigma_speed, HEADING_START_SPEED_SIGMA)
    sig = [cfg.init_sigma_position] * 2 + [heading_sigma, sv, cfg.init_sigma_yaw_rate]
    cfg.initial_cov = np.diag(np.square(sig))
    return cfg


def _dkpm(index: ReferenceIndex, res: QueryResults, model: Any) -> tuple[Any, Any, Any]:
    """(D_kpm rows, mask, n_kpm before D_kpm's crop) of query results."""
    assert index.refs.image_size is not None
    size_r = np.asarray(index.refs.image_size[np.clip(res.ref, 0, None)], np.int32)  # own sizes
    return build_dkpm_batch(
        res.offsets,
        res.kp_q,
        res.kp_r,
        res.scores,
        res.class_q,
        res.class_r,
        np.ascontiguousarray(res.image_size),
        np.ascontiguousarray(size_r),
        len=model.len,
    )


def fix_references(index: ReferenceIndex, res: QueryResults) -> np.ndarray:
    """(N,) the name of the reference traversal whose image gave each fix ("" for none): what a
    recalibration with regimes by reference (kse.net.recalibration) reads."""
    names = np.array([str(t["name"]) for t in index.refs.traversals] + [""], dtype=object)
    trav = np.asarray(index.refs.traversal, np.int64)[np.clip(res.ref, 0, None)]
    return names[np.where(np.asarray(res.ref) >= 0, trav, len(names) - 1)]


def _mixtures(index: ReferenceIndex, res: QueryResults, model: Any) -> tuple[Any, np.ndarray]:
    """(n_kpm before D_kpm's crop, (N, K, 4) KSE-Net mixtures with the fixes' label noise,
    with_label_noise) of query results."""
    rows, mask, n_kpm = _dkpm(index, res, model)
    mix = model.predict(rows, mask, references=fix_references(index, res))
    return n_kpm, with_label_noise(mix, fix_gps_sigma(index.refs, res.ref))


def with_label_noise(mixtures: np.ndarray, sigma: np.ndarray | None) -> np.ndarray:
    """The fixes' noise mixtures (N, K, 4) rows (w, sigma_x, sigma_y, rho) with each fix's label
    noise added: every component's covariance plus sigma_i^2 I (the reference image's stated
    GPS accuracy, isotropic, so the same in the car frame). sigma (N,) metres, NaN (or None for
    all) where none is stated: those rows are returned unchanged. The sum of two independent
    Gaussian errors has the sum of their covariances: sigma_x'^2 = sigma_x^2 + s^2, the same
    for y, and the covariance term rho sigma_x sigma_y unchanged."""
    mix = np.array(mixtures, dtype=np.float64, copy=True)
    if sigma is None:
        return mix
    s = np.asarray(sigma, np.float64)
    if s.shape != mix.shape[:1]:
        raise ValueError(f"sigma: must have shape ({len(mix)},), got {s.shape}")
    on = np.isfinite(s)
    if np.any(s[on] <= 0):
        raise ValueError("sigma: must be metres > 0 (or NaN: none stated)")
    s2 = np.where(on, s, 0.0)[:, None] ** 2
    sx, sy, rho = mix[..., 1], mix[..., 2], mix[..., 3]
    sx2, sy2 = np.sqrt(sx * sx + s2), np.sqrt(sy * sy + s2)
    mix[..., 3] = np.where(on[:, None], rho * sx * sy / (sx2 * sy2), rho)
    mix[..., 1], mix[..., 2] = np.where(on[:, None], sx2, sx), np.where(on[:, None], sy2, sy)
    return mix


def regime_error_sigma(
    model: Any,
    rows: np.ndarray,
    mask: np.ndarray,
    fix_xy: np.ndarray,
    regime_sigma: Sequence[float],
    references: Any = None,
) -> np.ndarray:
    """(N,) size of each fix's time-correlated error part: regime_sigma (the experiment's
    per-regime sizes, error_correlation.json) at the fix's recalibration regime, read from its
    D_kpm rows / mask or its reference traversal name (``references``, as the recalibration
    needs; one regime for a model without a recalibration); 1 m where there is no fix (not
    used)."""
    rc = getattr(model, "recalibration", None)
    n_reg = 1 if rc is None else rc.n_regimes
    if len(regime_sigma) != n_reg:
        raise ValueError(
            f"regime_sigma: must hold one size per regime of the model's recalibration "
            f"({n_reg}), got {len(regime_sigma)}"
        )
    reg = (
        np.zeros(len(fix_xy), np.int64)
        if rc is None
        else np.asarray(rc.regimes(rows, mask, references, n=len(fix_xy)))
    )
    sig = np.asarray(regime_sigma, np.float64)[reg]
    return np.where(np.all(np.isfinite(fix_xy), axis=1), sig, 1.0)


def localize(
    index: ReferenceIndex,
    model: Any,
    paths: Sequence[str],
    root: str | os.PathLike[str],
    t: np.ndarray,
    track_config: Any = None,
    gps: np.ndarray | None = None,
    *,
    matcher: Matcher | None = None,
    labels: LabelSource | None = None,
    top_n: int = 10,
    checkpoint: str | os.PathLike[str] | None = None,
    restart: bool = False,
    progress: bool = True,
    verify: VerifyConfig | None = None,
    min_inliers: int | None = None,
    jobs: int | None = None,
    heading: np.ndarray | None = None,
    heading_sigma: float = HEADING_SIGMA,
    prior: bool = False,
    regime_sigma: Sequence[float] | None = None,
    on_error: Callable[[str, Exception], Exception] | None = None,
    fix_rule: Any = None,
    scale_bank: bool = False,
) -> Localization:
    """Localise the images against the index, predict their mixtures with ``model`` (a
    kse.net.predictor.Predictor) and filter them (``track_config``: a kse.TrackConfig, default
    the recommended GSF with the mixture chi2 gate at 1 %). ``checkpoint``: a folder for
    partial results (``restart`` removes it first). ``gps`` (N, 2), if given, is the ground
    truth of the track's d_err.
    ``verify``, ``min_inliers``, ``jobs``: as kse.frontend.localize_images. ``heading`` (N,)
    (a manifest's heading column): the filter starts from heading[0] (spread
    ``heading_sigma``) at the first fix. ``prior``: the location prior (kse.frontend.prior).
    ``regime_sigma``: the correlated part's size per recalibration regime (the experiment's
    error_correlation.json; track_config.error_share must be 0): each fix gets its regime's as
    run_track's error_sigma (docs/filters.md, "The correlated part per fix"); the prior's own
    track runs without it. ``on_error``, ``fix_rule``: as kse.frontend.localize_images'.
    ``scale_bank``: the scale bank instead of run_track (_filter)."""
    import kse

    ck = Path(checkpoint) if checkpoint is not None else None
    if restart and ck is not None and ck.exists():
        shutil.rmtree(ck)
    verify = verify if verify is not None else VerifyConfig()
    if min_inliers is None:
        min_inliers = DEFAULT_MIN_INLIERS if verify.enabled else 0
    kw: dict[str, Any] = {"matcher": matcher, "labels": labels, "verify": verify}
    res = localize_images(
        index, paths, Path(root), top_n=top_n, checkpoint=ck, progress=progress,
        min_inliers=min_inliers, jobs=jobs, on_error=on_error, fix_rule=fix_rule, **kw,
    )  # fmt: skip
    if not res.has_fix.any():
        raise NoFixError(res)
    kw["min_inliers"] = min_inliers
    rows, mask, n_kpm = _dkpm(index, res, model)
    refs = fix_references(index, res)
    mix = model.predict(rows, mask, references=refs)  # (N, K, 4) car frame
    mix = with_label_noise(mix, fix_gps_sigma(index.refs, res.ref))
    if track_config is None:  # the recommended filter and gate (white fix errors)
        from kse.track.configure import RECOMMENDED

        track_config = kse.TrackConfig(
            filter=RECOMMENDED["filter"],
            gating=RECOMMENDED["gating"],
            reject_level=RECOMMENDED["level"],
        )
    cfg = _track_config(track_config, res.fix_xy, heading, heading_sigma)
    if prior:
        res, rows, mask, n_kpm, mix = _apply_prior(
            index, model, paths, Path(root), t, res, mix, cfg, kw
        )
        refs = fix_references(index, res)
        cfg = _track_config(track_config, res.fix_xy, heading, heading_sigma)
    sigma = None
    if regime_sigma is not None:
        sigma = regime_error_sigma(model, rows, mask, res.fix_xy, regime_sigma, refs)
    track = _filter(t, res.fix_xy, mix, cfg, gps, sigma, scale_bank)
    return Localization(list(paths), t, gps, res, n_kpm, mix, track, index, Path(root))


def _filter(
    t: np.ndarray, fix_xy: np.ndarray, mix: np.ndarray, cfg: Any, gps: np.ndarray | None,
    sigma: np.ndarray | None, scale_bank: bool,
) -> Any:  # fmt: skip
    """kse.run_track, or with scale_bank the scale bank (kse.track.bank.run_track_bank, its
    default bank over cfg, whose noise_scale_window and error_share must be 0; no correlated
    state; no levels: d_err against gps only)."""
    import kse

    if not scale_bank:
        return kse.run_track(t, fix_xy, mix, cfg, gps, error_sigma=sigma)
    from kse.track.bank import run_track_bank

    if sigma is not None:
        raise ValueError("scale_bank: cannot be combined with regime_sigma (the bank has no "
                         "correlated fix-error state)")  # fmt: skip
    return run_track_bank(t, fix_xy, mix, cfg, ground_truth=gps, levels=False)


def _apply_prior(
    index: ReferenceIndex,
    model: Any,
    paths: Sequence[str],
    root: Path,
    t: np.ndarray,
    res: QueryResults,
    mix: np.ndarray,
    cfg: Any,
    kw: dict[str, Any],
) -> tuple[QueryResults, Any, Any, Any, np.ndarray]:
    """The location prior over the front end's candidates; the frames it changes are matched
    again with their new reference (their rows replaced in the results). Returns the results,
    their D_kpm rows, mask and n_kpm, and the prior's mixtures."""
    from kse.frontend.pipeline import index_extractor, match_pair, pair_result
    from kse.frontend.prior import choose_with_prior

    extractor = index_extractor(index, None)
    matcher = kw["matcher"] or MnnRatioMatcher()
    labels = kw["labels"] or NoLabels()
    rows = [res.row(i) for i in range(len(res))]

    def mixture_for(i: int, j: int) -> np.ndarray:
        fq, _ = extract_image(root / paths[i], paths[i], extractor, labels)
        m, _, n_raw = match_pair(index, fq, j, matcher, kw["verify"])
        row = pair_result(index, fq, j, m, float("nan"), n_raw)  # similarity: not kept per pair
        row.cand_ref, row.cand_inliers = res.cand_ref[i : i + 1], res.cand_inliers[i : i + 1]
        rows[i] = row
        return np.asarray(_mixtures(index, row, model)[1][0])

    pc = choose_with_prior(
        t, index.refs.xy, res.cand_ref, res.cand_inliers, res.ref, mix, mixture_for, cfg,
        kw["min_inliers"],
    )  # fmt: skip
    for i in np.flatnonzero(pc.changed & (pc.ref < 0)):
        rows[i] = rows[i].without_fix()
    out = QueryResults.concat(rows)
    d_rows, d_mask, n_kpm = _dkpm(index, out, model)
    return out, d_rows, d_mask, n_kpm, pc.mixtures


def _write_csv(path: Path, header: list[str], cols: list[Any]) -> None:
    with atomic_write(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(header)
        for r in zip(*cols, strict=True):
            wr.writerow([v if isinstance(v, str) else repr(float(v)) for v in r])


def _write_tables(loc: Localization, out: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """fixes.csv, mixtures.csv, track.csv; returns the (lat, lon) of fixes and track states."""
    res, t, idx, states, covs = loc.results, loc.t, loc.index, loc.states, loc.covs
    k = loc.mixtures.shape[1]
    names = [f"{c}{i}" for i in range(k) for c in ("w", "sx", "sy", "rho")]
    ll = idx.frame.to_latlon(res.fix_xy) if idx.frame is not None else None
    fix_cols: list[Any] = [t, loc.paths, res.fix_xy[:, 0], res.fix_xy[:, 1], res.n_kpm]
    fix_cols.append([idx.refs.paths[j] if j >= 0 else "" for j in res.ref])
    fix_head = ["t", "path", "x", "y", "n_kpm", "reference"]
    if ll is not None:
        fix_cols += [ll[:, 0], ll[:, 1]]
        fix_head += ["lat", "lon"]
    _write_csv(out / "fixes.csv", fix_head, fix_cols)
    _write_csv(out / "mixtures.csv", ["t", *names], [t, *loc.mixtures.reshape(len(t), -1).T])
    tr_head = ["t", "x", "y", "theta", "v", "theta_dot", "p_xx", "p_xy", "p_yy", "rejected"]
    tr_cols: list[Any] = [t, *states.T, covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]]
    tr_cols.append(np.asarray(loc.track.rejected, float))
    tl = idx.frame.to_latlon(states[:, :2]) if idx.frame is not None else None
    if tl is not None:
        tr_cols += [tl[:, 0], tl[:, 1]]
        tr_head += ["lat", "lon"]
    _write_csv(out / "track.csv", tr_head, tr_cols)
    return ll, tl


def _geojson(loc: Localization, ll: np.ndarray, tl: np.ndarray, filt: str) -> dict[str, Any]:
    from kse.io.outputs import fix_covariances_enu, track_geojson

    track = loc.track
    return track_geojson(
        loc.t, tl, loc.covs, np.asarray(track.initialized, bool), ll,
        fix_covariances_enu(loc.mixtures, loc.states[:, 2]), np.asarray(track.rejected, bool),
        properties={"filter": filt}, fix_properties={"n_kpm": np.asarray(loc.results.n_kpm)},
    )  # fmt: skip


def _write_interchange(
    loc: Localization, out: Path, ll: np.ndarray | None, rosbag: str | os.PathLike[str] | None
) -> None:
    """track.tum beside the CSVs and, when asked, the ROS 2 bag (kse.io.rosbag)."""
    from kse.io.outputs import fix_covariances_enu, write_tum

    track = loc.track
    ok = np.asarray(track.initialized, bool)
    write_tum(out / "track.tum", loc.t, loc.states, ok)
    if rosbag is None:
        return
    from kse.io.rosbag import write_rosbag

    if ll is None:
        print("kse localize: no geodetic origin (x/y manifest): the bag has no /kse/fix topic")
    fc = fix_covariances_enu(loc.mixtures, loc.states[:, 2]) if ll is not None else None
    write_rosbag(rosbag, loc.t, loc.states, loc.covs, ok, track.rejected, ll, fc)


def _images_or_none(paths: list[Path | None]) -> tuple[list[str | None], int]:
    """The paths that are files (None for the others) and how many were not."""
    got = [str(p) if p is not None and p.is_file() else None for p in paths]
    return got, sum(1 for p, g in zip(paths, got, strict=True) if p is not None and g is None)


def _write_rerun(loc: Localization, path: str | os.PathLike[str]) -> None:
    """The Rerun recording (kse.io.rerun) of the run: the query and reference images (from the
    index's image root; those not there are left out, said once), the verified matches, the
    fixes with their mixtures, the track and the manifest's GPS."""
    from kse.io.rerun import write_rerun

    res, idx, track = loc.results, loc.index, loc.track
    queries, n_q = _images_or_none([loc.root / p if loc.root is not None else None
                                    for p in loc.paths])  # fmt: skip
    ref_paths = [idx.image_root / idx.refs.paths[j] if j >= 0 else None for j in res.ref]
    refs, n_r = _images_or_none(ref_paths)
    if n_q or loc.root is None:
        print(f"kse localize: --rerun: {n_q or len(loc.paths)} query images not found: left out")
    if n_r:
        print(f"kse localize: --rerun: {n_r} reference images not under {idx.image_root} (moved?):"
              " the recording shows the query side only there")  # fmt: skip
    write_rerun(
        path, loc.t, loc.states, loc.covs, res.fix_xy, loc.mixtures,
        np.asarray(track.rejected, bool), initialized=np.asarray(track.initialized, bool),
        gt=loc.gps, query_images=queries, reference_images=refs, offsets=res.offsets,
        kp_q=res.kp_q, kp_r=res.kp_r,
    )  # fmt: skip


def write_outputs(
    loc: Localization,
    out: str | os.PathLike[str],
    filt: str,
    gating: str,
    every: int = 5,
    rosbag: str | os.PathLike[str] | None = None,
    rerun: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Write the CLI's files into out (see the module doc); returns summary.json's content.
    ``filt`` / ``gating`` label the outputs (the names the track configuration was made with).
    ``rosbag``: a folder for the ROS 2 bag (kse.io.rosbag; needs the optional package rosbags).
    ``rerun``: a file for the Rerun recording (kse.io.rerun; needs the optional rerun-sdk)."""
    from kse.io.plotting import plot_track

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ll, tl = _write_tables(loc, out)
    if tl is not None and ll is not None:
        write_json_atomic(out / "track.geojson", _geojson(loc, ll, tl, filt))
    else:
        print("kse localize: no geodetic origin (x/y manifest): track.geojson not written")
    _write_interchange(loc, out, ll, rosbag)
    if rerun is not None:
        _write_rerun(loc, rerun)
    track = loc.track
    plot_track(
        out / "track.png",
        loc.t,
        loc.states,
        loc.covs,
        gt=loc.gps,
        fixes=loc.results.fix_xy,
        rejected=np.asarray(track.rejected, bool),
        every=every,
        title=f"kse localize ({filt}, gating {gating})",
    )
    summary: dict[str, Any] = {
        "images": len(loc.paths),
        "n_fixes": int(track.n_fixes),
        "n_rejected": int(track.n_rejected),
        "median_n_kpm": float(np.median(loc.n_kpm)) if len(loc.n_kpm) else 0.0,
        "filter": filt,
        "gating": gating,
    }
    if loc.gps is not None and track.d_err is not None:
        summary["d_err_vs_manifest_gps_m"] = float(track.d_err)
        summary["fix_error_vs_manifest_gps_m"] = float(track.fix_error)
    summary.update(track_guard(track))
    if "warning" in summary:
        print(f"kse localize: warning: {summary['warning']}", file=sys.stderr)
    write_json_atomic(out / "summary.json", summary)
    return summary
