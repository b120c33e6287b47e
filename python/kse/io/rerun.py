# SPDX-License-Identifier: Apache-2.0
"""A Rerun recording (.rrd) of a localize run, for ``rerun run.rrd``, written with the optional
package ``rerun-sdk`` (``pip install 'kse[rerun]'``). docs/frontend.md, Outputs.

Timelines: ``frame`` (the query's index, 0..N-1) and ``time`` (its time stamp t, s, a duration).
The map is 3-D with z = 0 (``world``, right-handed, z up): x east, y north, metres, the kse
inertial frame, so that east is right and north is up seen from above. An ellipse at kσ is the
contour of Mahalanobis distance k of its 2x2 covariance.

Static (the whole run, for an overview): ``world/track/path`` (the initialised filter states as
one line strip), ``world/ground_truth/path`` (the ground truth where finite), ``world/fixes/used``
and ``world/fixes/rejected`` (every fix the filter used, every fix its gate rejected).

Per frame:

- ``world/fix``: the fix, green if the filter used it, red and labelled ``rejected`` if its gate
  rejected it; ``world/fix/ellipses``: the 1σ and 2σ ellipses of each mixture component (weight
  > 0) about the fix, the KSE-Net car-frame mixture rotated to east-north with the filter's
  heading (kse.gmm.car_to_inertial_batch), labelled ``k<i> 1σ`` / ``k<i> 2σ``;
- ``world/track/pose``: the filter's position; ``world/track/ellipses``: its 1σ and 2σ ellipses;
- ``world/ground_truth/position``: the ground truth, where known;
- ``camera/query`` and ``camera/reference``: the query image and the reference image of the fix
  (a file's bytes as they are, or an RGB array), with their verified matches' keypoints
  (``camera/query/keypoints``, ``camera/reference/keypoints``, pixels); ``camera/matches``: the
  two side by side (query left, JPEG) with a line per match (``camera/matches/lines``).

What a frame lacks (no fix, no image, a filter not yet started) is cleared at that frame, so that
the viewer shows no stale fix. The file is written to a temporary sibling and renamed into place.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from kse.io.atomic import atomic_write

__all__ = ["check_target", "ellipse_points", "write_rerun"]

USED = (0, 170, 0)
REJECTED = (220, 0, 0)
TRACK = (30, 100, 230)
TRUTH = (90, 90, 90)
MIXTURE = (255, 140, 0)
SIGMAS = (1.0, 2.0)

ImageLike = str | os.PathLike[str] | np.ndarray | None


def _rerun() -> Any:
    try:
        import rerun
        import rerun.blueprint
    except ImportError:
        raise ImportError(
            "writing a Rerun recording needs the optional package rerun-sdk: "
            "pip install 'kse[rerun]' (or pip install rerun-sdk)"
        ) from None
    return rerun


def check_target(path: str | os.PathLike[str]) -> None:
    """Before a long run: ValueError (one line) when the recording cannot be written to ``path``
    -- the optional package rerun-sdk is not installed, or ``path`` is a folder."""
    try:
        _rerun()
    except ImportError as exc:
        raise ValueError(f"--rerun {path}: {exc}") from None
    if Path(path).is_dir():
        raise ValueError(f"--rerun {path}: is a folder: give a file name such as run.rrd")


def ellipse_points(
    centers: npt.ArrayLike, covs: npt.ArrayLike, k: float = 1.0, n: int = 48
) -> np.ndarray:
    """(M, n + 1, 2) closed polygons of the kσ ellipses (Mahalanobis distance k) of (M, 2, 2)
    covariances about (M, 2) centres."""
    c = np.asarray(centers, np.float64).reshape(-1, 2)
    p = np.asarray(covs, np.float64).reshape(-1, 2, 2)
    if len(p) != len(c):
        raise ValueError(f"covs: must have one 2x2 matrix per centre ({len(c)}), got {len(p)}")
    vals, vecs = np.linalg.eigh(0.5 * (p + p.transpose(0, 2, 1)))
    axes = vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]  # columns: the semi-axes
    ang = np.linspace(0.0, 2.0 * np.pi, n + 1)
    circle = np.stack([np.cos(ang), np.sin(ang)])  # (2, n + 1)
    return (c[:, :, None] + k * axes @ circle).transpose(0, 2, 1)


def _z0(xy: np.ndarray) -> np.ndarray:
    """(..., 3) points of the map plane z = 0."""
    return np.concatenate([xy, np.zeros((*xy.shape[:-1], 1))], axis=-1)


def _runs(xy: np.ndarray) -> list[np.ndarray]:
    """The runs of finite rows of (N, 2) points, as (n, 3) line strips of two or more points."""
    ok = np.all(np.isfinite(xy), axis=1)
    cuts = np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1
    return [_z0(s) for s, o in zip(np.split(xy, cuts), np.split(ok, cuts), strict=True)
            if o[0] and len(s) >= 2]  # fmt: skip


def _check(
    t: np.ndarray,
    states: np.ndarray,
    covs: np.ndarray,
    fix_xy: np.ndarray,
    mixtures: np.ndarray,
    rejected: np.ndarray,
) -> None:
    n = len(t)
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise ValueError(f"t: must be (N,) finite time stamps (s), got shape {t.shape}")
    if states.ndim != 2 or states.shape[0] != n or states.shape[1] < 3:
        raise ValueError(f"states: must have shape ({n}, >=3) got {states.shape}")
    if covs.ndim != 3 or covs.shape[0] != n or min(covs.shape[1:]) < 2:
        raise ValueError(f"covs: must have shape ({n}, >=2, >=2), got {covs.shape}")
    if fix_xy.shape != (n, 2):
        raise ValueError(f"fix_xy: must have shape ({n}, 2) (NaN: no fix), got {fix_xy.shape}")
    if mixtures.ndim != 3 or mixtures.shape[0] != n or mixtures.shape[2] != 4:
        raise ValueError(f"mixtures: must have shape ({n}, K, 4), got {mixtures.shape}")
    if rejected.shape != (n,):
        raise ValueError(f"rejected: must have shape ({n},), got {rejected.shape}")


def _check_optional(n: int, opt: dict[str, Any]) -> None:
    if opt["initialized"] is not None and opt["initialized"].shape != (n,):
        raise ValueError(f"initialized: must have shape ({n},), got {opt['initialized'].shape}")
    if opt["gt"] is not None and opt["gt"].shape != (n, 2):
        raise ValueError(f"gt: must have shape ({n}, 2) (NaN: unknown), got {opt['gt'].shape}")
    for name in ("query_images", "reference_images"):
        if opt[name] is not None and len(opt[name]) != n:
            raise ValueError(f"{name}: must hold one image (or None) per frame ({n})")
    off, kq, kr = opt["offsets"], opt["kp_q"], opt["kp_r"]
    if (off is None) != (kq is None) or (kq is None) != (kr is None):
        raise ValueError("offsets, kp_q, kp_r: give all three or none")
    if off is None:
        return
    if kq.ndim != 2 or kq.shape[1] != 2 or kr.shape != kq.shape:
        raise ValueError(f"kp_q, kp_r: must both have shape (M, 2), got {kq.shape}, {kr.shape}")
    if off.shape != (n + 1,) or off[0] != 0 or off[-1] != len(kq) or np.any(np.diff(off) < 0):
        raise ValueError(f"offsets: must be ({n + 1},) non-decreasing from 0 to {len(kq)} (CSR)")


def _log_static(rec: Any, rr: Any, states: np.ndarray, ok: np.ndarray, d: dict[str, Any]) -> None:
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    xy = np.where(ok[:, None], states[:, :2], np.nan)
    rec.log("world/track/path", rr.LineStrips3D(_runs(xy), colors=[TRACK]), static=True)
    if d["gt"] is not None:
        gt_runs = _runs(d["gt"])
        rec.log("world/ground_truth/path", rr.LineStrips3D(gt_runs, colors=[TRUTH]), static=True)
    has = np.all(np.isfinite(d["fix_xy"]), axis=1)
    for name, sel, color in (("used", has & ~d["rejected"], USED),
                             ("rejected", has & d["rejected"], REJECTED)):  # fmt: skip
        pts = rr.Points3D(_z0(d["fix_xy"][sel]), colors=[color], radii=rr.Radius.ui_points(3.0))
        rec.log(f"world/fixes/{name}", pts, static=True)


def _mixtures_enu(mix: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(N, K, 2, 2) east-north covariances of the mixtures' components, rotated with the
    heading; NaN for a frame whose mixture or heading is not a valid one (no fix)."""
    from kse.gmm import car_to_inertial_batch

    out = np.full((*mix.shape[:2], 2, 2), np.nan)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(mix), axis=(1, 2)) & np.isfinite(heading)
        ok &= np.all(mix[:, :, 1:3] > 0, axis=(1, 2)) & np.all(np.abs(mix[:, :, 3]) < 1, axis=1)
    if ok.any():
        out[ok] = np.asarray(car_to_inertial_batch(mix[ok], heading[ok]))
    return out


