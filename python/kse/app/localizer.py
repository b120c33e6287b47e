# SPDX-License-Identifier: Apache-2.0
"""Online localization, one frame at a time (docs/frontend.md, "Online: kse.Localizer"):
image -> fix (or no fix, with the reason) -> KSE-Net mixture -> the filter's decision and state.

``Localizer(index, model, track_config)`` keeps the index (its reference features cached, at
most ``cache_mb``), the TorchScript model and a kse.Tracker; ``localize(image, t)`` runs the
front end of ``kse localize`` on that one image (the same retrieval, matching, verification and
choice of the fix, so the same fix), predicts its mixture, rotates it to the east-north frame
with the filter's predicted heading and steps the tracker. Nothing grows with the number of
frames: the tracker keeps only the steps of a start that is not yet decided (at most
2 init_window seconds of them, kse/tracker.h).

The step's filter row is final at once, except while a start (the first, or a restart after a
gap or a lost track) waits for the fixes that decide it: the row is then provisional and the
final rows of those frames come later from ``final_rows()``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kse.app.localize import fix_references, regime_error_sigma, with_label_noise
from kse.dkpm import build_dkpm_batch
from kse.frontend.index import ReferenceIndex
from kse.frontend.matching import Matcher
from kse.frontend.pipeline import (
    DEFAULT_MIN_INLIERS,
    QueryResults,
    fix_gps_sigma,
    localize_images,
)
from kse.frontend.semantics import LabelSource
from kse.frontend.verify import VerifyConfig

__all__ = ["FrameResult", "Localizer", "row_dict"]


@dataclass
class FrameResult:
    """What ``Localizer.localize`` found for one frame (positions in the index's frame: east,
    north metres; mixtures as (K, 4) rows (w, sigma_x, sigma_y, rho) in the car frame and as
    (K, 2, 2) east-north covariances)."""

    frame: int  # the frame's number (0 for the first frame after reset)
    t: float
    image: str
    fix: np.ndarray | None  # (2,) or None: no fix
    no_fix_reason: str | None
    reference: str | None  # the reference image that gave the fix
    n_inliers: int  # verified inliers of the best candidate (also without a fix)
    inlier_ratio: float
    similarity: float  # global-descriptor similarity of that candidate
    mixture_car: np.ndarray | None  # (K, 4)
    mixture_enu: np.ndarray | None  # (K, 2, 2); None before the filter has a heading
    track: Any  # the tracker's row of this step (kse.TrackerRow; .final False: provisional)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (NaN as null): kse follow writes one per line."""
        return {
            "frame": self.frame,
            "t": self.t,
            "image": self.image,
            "fix": None if self.fix is None else [float(v) for v in self.fix],
            "no_fix_reason": self.no_fix_reason,
            "reference": self.reference,
            "n_inliers": self.n_inliers,
            "inlier_ratio": _num(self.inlier_ratio),
            "similarity": _num(self.similarity),
            "mixture_car": None if self.mixture_car is None else self.mixture_car.tolist(),
            "mixture_enu": None if self.mixture_enu is None else self.mixture_enu.tolist(),
            "track": row_dict(self.track),
            "timings_ms": {k: round(1e3 * v, 3) for k, v in self.timings.items()},
        }


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def row_dict(row: Any) -> dict[str, Any]:
    """A kse.TrackerRow as a JSON-ready dict: state [x, y, theta, v, theta_dot], the position
    covariance, the gate's decision and statistic, the flags."""
    state = np.asarray(row.state, np.float64)
    cov = np.asarray(row.cov, np.float64)
    started = bool(np.all(np.isfinite(state)))
    return {
        "index": int(row.index),
        "final": bool(row.final),
        "initialized": bool(row.initialized),
        "state": [float(v) for v in state] if started else None,
        "position_cov": cov[:2, :2].tolist() if started else None,
        "rejected": bool(row.rejected),
        "gate_statistic": _num(float(row.gate_statistic)),
        "gate_threshold": _num(float(row.gate_threshold)),
        "nis": _num(float(row.nis)),
        "restarted": bool(row.restarted),
        "reinit": bool(row.reinit),
        "coasted": bool(row.coasted),
    }


