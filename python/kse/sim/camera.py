# SPDX-License-Identifier: Apache-2.0
"""Forward-looking pinhole camera mounted on the car (docs/design.md conventions).

Car frame: x lateral right, y forward, z up; a car-frame vector (ex, ey) is
ex·(sin θ, −cos θ) + ey·(cos θ, sin θ) in ENU. Camera frame (OpenCV): X right, Y down,
Z forward; with pitch p (positive looks down) Y' = cos p·Y − sin p·Z, Z' = sin p·Y + cos p·Z.
Pixels: u = fx X/Z + cx, v = fy Y/Z + cy, origin at the top-left pixel centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kse.sim.config import CameraConfig


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and mounting; vectorised projection at per-point poses."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    height_m: float
    pitch: float  # radians, positive looks down
    min_depth_m: float
    max_depth_m: float

    @classmethod
    def from_config(cls, c: CameraConfig) -> Camera:
        w, h = int(c.image_size[0]), int(c.image_size[1])
        return cls(
            width=w,
            height=h,
            fx=float(c.fx),
            fy=float(c.fy),
            cx=float(c.cx) if c.cx is not None else (w - 1) / 2.0,
            cy=float(c.cy) if c.cy is not None else (h - 1) / 2.0,
            height_m=float(c.height_m),
            pitch=float(np.deg2rad(c.pitch_deg)),
            min_depth_m=float(c.min_depth_m),
            max_depth_m=float(c.max_depth_m),
        )

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_camera(
        self, points: np.ndarray, cam_xy: np.ndarray, heading: np.ndarray | float
    ) -> np.ndarray:
        """World points (M,3) seen from car poses (M,2)/(M,) (or one pose) -> camera XYZ (M,3)."""
        p = np.asarray(points, np.float64)
        d = p[:, :2] - np.asarray(cam_xy, np.float64)
        s, c = np.sin(heading), np.cos(heading)
        x_car = d[:, 0] * s - d[:, 1] * c
        y_car = d[:, 0] * c + d[:, 1] * s
        y_cam = -(p[:, 2] - self.height_m)
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        return np.stack([x_car, cp * y_cam - sp * y_car, sp * y_cam + cp * y_car], axis=1)

    def project(
        self, points: np.ndarray, cam_xy: np.ndarray, heading: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project world points; returns (uv (M,2), depth Z (M,), visible (M,) bool).

        Visible: min_depth < Z < max_depth and the pixel lies in [0, W-1] x [0, H-1]."""
        xyz = self.to_camera(points, cam_xy, heading)
        z = xyz[:, 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        u = self.fx * xyz[:, 0] / zs + self.cx
        v = self.fy * xyz[:, 1] / zs + self.cy
        vis = (
            (z > self.min_depth_m)
            & (z < self.max_depth_m)
            & (u >= 0)
            & (u <= self.width - 1)
            & (v >= 0)
            & (v <= self.height - 1)
        )
        return np.stack([u, v], axis=1), z, vis

    def ground_point(self, uv: np.ndarray, cam_xy: np.ndarray, heading: float) -> np.ndarray:
        """Back-project pixels (M,2) onto the ground plane z = 0 -> world points (M,3).

        The inverse of ``project`` for ground points; pixels above the horizon give NaN."""
        uv = np.asarray(uv, np.float64)
        xn = (uv[:, 0] - self.cx) / self.fx
        yn = (uv[:, 1] - self.cy) / self.fy
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        # ray in the unpitched camera frame (X right, Y down, Z forward)
        ry = cp * yn + sp
        rz = -sp * yn + cp
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.where(ry > 1e-12, self.height_m / ry, np.nan)
        x_car, y_car = lam * xn, lam * rz
        s, c = np.sin(heading), np.cos(heading)
        xy = np.asarray(cam_xy, np.float64) + np.stack(
            [x_car * s + y_car * c, -x_car * c + y_car * s], axis=1
        )
        return np.column_stack([xy, np.zeros(len(uv))])