def _mixture_strips(center: np.ndarray, covs: np.ndarray, w: np.ndarray) -> tuple[Any, Any, Any]:
    """(strips, colours, labels) of the 1σ and 2σ ellipses of the components with weight > 0."""
    strips, colors, labels = [], [], []
    for k in np.flatnonzero(np.isfinite(w) & (w > 0) & np.all(np.isfinite(covs), axis=(1, 2))):
        alpha = int(round(80 + 175 * min(float(w[k]), 1.0)))
        for s in SIGMAS:
            strips.append(_z0(ellipse_points(center, covs[k], s)[0]))
            colors.append((*MIXTURE, alpha))
            labels.append(f"k{k} {s:g}σ")
    return strips, colors, labels


def _log_world(rec: Any, rr: Any, i: int, d: dict[str, Any], mix_enu: np.ndarray) -> None:
    """The map entities of frame i."""
    fix = d["fix_xy"][i]
    if np.all(np.isfinite(fix)):
        rej = bool(d["rejected"][i])
        color, label = (REJECTED, "rejected") if rej else (USED, "fix")
        big = rr.Radius.ui_points(6.0)
        rec.log("world/fix", rr.Points3D(_z0(fix[None]), colors=[color], labels=[label], radii=big))
        strips, colors, labels = _mixture_strips(fix[None], mix_enu[i], d["mixtures"][i, :, 0])
        rec.log("world/fix/ellipses", rr.LineStrips3D(strips, colors=colors, labels=labels))
    else:
        _clear(rec, rr, "world/fix", "world/fix/ellipses")
    x, p = d["states"][i, :2], d["covs"][i, :2, :2]
    if d["initialized"][i] and np.all(np.isfinite(x)) and np.all(np.isfinite(p)):
        rec.log("world/track/pose", rr.Points3D(_z0(x[None]), colors=[TRACK],
                                                radii=rr.Radius.ui_points(6.0)))  # fmt: skip
        strips = [_z0(ellipse_points(x, p, s)[0]) for s in SIGMAS]
        labels = [f"{s:g}σ" for s in SIGMAS]
        rec.log("world/track/ellipses", rr.LineStrips3D(strips, colors=[TRACK], labels=labels))
    else:
        _clear(rec, rr, "world/track/pose", "world/track/ellipses")
    gt = d["gt"]
    if gt is not None and np.all(np.isfinite(gt[i])):
        pts = rr.Points3D(_z0(gt[i][None]), colors=[TRUTH], radii=rr.Radius.ui_points(4.0))
        rec.log("world/ground_truth/position", pts)
    elif gt is not None:
        _clear(rec, rr, "world/ground_truth/position")