class Localizer:
    """image -> fix -> mixture -> filtered state, one frame at a time (module doc).

    ``index``: a kse index folder or a loaded ReferenceIndex; ``model``: a TorchScript file of
    kse export or a loaded Predictor; ``track_config``: a kse.TrackConfig (default: the
    recommended configuration, kse.track.configure.RECOMMENDED, with white fix errors);
    ``regime_sigma``: the correlated error part per recalibration regime (error_correlation.json
    of kse experiment; track_config.error_share must be 0). ``top_n``, ``matcher``, ``labels``,
    ``verify``, ``min_inliers``, ``fix_rule``: as kse localize's (with a position prior the
    candidate inside its region is chosen by ``min_inliers`` alone, as ``kse localize
    --prior`` does)."""

    def __init__(
        self,
        index: ReferenceIndex | str | os.PathLike[str],
        model: Any,
        track_config: Any = None,
        *,
        top_n: int = 10,
        matcher: Matcher | None = None,
        labels: LabelSource | None = None,
        verify: VerifyConfig | None = None,
        min_inliers: int | None = None,
        regime_sigma: Sequence[float] | None = None,
        cache_mb: float | None = None,
        fix_rule: Any = None,
    ) -> None:
        import kse
        from kse.track.configure import RECOMMENDED

        if not isinstance(index, ReferenceIndex):
            index = (
                ReferenceIndex.load(index)
                if cache_mb is None
                else ReferenceIndex.load(index, cache_mb=cache_mb)
            )
        if isinstance(model, str | os.PathLike):
            model = kse.load_model(model)
        if track_config is None:
            track_config = kse.TrackConfig(
                filter=RECOMMENDED["filter"],
                gating=RECOMMENDED["gating"],
                reject_level=RECOMMENDED["level"],
            )
        self.index, self.model, self.config = index, model, track_config
        self.verify = verify if verify is not None else VerifyConfig()
        if min_inliers is None:
            min_inliers = DEFAULT_MIN_INLIERS if self.verify.enabled else 0
        self.min_inliers, self.top_n = int(min_inliers), int(top_n)
        self.matcher, self.labels, self.fix_rule = matcher, labels, fix_rule
        self.regime_sigma = None if regime_sigma is None else [float(v) for v in regime_sigma]
        self.tracker = kse.Tracker(track_config, error_sigma=self.regime_sigma is not None)
        self._frames = 0

    def reset(self) -> None:
        """Forget the drive: a new tracker, frames counted from 0 again."""
        self.tracker.reset()
        self._frames = 0

    def final_rows(self) -> list[Any]:
        """The final filter rows not yet taken, in frame order (those of frames whose start was
        pending come out here once it is decided; every frame's final row comes out once)."""
        return list(self.tracker.pop_final())

    def finish(self) -> list[Any]:
        """The end of the drive: decides a pending start from the frames seen; returns the
        remaining final rows."""
        self.tracker.finish()
        return self.final_rows()

    def _front_end(
        self, image: str | os.PathLike[str], root: str | os.PathLike[str] | None
    ) -> QueryResults:
        p = Path(image)
        rel, base = (p.name, p.parent) if root is None else (str(p), Path(root))
        return localize_images(
            self.index, [rel], base, matcher=self.matcher, labels=self.labels,
            top_n=self.top_n, progress=False, verify=self.verify, min_inliers=self.min_inliers,
            jobs=1, fix_rule=self.fix_rule,
        )  # fmt: skip

    def _mixture(self, res: QueryResults) -> tuple[np.ndarray, float]:
        """(K, 4) car-frame mixture of the one fix of res and its error_sigma (NaN: none)."""
        sizes = self.index.refs.image_size
        assert sizes is not None  # an index of version 2 holds every reference's size
        size_r = np.asarray(sizes[np.clip(res.ref, 0, None)], np.int32)
        rows, mask, _ = build_dkpm_batch(
            res.offsets, res.kp_q, res.kp_r, res.scores, res.class_q, res.class_r,
            np.ascontiguousarray(res.image_size), np.ascontiguousarray(size_r),
            len=self.model.len,
        )  # fmt: skip
        refs = fix_references(self.index, res)
        mix = np.asarray(self.model.predict(rows, mask, references=refs), np.float64)
        mix = with_label_noise(mix, fix_gps_sigma(self.index.refs, res.ref))[0]
        if self.regime_sigma is None:
            return mix, math.nan
        sig = regime_error_sigma(self.model, rows, mask, res.fix_xy, self.regime_sigma, refs)
        return mix, float(sig[0])

    def _prior(self, prior: Any, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(mean (2,), cov (2, 2)) of the position prior, or None: ``"track"`` is the tracker's
        prediction at t (none before the filter has started)."""
        if prior is None:
            return None
        if isinstance(prior, str):
            if prior != "track":
                raise ValueError(f"prior: must be None, 'track' or (mean, cov), got {prior!r}")
            if not self.tracker.steps:
                return None
            pred = self.tracker.predict(t)
            if not np.all(np.isfinite(pred.state[:2])):
                return None
            return np.asarray(pred.state[:2]), np.asarray(pred.cov)[:2, :2]
        try:
            mean, cov = (np.asarray(v, np.float64) for v in prior)
        except (TypeError, ValueError):
            raise ValueError("prior: must be None, 'track' or (mean (2,), cov (2, 2))") from None
        ok = mean.shape == (2,) and cov.shape == (2, 2) and np.all(np.isfinite(cov))
        if not (ok and np.all(np.isfinite(mean)) and np.allclose(cov, cov.T)):
            raise ValueError("prior: mean must be 2 finite numbers, cov a symmetric 2x2 matrix")
        if not np.all(np.linalg.eigvalsh(cov) > 0):
            raise ValueError("prior: cov must be positive definite")
        return mean, cov

    def _apply_prior(
        self, res: QueryResults, region: tuple[np.ndarray, np.ndarray], image: Any, root: Any
    ) -> tuple[QueryResults, bool]:
        """The front end's choice restricted to candidates whose position lies inside the
        prior's PRIOR_LEVEL region (kse.frontend.prior's rule): (the result, whether the prior
        left no candidate). A changed choice is matched again with its new reference."""
        from kse.frontend.index import extract_image
        from kse.frontend.matching import MnnRatioMatcher
        from kse.frontend.pipeline import index_extractor, match_pair, pair_result
        from kse.frontend.prior import PRIOR_LEVEL
        from kse.frontend.semantics import NoLabels
        from kse.gmm import chi2_quantile

        mean, cov = region
        cand = np.asarray(res.cand_ref[0], np.int64)
        ok = cand >= 0
        d = self.index.refs.xy[np.clip(cand, 0, None)] - mean
        inside = ok & (
            np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d) <= chi2_quantile(PRIOR_LEVEL, 2)
        )
        inl = np.where(inside, np.asarray(res.cand_inliers[0]), -1)
        if res.has_fix[0] and inside[int(np.flatnonzero(cand == res.ref[0])[0])]:
            return res, False
        if not inside.any() or inl.max() < self.min_inliers:
            return res.without_fix(), True
        k = int(np.argmax(inl))  # the first of the most: ties go to the better retrieval rank
        p = Path(image)
        rel, base = (p.name, p.parent) if root is None else (str(p), Path(root))
        labels = self.labels or NoLabels()
        fq, _ = extract_image(base / rel, rel, index_extractor(self.index, None), labels)
        m, _, n_raw = match_pair(
            self.index, fq, int(cand[k]), self.matcher or MnnRatioMatcher(), self.verify
        )
        row = pair_result(self.index, fq, int(cand[k]), m, float(res.cand_sim[0][k]), n_raw)
        row.cand_ref, row.cand_inliers, row.cand_sim = res.cand_ref, res.cand_inliers, res.cand_sim
        return row, False

    def localize(
        self,
        image: str | os.PathLike[str],
        t: float,
        root: str | os.PathLike[str] | None = None,
        prior: Any = None,
    ) -> FrameResult:
        """One frame: the image file at time t (s, after the previous frame's). ``root``: the
        folder ``image`` is relative to, as in a manifest (label maps mirror the paths under
        it); default: the image's own folder. ``prior``: a position prior, ``(mean (2,), cov
        (2, 2))`` in the index's frame (a GNSS fix, say) or ``"track"`` (the tracker's own
        prediction at t): retrieval candidates outside its 99.7 % region are skipped and the
        fix is the best remaining one, as ``kse localize --prior`` does (kse.frontend.prior)."""
        from kse.gmm import car_to_inertial_batch, covs_from_params_batch

        clock: dict[str, float] = {}
        t0 = time.perf_counter()
        region = self._prior(prior, float(t))
        res = self._front_end(image, root)
        outside = False
        if region is not None:
            res, outside = self._apply_prior(res, region, image, root)
        clock["front_end"] = time.perf_counter() - t0
        has_fix = bool(res.has_fix[0])
        mix = None
        sigma = math.nan
        if has_fix:
            t0 = time.perf_counter()
            mix, sigma = self._mixture(res)
            clock["dkpm_and_kse_net"] = time.perf_counter() - t0
        enu = None
        pred = self.tracker.predict(t) if self.tracker.steps else None
        if mix is not None and pred is not None and np.isfinite(pred.state[2]):
            covs = covs_from_params_batch(mix[None])[0]
            enu = np.asarray(car_to_inertial_batch(covs, np.full(len(covs), pred.state[2])))
        t0 = time.perf_counter()
        fix = res.fix_xy[0] if has_fix else None
        es = None if math.isnan(sigma) else sigma
        row = self.tracker.step(float(t), fix, mix, es)
        clock["filter"] = time.perf_counter() - t0
        frame = self._frames
        self._frames += 1
        j = int(res.ref[0])
        return FrameResult(
            frame=frame, t=float(t), image=str(image),
            fix=None if fix is None else np.array(fix, np.float64),
            no_fix_reason=None if has_fix else self._no_fix_reason(res, outside),
            reference=self.index.refs.paths[j] if j >= 0 else None,
            n_inliers=int(res.n_inliers[0]), inlier_ratio=float(res.inlier_ratio[0]),
            similarity=float(res.similarity[0]), mixture_car=mix, mixture_enu=enu, track=row,
            timings=clock,
        )  # fmt: skip

    def _no_fix_reason(self, res: QueryResults, outside_prior: bool = False) -> str:
        if outside_prior:
            return (
                f"no candidate with at least min_inliers {self.min_inliers} verified inliers "
                "lies inside the prior's 99.7 % region"
            )
        n = int(res.n_inliers[0])
        return (
            f"the best of the top {self.top_n} candidates has {n} verified inliers, fewer than "
            f"min_inliers {self.min_inliers}"
        )
