# SPDX-License-Identifier: Apache-2.0
"""A ROS 2 bag of the fixes and the filtered track, written with the optional package
``rosbags`` (pure Python, no ROS install; ``pip install 'kse[ros]'``). docs/frontend.md, Outputs.

Bag: rosbag2 format version 8, sqlite3 storage, CDR messages of the ROS 2 Humble type store
(NavSatFix and PoseWithCovarianceStamped are the same in every ROS 2 release since Foxy). The
folder ``DIR`` holds ``metadata.yaml`` and ``DIR_0.db3`` (its basename, as ``ros2 bag record``
names the first file), written into a hidden sibling folder and renamed into place.

``/kse/fix`` (``sensor_msgs/msg/NavSatFix``), one per frame with a time stamp t (header.stamp,
also the bag time): latitude/longitude of the fix (WGS84 degrees), altitude NaN (no altitude:
the frame is a plane); ``position_covariance`` row-major east, north, up (m^2): the east-north
block is the frame's KSE-Net mixture condensed to one Gaussian and rotated out of the car frame
with the filter's heading (kse.io.outputs.fix_covariances_enu), the up variance is unknown and set
to ``UNKNOWN_VARIANCE`` (1e6 m^2) with no cross terms; ``COVARIANCE_TYPE_KNOWN``. Status:
``STATUS_FIX`` for a fix the filter used, ``STATUS_NO_FIX`` for a fix its gate rejected (the
position is still filled in, for inspection) and for a frame without a fix (latitude and
longitude NaN, ``COVARIANCE_TYPE_UNKNOWN``). ``status.service`` is 0: the fix is visual, not GNSS.
``header.frame_id`` is ``base_link``.

``/kse/pose`` (``geometry_msgs/msg/PoseWithCovarianceStamped``), one per initialised filter
step, REP-103: header.frame_id ``map`` (x east, y north, metres, the kse inertial frame), the
pose of ``base_link`` (x forward, y left, z up): position (x, y, 0), orientation the yaw theta
about z. The 6x6 covariance (x, y, z, roll, pitch, yaw; row-major) holds the filter's x, y, yaw
block and their cross terms; z, roll and pitch are unknown: ``UNKNOWN_VARIANCE`` on the
diagonal, no cross terms.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "FIX_TOPIC",
    "POSE_TOPIC",
    "UNKNOWN_VARIANCE",
    "pose_covariance",
    "storage_name",
    "write_rosbag",
]

FIX_TOPIC = "/kse/fix"
POSE_TOPIC = "/kse/pose"
UNKNOWN_VARIANCE = 1e6  # m^2 or rad^2: a quantity kse does not estimate
BAG_VERSION = 8


def _rosbags() -> Any:
    try:
        from rosbags.rosbag2 import Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ImportError(
            "writing a ROS 2 bag needs the optional package rosbags: pip install 'kse[ros]' "
            "(or pip install rosbags)"
        ) from None
    return Writer, get_typestore(Stores.ROS2_HUMBLE)


def _stamp(ts: Any, t: float) -> tuple[Any, int]:
    ns = int(round(t * 1e9))
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), ns


def _fix_msg(ts: Any, t: float, ll: np.ndarray, cov: np.ndarray, rejected: bool) -> Any:
    nav = ts.types["sensor_msgs/msg/NavSatFix"]
    st = ts.types["sensor_msgs/msg/NavSatStatus"]
    header = ts.types["std_msgs/msg/Header"]
    stamp, _ = _stamp(ts, t)
    c = np.zeros((3, 3))
    has = bool(np.all(np.isfinite(ll)))
    if has:
        c[:2, :2] = cov[:2, :2]
        c[2, 2] = UNKNOWN_VARIANCE
    ok = has and not rejected
    return nav(
        header=header(stamp=stamp, frame_id="base_link"),
        status=st(status=st.STATUS_FIX if ok else st.STATUS_NO_FIX, service=0),
        latitude=float(ll[0]) if has else float("nan"),
        longitude=float(ll[1]) if has else float("nan"),
        altitude=float("nan"),
        position_covariance=c.reshape(-1),
        position_covariance_type=nav.COVARIANCE_TYPE_KNOWN if has else nav.COVARIANCE_TYPE_UNKNOWN,
    )


def pose_covariance(cov: npt.ArrayLike) -> np.ndarray:
    """The (36,) row-major ROS pose covariance (x, y, z, roll, pitch, yaw) of a filter state
    covariance (>=3, >=3) over (x, y, theta, ...): x, y, yaw from it, the rest unknown."""
    p = np.asarray(cov, np.float64)
    out = np.zeros((6, 6))
    sel = [0, 1, 5]
    out[np.ix_(sel, sel)] = p[:3, :3]
    out[2, 2] = out[3, 3] = out[4, 4] = UNKNOWN_VARIANCE
    return out.reshape(-1)


def _pose_msg(ts: Any, t: float, state: np.ndarray, cov: np.ndarray) -> Any:
    g = ts.types
    stamp, _ = _stamp(ts, t)
    h = 0.5 * float(state[2])
    pose = g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=float(state[0]), y=float(state[1]), z=0.0),
        orientation=g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(h), w=np.cos(h)),
    )
    return g["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=g["std_msgs/msg/Header"](stamp=stamp, frame_id="map"),
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=pose_covariance(cov)),
    )


def _check(
    t: np.ndarray, states: np.ndarray, covs: np.ndarray, fix_latlon: np.ndarray | None
) -> None:
    n = len(t)
    if t.ndim != 1 or not np.all(np.isfinite(t)) or (n and t.min() < 0):
        raise ValueError("t: must be finite time stamps >= 0 s (a ROS time has no sign)")
    if states.shape[:1] != (n,) or states.ndim != 2 or states.shape[1] < 3:
        raise ValueError(f"states: must have shape ({n}, >=3), got {states.shape}")
    if covs.ndim != 3 or covs.shape[0] != n or min(covs.shape[1:]) < 3:
        raise ValueError(f"covs: must have shape ({n}, >=3, >=3), got {covs.shape}")
    if fix_latlon is not None and fix_latlon.shape != (n, 2):
        raise ValueError(f"fix_latlon: must have shape ({n}, 2), got {fix_latlon.shape}")


def storage_name(path: str | os.PathLike[str]) -> str:
    """The name of the bag's sqlite3 file, as ``ros2 bag record -o DIR`` names its first split:
    ``<DIR's basename>_0.db3``."""
    return f"{Path(os.path.abspath(path)).name}_0.db3"