def _decode(image: str | os.PathLike[str] | np.ndarray, name: str) -> tuple[Any, np.ndarray]:
    """(what to log: the file's bytes or the array, the image as (H, W, 3) uint8 RGB)."""
    import cv2

    if isinstance(image, np.ndarray):
        a = np.asarray(image)
        if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
            raise ValueError(f"{name}: an image array must be (H, W) or (H, W, 3|4) uint8 RGB")
        rgb = np.repeat(a[:, :, None], 3, axis=2) if a.ndim == 2 else a[:, :, :3]
        return a, np.ascontiguousarray(rgb)
    p = Path(os.fspath(image))
    data = p.read_bytes() if p.is_file() else b""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise ValueError(f"{name}: cannot read an image from {p}")
    return data, np.ascontiguousarray(bgr[:, :, ::-1])


def _image(rr: Any, logged: Any, rgb: np.ndarray) -> Any:
    """A PNG or JPEG file as its bytes (the viewer decodes them); other files and arrays as
    pixels."""
    if isinstance(logged, bytes):
        for magic, media in ((b"\x89PNG", rr.MediaType.PNG), (b"\xff\xd8", rr.MediaType.JPEG)):
            if logged.startswith(magic):
                return rr.EncodedImage(contents=logged, media_type=media)
        logged = rgb
    return rr.Image(logged)


