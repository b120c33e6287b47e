# SPDX-License-Identifier: Apache-2.0
"""Render the simulated world into images with exact label maps, for testing the image front
end without outside data.

Objects are drawn as boxes (flat-shaded faces, colour by prototype, so look-alike objects look
alike); every landmark is drawn as a small camera-facing square patch (``patch_m`` metres) whose
pattern of cells is a deterministic function of its appearance id, so that SIFT finds it again
in another image of the same landmark and confuses it with its look-alikes, as the simulator
intends. Hidden surfaces: a z-buffer in 1/depth (each face's 1/Z is affine in the pixel), faces
rasterised by ``cv2.fillConvexPoly`` inside their bounding box, polygons clipped at a near plane.
The label map holds the trainId of whatever is drawn at each pixel: sky 10 above the horizon,
road 0 for the ground, the object's / landmark's class elsewhere.

Conditions: ``sunny`` (sun shading, little noise); ``night`` (dark ambient, headlight fall-off
with depth, lit landmarks bright, sensor noise); ``snowy`` (white ground and roofs, landmarks
whose appearance changed under snow drawn with another pattern, haze, flakes, noise).
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from kse.sim.camera import Camera
from kse.sim.world import World

__all__ = ["Renderer", "render_traversals"]

_NEAR = 0.2
_SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
# box faces: (corner indices into the 8 vertices, outward normal as (right, front, up) weights)
_FACES = (
    ((0, 1, 5, 4), (0.0, -1.0, 0.0)),  # back  (b = -d/2)
    ((3, 2, 6, 7), (0.0, 1.0, 0.0)),  # front (b = +d/2)
    ((1, 2, 6, 5), (1.0, 0.0, 0.0)),  # right (a = +w/2)
    ((0, 3, 7, 4), (-1.0, 0.0, 0.0)),  # left  (a = -w/2)
    ((4, 5, 6, 7), (0.0, 0.0, 1.0)),  # top
)


@dataclass
class _Style:
    sky: tuple[int, int, int]
    ground: tuple[int, int, int]
    noise: float
    ambient: float
    headlight: float
    haze: float
    flakes: int


_STYLES = {
    "sunny": _Style((235, 206, 135), (105, 105, 110), 1.5, 1.0, 0.0, 0.0, 0),
    "night": _Style((25, 12, 10), (35, 35, 35), 5.0, 0.1, 0.6, 0.0, 0),
    "snowy": _Style((215, 215, 210), (228, 228, 232), 3.0, 0.95, 0.0, 0.2, 400),
}


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (n, 3) in camera coordinates to Z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Renders a World through its pinhole camera (intrinsics scaled to ``image_size``)."""

    def __init__(
        self,
        world: World,
        image_size: tuple[int, int] | None = None,
        patch_m: float = 0.55,
        cells: int = 4,
    ) -> None:
        cam = Camera.from_config(world.config.camera)
        if image_size is None:
            image_size = (cam.width, cam.height)
        w, h = int(image_size[0]), int(image_size[1])
        if w < 16 or h < 16:
            raise ValueError(f"image_size must be at least 16x16, got {image_size}")
        sx, sy = w / cam.width, h / cam.height
        self.world = world
        self.width, self.height = w, h
        self.fx, self.fy = cam.fx * sx, cam.fy * sy
        self.cx, self.cy = (cam.cx + 0.5) * sx - 0.5, (cam.cy + 0.5) * sy - 0.5
        self.cam = cam
        self.patch_m = float(patch_m)
        self.cells = int(cells)
        self.max_depth = cam.max_depth_m
        self._patterns: dict[int, np.ndarray] = {}
        self._obj_colour = world.colour(world.obj_proto).astype(np.float32)[:, ::-1]  # BGR
        # world-frame box vertices (O, 8, 3) and face normals (O, 5, 3)
        c, (wd, dp, ht), yaw = world.obj_center, world.obj_size.T, world.obj_yaw
        r = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)
        f = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
        up = np.array([0.0, 0.0, 1.0])
        verts = []
        for zz in (0.0, 1.0):
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                verts.append(
                    c
                    + (a * wd / 2)[:, None] * r
                    + (b * dp / 2)[:, None] * f
                    + (zz * ht)[:, None] * up
                )
        self._verts = np.stack(verts, 1)
        self._normals = np.stack(
            [n[0] * r + n[1] * f + n[2] * up for _, n in _FACES], 1
        )  # (O, 5, 3)
        self._radius = 0.5 * np.linalg.norm(world.obj_size, axis=1)

    # -- camera ---------------------------------------------------------------------------
    def _to_cam(self, p: np.ndarray, xy: np.ndarray, heading: float) -> np.ndarray:
        return self.cam.to_camera(p.reshape(-1, 3), np.asarray(xy, np.float64), heading)

    def _dir_to_cam(self, d: np.ndarray, heading: float) -> np.ndarray:
        zero = self._to_cam(np.zeros((1, 3)), np.zeros(2), heading)
        return self._to_cam(d.reshape(-1, 3), np.zeros(2), heading) - zero

    def pattern(self, appearance: int) -> np.ndarray:
        """The (cells, cells, 3) uint8 BGR pattern of an appearance id (deterministic)."""
        p = self._patterns.get(appearance)
        if p is None:
            rng = np.random.default_rng([int(appearance), 7919, self.world.config.seed])
            v = rng.choice(np.array([20.0, 90.0, 170.0, 245.0]), (self.cells, self.cells))
            tint = rng.uniform(0.6, 1.0, 3)
            p = np.clip(v[:, :, None] * tint[None, None], 0, 255).astype(np.uint8)
            p[0, 0] = 250 - p[0, 0] // 3  # an orientation cue
            self._patterns[appearance] = p
        return p

    # -- rendering ------------------------------------------------------------------------
    def render(
        self,
        xy: np.ndarray,
        heading: float,
        condition: str = "sunny",
        traversal: int = -1,
        seed: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Image (H, W, 3) uint8 BGR and label map (H, W) uint8 trainIds seen from a car at
        ``xy`` (ENU metres) with ``heading`` (CCW from east). Objects and landmarks of other
        traversals (dynamic ones) are left out; static ones (-1) are always drawn."""
        if condition not in _STYLES:
            raise ValueError(f"condition must be one of {sorted(_STYLES)}, got {condition!r}")
        st = _STYLES[condition]
        xy = np.asarray(xy, np.float64).reshape(2)
        heading = float(heading)
        img, lab, zbuf, obj = self._ground_and_sky(st)
        self._boxes(img, lab, zbuf, obj, xy, heading, condition, traversal)
        self._patches(img, lab, zbuf, obj, xy, heading, condition, traversal)
        return self._finish(img, st, seed), lab

    def _ground_and_sky(self, st: _Style) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The empty scene, only the ground plane and the sky: image (float BGR), label map,
        depth buffer (1/Z, 0 = infinitely far) and object map (-1 = no object)."""
        w, h = self.width, self.height
        img = np.empty((h, w, 3), np.float32)
        lab = np.empty((h, w), np.uint8)
        zbuf = np.zeros((h, w), np.float32)  # 1/Z, 0 = infinitely far
        obj = np.full((h, w), -1, np.int32)
        # ground 1/Z = (cos p (v - cy)/fy + sin p) / h_cam (camera frame)
        p = self.cam.pitch
        vv = np.arange(h, dtype=np.float64)
        g = (np.cos(p) * (vv - self.cy) / self.fy + np.sin(p)) / self.cam.height_m
        ground = g > 0
        img[:] = np.asarray(st.sky, np.float32)
        lab[:] = 10
        img[ground] = np.asarray(st.ground, np.float32)
        lab[ground] = 0
        zbuf[ground] = g[ground].astype(np.float32)[:, None]
        return img, lab, zbuf, obj

    def _boxes_in_view(self, xy: np.ndarray, heading: float, traversal: int) -> np.ndarray:
        """Indices of the objects drawn from this pose: static or of this traversal, within
        range, and not wholly behind the camera."""
        wd = self.world
        visible_obj = (wd.obj_traversal == -1) | (wd.obj_traversal == traversal)
        d2 = ((wd.obj_center[:, :2] - xy) ** 2).sum(1)
        near = visible_obj & (d2 < (self.max_depth + self._radius) ** 2)
        ids = np.flatnonzero(near)
        zc = self._to_cam(wd.obj_center[ids], xy, heading)[:, 2]
        return ids[zc > -self._radius[ids]]

    def _face_colours(
        self, ids: np.ndarray, polys: np.ndarray, normals_w: np.ndarray, condition: str
    ) -> np.ndarray:
        """(n, 5, 3) float BGR colour of each face of objects ids: sun-shaded, or lit by the
        headlights at night (polys: the faces in camera coordinates); snow on top when snowy."""
        if condition == "night":
            stn = _STYLES["night"]
            shade = stn.ambient + stn.headlight * np.exp(-polys[..., 2].mean(2) / 10.0)
        else:
            shade = 0.55 + 0.45 * np.maximum(0.0, normals_w @ _SUN)
        cols = self._obj_colour[ids][:, None, :] * shade[..., None]  # (n, 5, 3)
        if condition == "snowy":
            cols[:, 4] = (236.0, 236.0, 240.0)
        return cols

    def _boxes(
        self,
        img: np.ndarray,
        lab: np.ndarray,
        zbuf: np.ndarray,
        obj: np.ndarray,
        xy: np.ndarray,
        heading: float,
        condition: str,
        traversal: int,
    ) -> None:
        """Draw the faces of the object boxes in view that face the camera (flat objects: only
        their top), clipped to the near plane, into the scene buffers."""
        wd = self.world
        ids = self._boxes_in_view(xy, heading, traversal)
        n_o = len(ids)
        if not n_o:
            return
        cam_pos = np.array([xy[0], xy[1], self.cam.height_m])
        verts = self._to_cam(self._verts[ids], xy, heading).reshape(n_o, 8, 3)
        normals_w = self._normals[ids]  # (n, 5, 3)
        normals = self._dir_to_cam(normals_w, heading).reshape(n_o, 5, 3)
        quad = np.array([f[0] for f in _FACES])  # (5, 4)
        centre_w = self._verts[ids][:, quad].mean(2)  # (n, 5, 3)
        front = np.einsum("nfk,nfk->nf", centre_w - cam_pos, normals_w) < 0
        flat = wd.obj_size[ids, 2] < 0.3
        front[flat, :4] = False  # flat things: only their top
        polys = verts[:, quad]  # (n, 5, 4, 3)
        front &= polys[..., 2].max(2) >= _NEAR
        cols = self._face_colours(ids, polys, normals_w, condition)
        for oi, k in zip(*np.nonzero(front), strict=True):
            poly = polys[oi, k]
            if poly[:, 2].min() < _NEAR:
                poly = _clip_near(poly, _NEAR)
                if len(poly) < 3:
                    continue
            self._fill_face(img, lab, zbuf, obj, poly, normals[oi, k], cols[oi, k], int(ids[oi]))

    def _fill_face(
        self,
        img: np.ndarray,
        lab: np.ndarray,
        zbuf: np.ndarray,
        obj: np.ndarray,
        poly: np.ndarray,
        n: np.ndarray,
        colour: np.ndarray,
        o: int,
    ) -> None:
        """Rasterise one planar face of object o (poly: its (k, 3) corners in camera
        coordinates, in front of the near plane; n: its normal): where it is nearer than the
        depth buffer, write its colour, its object's class, its 1/Z and o."""
        w, h = self.width, self.height
        dd = float(n @ poly[0])
        if abs(dd) < 1e-9:
            return
        u = self.fx * poly[:, 0] / poly[:, 2] + self.cx
        v = self.fy * poly[:, 1] / poly[:, 2] + self.cy
        x0, x1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())), w - 1)
        y0, y1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())), h - 1)
        if x1 < x0 or y1 < y0:
            return
        pts = np.round(np.clip(np.stack([u - x0, v - y0], 1), -1e5, 1e5) * 16).astype(np.int32)
        mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
        cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=4)
        uu = np.arange(x0, x1 + 1, dtype=np.float32)
        vf = np.arange(y0, y1 + 1, dtype=np.float32)
        zi = (
            n[0] * (uu[None, :] - self.cx) / self.fx
            + n[1] * (vf[:, None] - self.cy) / self.fy
            + n[2]
        ) / dd
        sub = zbuf[y0 : y1 + 1, x0 : x1 + 1]
        m = (mask > 0) & (zi > sub)
        if not m.any():
            return
        sub[m] = zi[m]
        img[y0 : y1 + 1, x0 : x1 + 1][m] = colour
        lab[y0 : y1 + 1, x0 : x1 + 1][m] = self.world.obj_class[o]
        obj[y0 : y1 + 1, x0 : x1 + 1][m] = o

    def _patches(
        self,
        img: np.ndarray,
        lab: np.ndarray,
        zbuf: np.ndarray,
        obj: np.ndarray,
        xy: np.ndarray,
        heading: float,
        condition: str,
        traversal: int,
    ) -> None:
        wd = self.world
        w, h = self.width, self.height
        lm_trav = wd.obj_traversal[wd.object_index]
        keep = (lm_trav == -1) | (lm_trav == traversal)
        d2 = ((wd.positions[:, :2] - xy) ** 2).sum(1)
        keep &= d2 < self.max_depth**2
        ids = np.flatnonzero(keep)
        pc = self._to_cam(wd.positions[ids], xy, heading)
        ok = pc[:, 2] > max(_NEAR, self.cam.min_depth_m)
        ids, pc = ids[ok], pc[ok]
        order = np.argsort(-pc[:, 2])
        changed = wd.changed.get(condition)
        night = _STYLES["night"]
        for j in order:
            lm = int(ids[j])
            x, y, z = pc[j]
            r = 0.5 * self.patch_m * self.fx / z
            if r < 1.5:
                continue
            u = self.fx * x / z + self.cx
            v = self.fy * y / z + self.cy
            x0, x1 = int(round(u - r)), int(round(u + r))
            y0, y1 = int(round(v - r)), int(round(v + r))
            if x1 < 0 or y1 < 0 or x0 >= w or y0 >= h or x1 <= x0 or y1 <= y0:
                continue
            own = int(wd.object_index[lm])
            zi = np.float32(1.0 / z)
            ui, vi = int(np.clip(round(u), 0, w - 1)), int(np.clip(round(v), 0, h - 1))
            if zbuf[vi, ui] > zi * 1.02 and obj[vi, ui] != own:
                continue  # the landmark's centre is hidden by another object
            app = int(wd.appearance[lm])
            if changed is not None and changed[lm]:
                app = app + 7 * int(wd.n_appearance) + 3
            tex = cv2.resize(
                self.pattern(app), (x1 - x0 + 1, y1 - y0 + 1), interpolation=cv2.INTER_NEAREST
            ).astype(np.float32)
            if condition == "night":
                tex *= 1.0 if wd.lit[lm] else night.ambient + night.headlight * np.exp(-z / 10.0)
            cx0, cy0 = max(x0, 0), max(y0, 0)
            cx1, cy1 = min(x1, w - 1), min(y1, h - 1)
            tex = tex[cy0 - y0 : cy1 - y0 + 1, cx0 - x0 : cx1 - x0 + 1]
            zs = zbuf[cy0 : cy1 + 1, cx0 : cx1 + 1]
            os_ = obj[cy0 : cy1 + 1, cx0 : cx1 + 1]
            m = (zs <= zi * 1.02) | (os_ == own)
            img[cy0 : cy1 + 1, cx0 : cx1 + 1][m] = tex[m]
            lab[cy0 : cy1 + 1, cx0 : cx1 + 1][m] = wd.classes[lm]
            zs[m] = np.maximum(zs[m], zi)
            os_[m] = own

    def _finish(self, img: np.ndarray, st: _Style, seed: int) -> np.ndarray:
        rng = np.random.default_rng([seed, 104729])
        if st.haze > 0:
            img = (1 - st.haze) * img + st.haze * 235.0
        if st.flakes:
            n = st.flakes * self.width * self.height // (960 * 600)
            us = rng.integers(0, self.width, n)
            vs = rng.integers(0, self.height, n)
            img[vs, us] = 250.0
        if st.noise > 0:
            img = img + np.float32(st.noise) * rng.standard_normal(img.shape, dtype=np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_traversals(
    world: World,
    out_dir: str | os.PathLike[str],
    names: list[str] | None = None,
    frames: dict[str, np.ndarray] | None = None,
    image_size: tuple[int, int] | None = (480, 300),
    progress: bool = True,
    image_format: str = "png",
    jpeg_quality: int = 95,
) -> Path:
    """Render traversals of the world into ``out_dir``: ``images/<traversal>/<frame>.png``,
    trainId PNGs ``labels/images/<traversal>/<frame>.png`` (the label folder mirrors the image
    root, as :class:`kse.frontend.semantics.PngLabels` expects) and ``manifest.csv`` (x, y = the
    GPS label for references, the true position for queries; heading; role; condition).
    ``frames`` selects frame indices per traversal (default all). ``image_format``: ``png``
    (lossless, the default) or ``jpg`` (``jpeg_quality``, as a camera stores its photos; the
    label maps stay PNG). Returns the manifest path."""
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must lie in [1, 100], got {jpeg_quality}")
    out = Path(out_dir)
    renderer = Renderer(world, image_size=image_size)
    names = names if names is not None else [t.name for t in world.traversals]
    rows = []
    for name in names:
        plan = world.traversal(name)
        sel = np.arange(len(plan.t)) if frames is None or name not in frames else frames[name]
        (out / "images" / name).mkdir(parents=True, exist_ok=True)
        (out / "labels" / "images" / name).mkdir(parents=True, exist_ok=True)
        pos = plan.gps_xy if plan.role == "reference" and plan.gps_xy is not None else plan.xy
        for i in tqdm(sel, desc=f"render {name}", disable=not progress):
            i = int(i)
            img, lab = renderer.render(
                plan.xy[i],
                plan.heading[i],
                plan.condition,
                plan.index,
                seed=plan.index * 100003 + i,
            )
            rel = f"images/{name}/{i:06d}.{image_format}"
            params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpg" else []
            cv2.imwrite(str(out / rel), img, params)
            cv2.imwrite(str(out / "labels" / f"images/{name}/{i:06d}.png"), lab)
            rows.append(
                [
                    rel,
                    repr(float(plan.t[i])),
                    repr(float(pos[i, 0])),
                    repr(float(pos[i, 1])),
                    repr(float(plan.heading[i])),
                    name,
                    plan.condition,
                    plan.role,
                ]
            )
    mf = out / "manifest.csv"
    with mf.open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["path", "timestamp", "x", "y", "heading", "traversal", "condition", "role"])
        wr.writerows(rows)
    return mf