def _target(path: Path) -> tuple[Path, Path]:
    """Refuse to replace a folder that is not a bag. Returns (a temporary sibling folder, the
    bag folder to write inside it): rosbags names the storage file after the folder it writes,
    so that folder is named ``<basename>_0`` (storage_name) and moved into place as ``path``;
    the bag's files carry their final names from the start (metadata.yaml and the metadata
    inside the .db3 list the same name)."""
    if path.exists() and (not path.is_dir() or not (path / "metadata.yaml").is_file()):
        if not path.is_dir() or any(path.iterdir()):
            raise ValueError(f"--rosbag {path}: exists and is not a ROS 2 bag: give a new folder")
    final = Path(os.path.abspath(path))
    if not final.name:
        raise ValueError(f"--rosbag {path}: give a folder to write the bag into, not /")
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp, tmp / Path(storage_name(final)).stem


def write_rosbag(
    path: str | os.PathLike[str],
    t: npt.ArrayLike,
    states: npt.ArrayLike,
    covs: npt.ArrayLike,
    initialized: npt.ArrayLike,
    rejected: npt.ArrayLike,
    fix_latlon: npt.ArrayLike | None = None,
    fix_covs_enu: npt.ArrayLike | None = None,
) -> Path:
    """Write the bag folder ``path`` (module doc): /kse/pose from the filter (t (N,), states
    (N, 5), covs (N, 5, 5), initialized (N,)), and /kse/fix where ``fix_latlon`` (N, 2; NaN rows:
    no fix) and ``fix_covs_enu`` (N, 2, 2) are given. Written into a temporary sibling folder
    and renamed into place (an existing bag there is replaced); the storage file is
    ``path/<basename>_0.db3`` (storage_name), as ``ros2 bag record`` names it."""
    writer_cls, ts = _rosbags()
    tt, s, p = (np.asarray(a, np.float64) for a in (t, states, covs))
    ll = None if fix_latlon is None else np.asarray(fix_latlon, np.float64)
    _check(tt, s, p, ll)
    ok, rej = np.asarray(initialized, bool), np.asarray(rejected, bool)
    fc = None if fix_covs_enu is None else np.asarray(fix_covs_enu, np.float64)
    path = Path(path)
    tmp, bag = _target(path)
    pose_t = "geometry_msgs/msg/PoseWithCovarianceStamped"
    try:
        with writer_cls(bag, version=BAG_VERSION) as w:
            c_pose = w.add_connection(POSE_TOPIC, pose_t, typestore=ts)
            c_fix = None
            if ll is not None and fc is not None:
                c_fix = w.add_connection(FIX_TOPIC, "sensor_msgs/msg/NavSatFix", typestore=ts)
            for i in range(len(tt)):
                ns = _stamp(ts, float(tt[i]))[1]
                if c_fix is not None:
                    assert ll is not None and fc is not None
                    m = _fix_msg(ts, float(tt[i]), ll[i], fc[i], bool(rej[i]))
                    w.write(c_fix, ns, ts.serialize_cdr(m, "sensor_msgs/msg/NavSatFix"))
                if ok[i]:
                    w.write(c_pose, ns, ts.serialize_cdr(_pose_msg(ts, tt[i], s[i], p[i]), pose_t))
        if path.exists():
            shutil.rmtree(path)
        os.replace(bag, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return path