def _clear(rec: Any, rr: Any, *entities: str) -> None:
    for e in entities:
        rec.log(e, rr.Clear(recursive=False))


def _side_by_side(q: np.ndarray, r: np.ndarray) -> bytes:
    import cv2

    canvas = np.zeros((max(len(q), len(r)), q.shape[1] + r.shape[1], 3), np.uint8)
    canvas[: len(q), : q.shape[1]] = q
    canvas[: len(r), q.shape[1] :] = r
    ok, buf = cv2.imencode(".jpg", canvas[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise ValueError("camera/matches: JPEG encoding failed")
    return bytes(buf)


def _log_camera(rec: Any, rr: Any, i: int, d: dict[str, Any]) -> None:
    """The images of frame i, their keypoints and the side-by-side view of the matches."""
    qi = d["query_images"][i] if d["query_images"] is not None else None
    ri = d["reference_images"][i] if d["reference_images"] is not None else None
    has_fix = bool(np.all(np.isfinite(d["fix_xy"][i])))
    kq = kr = np.zeros((0, 2))
    if d["offsets"] is not None:
        a, b = int(d["offsets"][i]), int(d["offsets"][i + 1])
        kq, kr = d["kp_q"][a:b].astype(np.float64), d["kp_r"][a:b].astype(np.float64)
    q = _decode(qi, f"query_images[{i}]") if qi is not None else None
    r = _decode(ri, f"reference_images[{i}]") if ri is not None and has_fix else None
    for name, img, kp, color in (("query", q, kq, USED), ("reference", r, kr, TRACK)):
        if img is None:
            _clear(rec, rr, f"camera/{name}", f"camera/{name}/keypoints")
            continue
        rec.log(f"camera/{name}", _image(rr, *img))
        rec.log(f"camera/{name}/keypoints", rr.Points2D(kp, colors=[color], radii=2.0))
    if q is None or r is None:
        _clear(rec, rr, "camera/matches", "camera/matches/lines")
        return
    w = q[1].shape[1]
    jpg = _side_by_side(q[1], r[1])
    rec.log("camera/matches", rr.EncodedImage(contents=jpg, media_type="image/jpeg"))
    lines = np.stack([kq, kr + [w, 0.0]], axis=1)  # (M, 2, 2): query point -> reference point
    rec.log("camera/matches/lines", rr.LineStrips2D(lines, colors=[MIXTURE], radii=1.0))


def _blueprint(rr: Any) -> Any:
    rrb = rr.blueprint
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="map (x east, y north, m)"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera/matches", name="verified matches"),
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="camera/query", name="query"),
                    rrb.Spatial2DView(origin="camera/reference", name="reference"),
                ),
            ),
        )
    )


