# SPDX-License-Identifier: Apache-2.0
"""The simulated world: a typed route, classed 3-D objects with keypoint landmarks, and the
traversal plans (poses, times, conditions). See docs/simulator.md ("World API") — stable.

Objects are boxes: ``obj_center`` is the centre of the box's base (z = 0 for things on the
ground), ``obj_size`` = (width across its face, depth, height), ``obj_yaw`` the direction its
front face looks (CCW from east). A point in the object frame (a right, b front, z up) is
``center + a·(sin yaw, −cos yaw, 0) + b·(cos yaw, sin yaw, 0) + (0, 0, z)``.
Objects with the same ``obj_proto`` look identical (aliasing); landmarks with the same
``appearance`` have the same descriptor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from kse.sim.config import CLASS_ID, STRETCH_TYPES, SimConfig, TraversalsConfig

C = CLASS_ID


@dataclass
class TraversalPlan:
    """One drive through the world: where the car was, when, under which condition."""

    name: str
    role: str  # "reference" | "query"
    condition: str
    split: str  # "db" | "train" | "eval" | "val"
    index: int  # position in World.traversals (objects with obj_traversal == index belong to it)
    s: np.ndarray  # (N,) arc length along the route
    lateral: np.ndarray  # (N,) lateral offset, positive to the right of the route heading
    t: np.ndarray  # (N,) seconds
    xy: np.ndarray  # (N, 2) ground-truth camera position (ENU)
    heading: np.ndarray  # (N,) ground-truth heading (CCW from east)
    speed: np.ndarray  # (N,) m/s at the frame
    gps_xy: np.ndarray | None = None  # (N, 2) noisy GPS label (references)


@dataclass
class World:
    """Route, objects, landmarks and traversal plans. All arrays numpy, ENU metres."""

    config: SimConfig
    # route centre line on an arc-length grid
    route_s: np.ndarray  # (G,)
    route_xy: np.ndarray  # (G, 2)
    route_heading: np.ndarray  # (G,) unwrapped
    route_kappa: np.ndarray  # (G,) curvature 1/m
    route_stretch: np.ndarray  # (G,) int index into STRETCH_TYPES
    stretches: list[tuple[float, float, str]]  # (s_start, s_end, type)
    # objects (O,)
    obj_center: np.ndarray  # (O, 3)
    obj_size: np.ndarray  # (O, 3) width, depth, height
    obj_yaw: np.ndarray  # (O,)
    obj_class: np.ndarray  # (O,) uint8 trainId
    obj_proto: np.ndarray  # (O,) int64 prototype (same -> looks the same)
    obj_traversal: np.ndarray  # (O,) int32, -1 = static (in every traversal)
    obj_s: np.ndarray  # (O,) arc length of the object's anchor
    # landmarks (L,) = keypoint sources on the objects
    positions: np.ndarray  # (L, 3)
    classes: np.ndarray  # (L,) uint8
    appearance: np.ndarray  # (L,) int64 appearance id (same id = same descriptor)
    object_index: np.ndarray  # (L,) int64 into the obj_* arrays
    dynamic: np.ndarray  # (L,) bool (class 11..18 or per-traversal object)
    lit: np.ndarray  # (L,) bool: emits or reflects light (visible at night)
    lm_traversal: np.ndarray  # (L,) int32 copy of obj_traversal
    # appearance changed under a condition (snow cover...): condition -> (L,) bool
    changed: dict[str, np.ndarray]
    # salient (detectable) under a condition, drawn once: condition -> (L,) bool
    salient: dict[str, np.ndarray]
    n_appearance: int  # appearance ids are < n_appearance (variants add multiples of it)
    traversals: list[TraversalPlan] = field(default_factory=list)
    _tree: Any = None

    @property
    def length_m(self) -> float:
        return float(self.route_s[-1])

    def stretch_at(self, s: np.ndarray) -> np.ndarray:
        """Stretch type index (into STRETCH_TYPES) at arc lengths s."""
        i = np.clip(np.rint(np.asarray(s) / self.config.route.grid_m), 0, len(self.route_s) - 1)
        return np.asarray(self.route_stretch[i.astype(np.int64)])

    def pose_at(
        self, s: np.ndarray | float, lateral: np.ndarray | float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Position (…, 2) and route heading (…) at arc length s, offset laterally (m, right+)."""
        s = np.asarray(s, np.float64)
        x = np.interp(s, self.route_s, self.route_xy[:, 0])
        y = np.interp(s, self.route_s, self.route_xy[:, 1])
        th = np.interp(s, self.route_s, self.route_heading)
        lat = np.asarray(lateral, np.float64)
        xy = np.stack([x + lat * np.sin(th), y - lat * np.cos(th)], axis=-1)
        return xy, th

    def object_frame(self, i: int) -> np.ndarray:
        """The 4 base corners (4, 3) of object i's box, for rendering / tests."""
        w, d, _ = self.obj_size[i]
        yaw = self.obj_yaw[i]
        r = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        c = self.obj_center[i]
        return np.array(
            [c + a * w / 2 * r + b * d / 2 * f for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        )

    def colour(self, appearance_or_proto: np.ndarray) -> np.ndarray:
        """A deterministic RGB colour (…, 3) uint8 for an appearance or prototype id."""
        a = np.asarray(appearance_or_proto, np.uint64)
        h = (a * np.uint64(2654435761) + np.uint64(self.config.seed)) % np.uint64(2**24)
        return np.stack(
            [(h >> np.uint64(16)) & 255, (h >> np.uint64(8)) & 255, h & 255], -1
        ).astype(np.uint8)

    def tree(self) -> cKDTree:
        """KD-tree over the landmarks' ground positions."""
        if self._tree is None:
            self._tree = cKDTree(self.positions[:, :2])
        return self._tree

    def traversal(self, name: str) -> TraversalPlan:
        """The traversal plan of that name (same as ``plan``)."""
        return self.plan(name)

    def plan(self, name: str) -> TraversalPlan:
        """The traversal plan of that name."""
        for tr in self.traversals:
            if tr.name == name:
                return tr
        raise ValueError(f"traversal {name!r} is not in this world")


# ----------------------------------------------------------------------------------------------
# construction


class _Builder:
    """Accumulates prototypes, objects and landmarks."""

    def __init__(self, world_rng: np.random.Generator) -> None:
        self.rng = world_rng
        self.n_app = 0
        self.protos: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # offsets, apps, lit
        self.proto_size: list[np.ndarray] = []
        self.objs: dict[str, list[Any]] = {
            k: [] for k in ("center", "size", "yaw", "cls", "proto", "trav", "s")
        }
        self.lms: dict[str, list[np.ndarray]] = {
            k: [] for k in ("pos", "cls", "app", "obj", "lit", "trav")
        }

    def proto(
        self, offsets: npt.ArrayLike, size: npt.ArrayLike, lit: npt.ArrayLike | None = None
    ) -> int:
        """Register a prototype: keypoint offsets (k,3) in the object frame (a, b, z)."""
        offsets = np.asarray(offsets, np.float64)
        k = len(offsets)
        apps = np.arange(self.n_app, self.n_app + k, dtype=np.int64)
        self.n_app += k
        lit_a = np.zeros(k, bool) if lit is None else np.asarray(lit, bool)
        self.protos.append((np.asarray(offsets, np.float64), apps, lit_a))
        self.proto_size.append(np.asarray(size, np.float64))
        return len(self.protos) - 1

    def place(
        self,
        proto: np.ndarray,
        center: np.ndarray,
        yaw: np.ndarray,
        cls: int,
        s: np.ndarray,
        trav: int = -1,
        lit_override: bool | None = None,
    ) -> None:
        """Place instances of prototypes (vectorised over instances)."""
        proto = np.asarray(proto, np.int64)
        if proto.size == 0:
            return
        o0 = sum(len(v) for v in self.objs["cls"])
        n = len(proto)
        self.objs["center"].append(np.asarray(center, np.float64).reshape(n, 3))
        self.objs["size"].append(np.array([self.proto_size[p] for p in proto]).reshape(n, 3))
        self.objs["yaw"].append(np.asarray(yaw, np.float64).reshape(n))
        self.objs["cls"].append(np.full(n, cls, np.uint8))
        self.objs["proto"].append(proto)
        self.objs["trav"].append(np.full(n, trav, np.int32))
        self.objs["s"].append(np.asarray(s, np.float64).reshape(n))
        counts = np.array([len(self.protos[p][0]) for p in proto])
        off = np.concatenate([self.protos[p][0] for p in proto])
        apps = np.concatenate([self.protos[p][1] for p in proto])
        lit = np.concatenate([self.protos[p][2] for p in proto])
        if lit_override is not None:
            lit = np.full(len(lit), lit_override)
        oi = np.repeat(np.arange(n), counts)
        c = np.asarray(center, np.float64).reshape(n, 3)[oi]
        yw = np.asarray(yaw, np.float64).reshape(n)[oi]
        r = np.stack([np.sin(yw), -np.cos(yw)], 1)
        f = np.stack([np.cos(yw), np.sin(yw)], 1)
        pos = c.copy()
        pos[:, :2] += off[:, :1] * r + off[:, 1:2] * f
        pos[:, 2] += off[:, 2]
        self.lms["pos"].append(pos)
        self.lms["cls"].append(np.full(len(pos), cls, np.uint8))
        self.lms["app"].append(apps)
        self.lms["obj"].append(oi + o0)
        self.lms["lit"].append(lit)
        self.lms["trav"].append(np.full(len(pos), trav, np.int32))


def _u(rng: np.random.Generator, lohi: list[float]) -> float:
    return float(rng.uniform(lohi[0], lohi[1]))


def _route(cfg: SimConfig, rng: np.random.Generator) -> dict[str, Any]:
    r = cfg.route
    stretches: list[tuple[float, float, str]] = []
    s0, k = 0.0, 0
    while s0 < r.length_m - 1e-9:
        typ = r.pattern[k % len(r.pattern)]
        lo, hi = r.stretch_length_m[typ]
        ln = min(float(rng.uniform(lo, hi)), r.length_m - s0)
        stretches.append((s0, s0 + ln, typ))
        s0 += ln
        k += 1
    g = r.grid_m
    s = np.arange(0.0, r.length_m + 0.5 * g, g)
    s[-1] = min(s[-1], r.length_m) if len(s) > 1 else s[-1]
    stretch = np.zeros(len(s), np.int64)
    kappa = np.zeros(len(s))
    for a, b, typ in stretches:
        m = (s >= a) & (s <= b)
        stretch[m] = STRETCH_TYPES.index(typ)
        pos = a + rng.uniform(20, 60)
        while pos < b - 30:
            ang = np.deg2rad(_u(rng, r.turn_angle_deg[typ])) * rng.choice([-1, 1])
            rad = _u(rng, r.turn_radius_m[typ])
            ln = rad * abs(ang)
            kappa[(s >= pos) & (s < pos + ln)] += np.sign(ang) / rad
            pos += ln + max(40.0, rng.exponential(r.turn_spacing_m[typ]))
    kappa = gaussian_filter1d(kappa, sigma=3.0 / g, mode="nearest")
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    heading += rng.uniform(-np.pi, np.pi)
    mid = 0.5 * (heading[1:] + heading[:-1])
    xy = np.zeros((len(s), 2))
    xy[1:, 0] = np.cumsum(np.cos(mid) * np.diff(s))
    xy[1:, 1] = np.cumsum(np.sin(mid) * np.diff(s))
    return {
        "s": s,
        "xy": xy,
        "heading": heading,
        "kappa": kappa,
        "stretch": stretch,
        "st": stretches,
    }


def _along(a: float, b: float, spacing: float, rng: np.random.Generator, jitter: float = 0.3):
    if spacing <= 0 or b - a <= 0:
        return np.zeros(0)
    x = np.arange(a + rng.uniform(0, spacing), b, spacing)
    return np.clip(x + rng.uniform(-jitter, jitter, len(x)) * spacing, a, b)


class _Placer:
    """Places prototypes by arc length s and lateral offset along the route."""

    def __init__(
        self, b: _Builder, s_grid: np.ndarray, xy_grid: np.ndarray, th_grid: np.ndarray
    ) -> None:
        self.b = b
        self.s_grid, self.xy_grid, self.th_grid = s_grid, xy_grid, th_grid

    def pose(self, s: np.ndarray, lat: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        x = np.interp(s, self.s_grid, self.xy_grid[:, 0])
        y = np.interp(s, self.s_grid, self.xy_grid[:, 1])
        th = np.interp(s, self.s_grid, self.th_grid)
        lat = np.asarray(lat, np.float64)
        return np.stack([x + lat * np.sin(th), y - lat * np.cos(th)], -1), th

    def put(self, proto, s, lat, cls, z=0.0, trav=-1, face_road=True, lit=None):  # type: ignore[no-untyped-def]
        s = np.asarray(s, np.float64)
        lat = np.broadcast_to(np.asarray(lat, np.float64), s.shape)
        xy, th = self.pose(s, lat)
        # face the road: right side (lat > 0) looks left of the heading (+90°) and vice versa
        yaw = np.where(lat > 0, th + np.pi / 2, th - np.pi / 2) if face_road else th
        center = np.column_stack([xy, np.broadcast_to(z, s.shape)])
        self.b.place(np.asarray(proto), center, yaw, cls, s, trav, lit)

    def blob(
        self, rng: np.random.Generator, n: int, r: float, zc: float, size: tuple[float, ...]
    ) -> int:
        off = np.column_stack(
            [rng.normal(0, r, n), rng.normal(0, r, n), zc + rng.normal(0, r / 2, n)]
        )
        off[:, 2] = np.maximum(off[:, 2], 0.0)
        return self.b.proto(off, size)


def _prototype_pools(pl: _Placer, rng: np.random.Generator, lc: Any) -> dict[str, Any]:
    """The prototype pools of every object kind (in this order: the random stream)."""

    def facade_proto(typ: str) -> int:
        w = _u(rng, lc.facade_width_m)
        h = _u(rng, lc.facade_height_m[typ])
        n = max(4, int(rng.poisson(lc.facade_keypoints_per_100m2 * w * h / 100)))
        off = np.column_stack(
            [rng.uniform(-w / 2, w / 2, n), np.full(n, 5.0), rng.uniform(0.5, h, n)]
        )
        return pl.b.proto(off, (w, 10.0, h), rng.random(n) < lc.lit_window_fraction)

    facade_pool = {t: [facade_proto(t) for _ in range(lc.facade_prototypes)] for t in STRETCH_TYPES}
    lamp_pool = [
        pl.b.proto(
            [[0, 0, 0.3], [0, 0, 3.0], [0, -0.8, 8.0]], (0.3, 0.3, 8.5), [False, False, True]
        )
        for _ in range(lc.lamp_prototypes)
    ]
    sign_pool = [
        pl.b.proto([[-0.3, 0, 2.0], [0.3, 0, 2.0], [0, 0, 2.6]], (0.8, 0.1, 2.8), [True] * 3)
        for _ in range(lc.sign_prototypes)
    ]
    tl_proto = pl.b.proto(
        [[0, 0, 4.6], [0, 0, 5.0], [0, 0, 5.4], [0, 0, 0.5]], (0.4, 0.4, 5.8), [1, 1, 1, 0]
    )

    tree_pool = [pl.blob(rng, 6, 1.5, 4.5, (4.0, 4.0, 7.0)) for _ in range(lc.tree_prototypes)]
    terrain_pool = [
        pl.blob(rng, 2, 0.8, 0.0, (2.0, 2.0, 0.2)) for _ in range(lc.terrain_prototypes)
    ]
    fence_pool = [
        pl.b.proto(
            np.column_stack([np.linspace(-4, 4, 4), np.zeros(4), rng.uniform(0.4, 1.1, 4)]),
            (9, 0.2, 1.2),
        )
        for _ in range(lc.fence_prototypes)
    ]
    sidewalk_pool = [
        pl.blob(rng, 1, 0.3, 0.0, (1.0, 1.0, 0.05)) for _ in range(lc.sidewalk_prototypes)
    ]
    dash_pool = [
        pl.b.proto(
            [[0, -lc.dash_length_m / 2, 0], [0, lc.dash_length_m / 2, 0]],
            (0.15, lc.dash_length_m, 0.01),
        )
        for _ in range(lc.dash_prototypes)
    ]
    patch_pool = [
        pl.blob(rng, 2, 0.4, 0.0, (1.0, 1.0, 0.02)) for _ in range(lc.road_patch_prototypes)
    ]
    car_off = np.array(
        [[-0.7, 2.25, 0.7], [0.7, 2.25, 0.7], [-0.7, -2.25, 0.8], [0.7, -2.25, 0.8],
         [-0.9, 1.4, 0.3], [0.9, -1.4, 0.3], [-0.6, 0.3, 1.45], [0.6, -0.8, 1.45]]
    )  # fmt: skip
    car_lit = np.array([1, 1, 1, 1, 0, 0, 0, 0], bool)
    # car frame for a car: a across, b along its length (front); lights at the ends
    car_models = [pl.b.proto(car_off, (1.8, 4.5, 1.5), car_lit) for _ in range(lc.car_models)]

    return {
        "facade_pool": facade_pool,
        "lamp_pool": lamp_pool,
        "sign_pool": sign_pool,
        "tl_proto": tl_proto,
        "tree_pool": tree_pool,
        "terrain_pool": terrain_pool,
        "fence_pool": fence_pool,
        "sidewalk_pool": sidewalk_pool,
        "dash_pool": dash_pool,
        "patch_pool": patch_pool,
        "car_models": car_models,
    }


def _place_static(
    pl: _Placer, rt: dict[str, Any], pools: dict[str, Any], rng: np.random.Generator, cfg: SimConfig
) -> None:
    """Façades, poles, vegetation, signs, lights, lane dashes, road patches: every traversal."""
    lc = cfg.landmarks
    hw = cfg.route.road_half_width_m
    for a, e, typ in rt["st"]:
        w = hw[typ]
        for side in (1.0, -1.0):
            # façades: walk along the side, slot by slot
            pos = a + rng.uniform(0, 5)
            fs, fp, fl = [], [], []
            while pos < e:
                p = int(rng.choice(pools["facade_pool"][typ]))
                width = pl.b.proto_size[p][0]
                if rng.random() < lc.facade_fill[typ] and pos + width <= e + 5:
                    setback = _u(rng, lc.facade_setback_m[typ])
                    fs.append(pos + width / 2)
                    fp.append(p)
                    fl.append(side * (setback + 5.0))
                pos += width + rng.uniform(0.0, 6.0)
            if fs:
                pl.put(fp, fs, fl, C["building"])
            ss = _along(a, e, lc.lamp_spacing_m[typ], rng, 0.05)
            pl.put(
                np.full(len(ss), pools["lamp_pool"][int(rng.integers(len(pools["lamp_pool"])))]),
                ss,
                side * (w + 0.6),
                C["pole"],
            )
            ss = _along(a, e, lc.tree_spacing_m[typ], rng)
            pl.put(
                rng.choice(pools["tree_pool"], len(ss)),
                ss,
                side * (w + rng.uniform(2, 7, len(ss))),
                C["vegetation"],
            )
            ss = _along(a, e, lc.terrain_spacing_m[typ], rng)
            pl.put(
                rng.choice(pools["terrain_pool"], len(ss)),
                ss,
                side * (w + rng.uniform(1, 9, len(ss))),
                C["terrain"],
            )
            ss = _along(a, e, lc.fence_spacing_m[typ], rng, 0.0)
            pl.put(
                rng.choice(pools["fence_pool"], len(ss)),
                ss,
                side * (w + 1.5),
                C["fence"],
                face_road=True,
            )
            ss = _along(a, e, lc.sidewalk_spacing_m[typ], rng)
            pl.put(
                rng.choice(pools["sidewalk_pool"], len(ss)),
                ss,
                side * (w + rng.uniform(0.5, 3.0, len(ss))),
                C["sidewalk"],
            )
        ss = _along(a, e, lc.sign_spacing_m[typ], rng)
        pl.put(rng.choice(pools["sign_pool"], len(ss)), ss, w + 1.0, C["traffic_sign"])
        ss = _along(a, e, lc.traffic_light_spacing_m[typ], rng, 0.1)
        pl.put(np.full(len(ss), pools["tl_proto"]), ss, w + 0.8, C["traffic_light"])
        # lane lines: dashes every dash_period on interior lane boundaries (3.5 m lanes)
        n_b = int(np.floor((w - 1.0) / 3.5))
        for k in range(-n_b, n_b + 1):
            ss = np.arange(a + rng.uniform(0, lc.dash_period_m), e, lc.dash_period_m)
            pl.put(
                rng.choice(pools["dash_pool"], len(ss)),  # worn paint: a few looks, drawn per dash
                ss,
                k * 3.5 + 1e-3,
                C["road"],
                face_road=False,
            )
        ss = _along(a, e, lc.road_patch_spacing_m[typ], rng)
        uniq = rng.random(len(ss)) < lc.road_patch_unique_fraction
        protos = rng.choice(pools["patch_pool"], len(ss))
        for i in np.flatnonzero(uniq):
            protos[i] = pl.blob(rng, 2, 0.4, 0.0, (1.0, 1.0, 0.02))
        pl.put(protos, ss, rng.uniform(-w + 0.5, w - 0.5, len(ss)), C["road"], face_road=False)


def _place_dynamic(
    pl: _Placer,
    plans: list[Any],
    rt: dict[str, Any],
    pools: dict[str, Any],
    rng: np.random.Generator,
    cfg: SimConfig,
) -> None:
    """Parked cars, people and traffic, drawn per traversal."""
    lc = cfg.landmarks
    hw = cfg.route.road_half_width_m
    slots = {  # parking slots are fixed; which are occupied, and by which model, is not
        (a, side): _along(a, e, lc.parking_slot_spacing_m[typ], rng, 0.0)
        for a, e, typ in rt["st"]
        for side in (1.0, -1.0)
    }
    for tp in plans:
        for a, e, typ in rt["st"]:
            w = hw[typ]
            for side in (1.0, -1.0):
                ss = slots[(a, side)]
                occ = rng.random(len(ss)) < lc.parking_occupancy
                ss = ss[occ] + rng.normal(0, lc.parked_car_jitter_m, int(occ.sum()))
                lat = side * (w - 1.0) + rng.normal(0, 0.2, len(ss))
                xy, th = pl.pose(ss, lat)
                yaw = th if side > 0 else th + np.pi
                pl.b.place(
                    rng.choice(pools["car_models"], len(ss)),
                    np.column_stack([xy, np.zeros(len(ss))]),
                    yaw,
                    C["car"],
                    ss,
                    tp.index,
                    lit_override=False,
                )
                ss = _along(a, e, lc.person_spacing_m[typ], rng, 0.5)
                people = [pl.blob(rng, 3, 0.15, 1.0, (0.6, 0.6, 1.8)) for _ in range(len(ss))]
                lat = side * (w + rng.uniform(0.5, 3, len(ss)))
                pl.put(np.asarray(people, np.int64), ss, lat, C["person"], trav=tp.index)
            ss = _along(a, e, lc.traffic_car_spacing_m[typ], rng, 0.5)
            lanes = np.asarray(cfg.route.lane_offsets_m[typ])
            lat = rng.choice(np.concatenate([lanes, -lanes]), len(ss))
            xy, th = pl.pose(ss, lat)
            yaw = np.where(lat > 0, th, th + np.pi)
            car_xyz = np.column_stack([xy, np.zeros(len(ss))])
            pl.b.place(
                rng.choice(pools["car_models"], len(ss)), car_xyz, yaw, C["car"], ss, tp.index
            )


def _condition_masks(
    cfg: SimConfig, cls: np.ndarray, lit: np.ndarray, rng_change: np.random.Generator
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per condition: which landmarks changed and which are salient (detectable)."""
    changed: dict[str, np.ndarray] = {}
    for name, cc in cfg.conditions.items():
        pc = np.zeros(len(cls))
        for cname, v in cc.change_prob.items():
            pc[cls == C[cname]] = v
        changed[name] = rng_change.random(len(cls)) < pc
    salient: dict[str, np.ndarray] = {}
    for name, cc in cfg.conditions.items():
        pd = np.full(len(cls), cc.default_detect_prob)
        for cname, v in cc.detect_prob.items():
            pd[cls == C[cname]] = v
        if cc.lit_detect_prob is not None:
            pd[lit] = cc.lit_detect_prob
        salient[name] = rng_change.random(len(cls)) < pd
    return changed, salient


def build_world(cfg: SimConfig) -> World:
    """Build the world (route, objects, landmarks, traversal plans) from a config, seeded."""
    seed_seq = np.random.SeedSequence(cfg.seed)
    rng_route, rng_obj, rng_dyn, rng_trav, rng_change = (
        np.random.default_rng(s) for s in seed_seq.spawn(5)
    )
    rt = _route(cfg, rng_route)
    s_grid, xy_grid, th_grid = rt["s"], rt["xy"], rt["heading"]
    pl = _Placer(_Builder(rng_obj), s_grid, xy_grid, th_grid)
    pools = _prototype_pools(pl, rng_obj, cfg.landmarks)
    _place_static(pl, rt, pools, rng_obj, cfg)
    plans = _plan_traversals(cfg, rt, pl.pose, rng_trav)
    pl.b.rng = rng_dyn
    _place_dynamic(pl, plans, rt, pools, rng_dyn, cfg)
    b = pl.b
    cat = {k: np.concatenate(v) for k, v in b.lms.items()}
    objs = {k: np.concatenate(v) for k, v in b.objs.items()}
    cls = cat["cls"]
    changed, salient = _condition_masks(cfg, cls, cat["lit"], rng_change)
    world = World(
        config=cfg,
        route_s=s_grid,
        route_xy=xy_grid,
        route_heading=th_grid,
        route_kappa=rt["kappa"],
        route_stretch=rt["stretch"],
        stretches=rt["st"],
        obj_center=objs["center"],
        obj_size=objs["size"],
        obj_yaw=objs["yaw"],
        obj_class=objs["cls"],
        obj_proto=objs["proto"],
        obj_traversal=objs["trav"],
        obj_s=objs["s"],
        positions=cat["pos"],
        classes=cls,
        appearance=cat["app"],
        object_index=cat["obj"],
        dynamic=(cls >= 11) | (cat["trav"] >= 0),
        lit=cat["lit"],
        lm_traversal=cat["trav"],
        changed=changed,
        salient=salient,
        n_appearance=b.n_app,
        traversals=plans,
    )
    return world


def _smooth_noise(
    n: int, std: float, length: float, step: float, rng: np.random.Generator
) -> np.ndarray:
    if n == 0 or std <= 0:
        return np.zeros(n)
    sig = max(length / step, 1e-6)
    x = gaussian_filter1d(rng.standard_normal(n + 1), sig, mode="wrap")[:n]
    sd = x.std()
    return x * (std / sd) if sd > 0 else x


def _traversal_specs(tv: TraversalsConfig) -> list[tuple[str, str, str, str]]:
    """(name, role, condition, split) of every drive: the references, then the train, eval and
    val queries. Raises ValueError on a duplicate name."""
    specs = [(f"ref_{c}", "reference", c, "db") for c in tv.reference_conditions]
    specs += [(f"train_{c}", "query", c, "train") for c in tv.train_conditions]
    specs += [(f"eval_{c}", "query", c, "eval") for c in tv.eval_conditions]
    # last, so that adding or removing them leaves the other drives' plans as they are
    # (a condition listed n times gets n val drives: val_<c>, val_<c>_2, ..., val_<c>_n)
    seen: dict[str, int] = {}
    for c in tv.val_conditions:
        seen[c] = seen.get(c, 0) + 1
        specs.append((f"val_{c}" if seen[c] == 1 else f"val_{c}_{seen[c]}", "query", c, "val"))
    names = [s[0] for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"traversals: duplicate traversal names {names}")
    return specs


def _speed_and_lane(
    cfg: SimConfig, rt: dict[str, Any], cond: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and lane offset on the route grid: per stretch a speed level and lanes held
    for exponential lengths (lane_change_per_km), both smoothed."""
    tv = cfg.traversals
    s_grid = rt["s"]
    g = cfg.route.grid_m
    v = np.zeros(len(s_grid))
    lane = np.zeros(len(s_grid))
    for a, e, typ in rt["st"]:
        m = (s_grid >= a) & (s_grid <= e)
        v[m] = _u(rng, tv.speed_mps[typ]) * (0.85 if cond == "snowy" else 1.0)
        lanes = cfg.route.lane_offsets_m[typ]
        pos = a
        while pos < e:
            ln = rng.exponential(1000.0 / max(tv.lane_change_per_km, 1e-6))
            mm = (s_grid >= pos) & (s_grid < min(pos + ln, e)) & m
            lane[mm] = lanes[int(rng.integers(len(lanes)))]
            pos += ln
    v = gaussian_filter1d(v, 40.0 / g, mode="nearest")
    lane = gaussian_filter1d(lane, 15.0 / g, mode="nearest")
    return v, lane


def _stops(
    cfg: SimConfig, rt: dict[str, Any], v: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Stops off the highway (Poisson, stops_per_km): the speed v slowed down to each stop and
    the time (s) spent stopped at each grid point."""
    tv = cfg.traversals
    s_grid, stretch = rt["s"], rt["stretch"]
    stop_t = np.zeros(len(s_grid))
    cityish = stretch != STRETCH_TYPES.index("highway")
    n_stops = rng.poisson(tv.stops_per_km * cityish.sum() * cfg.route.grid_m / 1000.0)
    if n_stops and cityish.any():
        where = rng.choice(np.flatnonzero(cityish), n_stops)
        for w in where:
            d = np.abs(s_grid - s_grid[w])
            brake = 25.0
            v = np.minimum(v, np.maximum(v * np.sqrt(np.minimum(d / brake, 1.0)), 0.3))
            stop_t[w] += _u(rng, tv.stop_duration_s)
    return v, stop_t


def _frame_positions(
    tv: TraversalsConfig, rt: dict[str, Any], role: str, rng: np.random.Generator
) -> np.ndarray:
    """Arc lengths of the frames: from a uniform start in [0, 1) m, steps of the reference
    spacing (references) or the stretch's query spacing, jittered, up to the route's end."""
    s_grid, stretch = rt["s"], rt["stretch"]
    L = float(s_grid[-1])
    if role == "reference":
        sp = np.full(len(s_grid), tv.reference_spacing_m)
    else:
        sp = np.array([tv.query_spacing_m[STRETCH_TYPES[k]] for k in stretch])
    ss = [rng.uniform(0, 1.0)]
    while True:
        step = np.interp(ss[-1], s_grid, sp)
        nxt = ss[-1] + step * (1 + rng.uniform(-tv.spacing_jitter, tv.spacing_jitter))
        if nxt >= L:
            break
        ss.append(nxt)
    return np.asarray(ss)


def _gps_labels(
    tv: TraversalsConfig, xy: np.ndarray, t: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Noisy GPS labels of positions xy at times t: an AR(1) bias over time (time constant
    gps_bias_time_s, stationary sd gps_bias_m) plus white noise (gps_white_m)."""
    n = len(t)
    dtt = np.diff(t, prepend=t[0])
    phi = np.exp(-dtt / max(tv.gps_bias_time_s, 1e-6))
    bias = np.zeros((n, 2))
    bias[0] = rng.normal(0, tv.gps_bias_m, 2)
    innov = rng.standard_normal((n, 2))
    for i in range(1, n):
        bias[i] = phi[i] * bias[i - 1] + np.sqrt(1 - phi[i] ** 2) * tv.gps_bias_m * innov[i]
    return xy + bias + rng.normal(0, tv.gps_white_m, (n, 2))


def _plan_traversals(
    cfg: SimConfig, rt: dict[str, Any], pose: Any, rng: np.random.Generator
) -> list[TraversalPlan]:
    """The drives through the route rt, in _traversal_specs order, drawn one after the other
    from rng: speed, lanes and stops give the timing; frames are sampled along the route with
    lateral wander and yaw jitter; references get GPS labels. pose(s, lateral) -> (xy,
    heading)."""
    tv = cfg.traversals
    s_grid = rt["s"]
    g = cfg.route.grid_m
    plans = []
    for idx, (name, role, cond, split) in enumerate(_traversal_specs(tv)):
        v, lane = _speed_and_lane(cfg, rt, cond, rng)
        v, stop_t = _stops(cfg, rt, v, rng)
        dt = g / np.maximum(0.5 * (v[1:] + v[:-1]), 0.3)
        t_grid = np.concatenate([[0.0], np.cumsum(dt)]) + np.cumsum(stop_t)
        s = _frame_positions(tv, rt, role, rng)
        wander = _smooth_noise(len(s_grid), tv.lateral_wander_m, tv.lateral_wander_length_m, g, rng)
        lat_grid = lane + wander
        lat = np.interp(s, s_grid, lat_grid)
        dlat = np.interp(s, s_grid, np.gradient(lat_grid, g))
        yaw_j = np.interp(
            s, s_grid, _smooth_noise(len(s_grid), np.deg2rad(tv.yaw_jitter_deg), 20.0, g, rng)
        )
        xy, th = pose(s, lat)
        heading = np.angle(np.exp(1j * (th - np.arctan(dlat) + yaw_j)))
        t = np.interp(s, s_grid, t_grid) + rng.uniform(0, 1000.0)
        speed = np.interp(s, s_grid, v)
        gps = _gps_labels(tv, xy, t, rng) if role == "reference" else None
        plans.append(
            TraversalPlan(name, role, cond, split, idx, s, lat, t, xy, heading, speed, gps)
        )
    return plans