def write_rerun(
    path: str | os.PathLike[str],
    t: npt.ArrayLike,
    states: npt.ArrayLike,
    covs: npt.ArrayLike,
    fix_xy: npt.ArrayLike,
    mixtures: npt.ArrayLike,
    rejected: npt.ArrayLike,
    *,
    initialized: npt.ArrayLike | None = None,
    gt: npt.ArrayLike | None = None,
    query_images: Sequence[ImageLike] | None = None,
    reference_images: Sequence[ImageLike] | None = None,
    offsets: npt.ArrayLike | None = None,
    kp_q: npt.ArrayLike | None = None,
    kp_r: npt.ArrayLike | None = None,
    name: str = "kse localize",
) -> Path:
    """Write the Rerun recording of a run of N frames to ``path`` (see the module doc).

    ``t`` (N,) s; ``states`` (N, >=3) filter states (x, y, theta, ...) and ``covs`` their
    covariances; ``fix_xy`` (N, 2) the fixes (NaN: none); ``mixtures`` (N, K, 4) the KSE-Net
    mixtures (w, sigma_x, sigma_y, rho; car frame); ``rejected`` (N,) the fixes the gate refused;
    ``initialized`` (N,) the steps after the filter started (default all); ``gt`` (N, 2) the
    ground truth (NaN: unknown). ``query_images`` / ``reference_images``: per frame a file path,
    an (H, W[, 3]) uint8 RGB array or None; the verified matches in CSR layout: frame i owns rows
    ``offsets[i]:offsets[i + 1]`` of ``kp_q`` / ``kp_r`` (M, 2), pixels of each image."""
    rr = _rerun()
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"path: {path} is a folder: give a file name such as run.rrd")
    tt = np.asarray(t, np.float64).reshape(-1)
    d: dict[str, Any] = {
        "states": np.asarray(states, np.float64), "covs": np.asarray(covs, np.float64),
        "fix_xy": np.asarray(fix_xy, np.float64), "mixtures": np.asarray(mixtures, np.float64),
        "rejected": np.asarray(rejected, bool),
    }  # fmt: skip
    _check(tt, d["states"], d["covs"], d["fix_xy"], d["mixtures"], d["rejected"])
    for k, v in (("initialized", initialized), ("gt", gt), ("offsets", offsets),
                 ("kp_q", kp_q), ("kp_r", kp_r)):  # fmt: skip
        d[k] = None if v is None else np.asarray(v, np.int64 if k == "offsets" else np.float64)
    d["query_images"], d["reference_images"] = query_images, reference_images
    _check_optional(len(tt), d)
    d["initialized"] = (
        np.ones(len(tt), bool) if d["initialized"] is None else d["initialized"].astype(bool)
    )
    mix_enu = _mixtures_enu(d["mixtures"], d["states"][:, 2])
    with atomic_write(path, "path") as tmp:
        rec = rr.RecordingStream("kse", recording_id=uuid.uuid4())
        rec.set_log_time_enabled(False)  # the two timelines only, no wall clock
        rec.save(tmp, default_blueprint=_blueprint(rr))
        try:
            rec.send_recording_name(name)
            _log_static(rec, rr, d["states"], d["initialized"], d)
            for i in range(len(tt)):
                rec.set_time("frame", sequence=i)
                rec.set_time("time", duration=float(tt[i]))
                _log_world(rec, rr, i, d, mix_enu)
                _log_camera(rec, rr, i, d)
            rec.flush()
        finally:
            rec.disconnect()  # closes the file (before the rename, or before its removal)
    return path
