# SPDX-License-Identifier: Apache-2.0
"""Every knob of the simulator, as nested dataclasses loaded from one JSON file.

The JSON file (``kse/configs/sim.json``) mirrors these dataclasses; keys starting with ``_``
are comments. A ``"profiles"`` object maps a profile name (quick / demo / paper) to a partial
config that is deep-merged over the base before the dataclasses are built.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Cityscapes trainIds 0..18 (docs/design.md); 255 = unknown.
CLASS_NAMES: tuple[str, ...] = (
    "road",
    "sidewalk",
    "building",
    "wall",
    "fence",
    "pole",
    "traffic_light",
    "traffic_sign",
    "vegetation",
    "terrain",
    "sky",
    "person",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
)
CLASS_ID: dict[str, int] = {n: i for i, n in enumerate(CLASS_NAMES)}
STRETCH_TYPES: tuple[str, ...] = ("urban", "residential", "highway")
CONDITIONS: tuple[str, ...] = ("sunny", "night", "snowy")

# The calibrated default config ships inside the package (python/kse/configs/sim.json).
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sim.json"


@dataclass
class RouteConfig:
    """The road: a smooth curve parameterised by arc length, split into typed stretches."""

    length_m: float = 2000.0
    grid_m: float = 0.5  # arc-length step of the stored centre line
    pattern: list[str] = field(default_factory=lambda: ["urban", "residential", "highway"])
    stretch_length_m: dict[str, list[float]] = field(
        default_factory=lambda: {
            "urban": [300.0, 700.0],
            "residential": [300.0, 800.0],
            "highway": [600.0, 1500.0],
        }
    )
    # turns: mean spacing (m), turn angle range (deg), turn radius range (m)
    turn_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 180.0, "residential": 250.0, "highway": 900.0}
    )
    turn_angle_deg: dict[str, list[float]] = field(
        default_factory=lambda: {"urban": [60, 95], "residential": [20, 90], "highway": [10, 40]}
    )
    turn_radius_m: dict[str, list[float]] = field(
        default_factory=lambda: {"urban": [12, 25], "residential": [20, 60], "highway": [400, 1200]}
    )
    road_half_width_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 7.0, "residential": 5.0, "highway": 11.0}
    )
    lane_offsets_m: dict[str, list[float]] = field(
        default_factory=lambda: {
            "urban": [1.75, 3.5],
            "residential": [1.75, 2.5],
            "highway": [1.75, 5.25, 8.75],
        }
    )


@dataclass
class LandmarksConfig:
    """What stands along the road, per stretch type. Densities are per metre of route."""

    # façades: per side probability that a slot holds a building; prototypes = how many distinct
    # façade designs exist (few => repeated façades => aliasing)
    facade_fill: dict[str, float] = field(
        default_factory=lambda: {"urban": 0.95, "residential": 0.55, "highway": 0.04}
    )
    facade_setback_m: dict[str, list[float]] = field(
        default_factory=lambda: {
            "urban": [9.0, 12.0],
            "residential": [13.0, 20.0],
            "highway": [25, 40],
        }
    )
    facade_prototypes: int = 24
    facade_width_m: list[float] = field(default_factory=lambda: [10.0, 24.0])
    facade_height_m: dict[str, list[float]] = field(
        default_factory=lambda: {
            "urban": [10.0, 28.0],
            "residential": [5.0, 9.0],
            "highway": [6, 12],
        }
    )
    facade_keypoints_per_100m2: float = 6.0
    lit_window_fraction: float = 0.25  # façade keypoints that are lit windows at night
    # point-like objects: spacing (m) per stretch type, 0 = none
    lamp_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 30.0, "residential": 40.0, "highway": 50.0}
    )
    lamp_prototypes: int = 2
    sign_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 60.0, "residential": 90.0, "highway": 150.0}
    )
    sign_prototypes: int = 8
    traffic_light_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 120.0, "residential": 0.0, "highway": 0.0}
    )
    tree_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 25.0, "residential": 9.0, "highway": 12.0}
    )
    tree_prototypes: int = 16
    terrain_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 0.0, "residential": 6.0, "highway": 4.0}
    )
    terrain_prototypes: int = 12
    fence_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 0.0, "residential": 12.0, "highway": 8.0}
    )
    fence_prototypes: int = 3
    sidewalk_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 2.5, "residential": 4.0, "highway": 0.0}
    )
    sidewalk_prototypes: int = 20
    # road: dashed lane lines (period m, all dashes look alike) and unique texture patches
    dash_period_m: float = 12.0
    dash_length_m: float = 3.0
    dash_prototypes: int = 2
    road_patch_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 5.0, "residential": 6.0, "highway": 10.0}
    )
    road_patch_unique_fraction: float = 0.6  # the rest reuse a small pool of patch looks
    road_patch_prototypes: int = 12
    # dynamic objects: parked-car slots, per-traversal occupancy; traffic cars and people exist
    # only in one traversal; car_models = look-alike cars
    parking_slot_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 7.0, "residential": 9.0, "highway": 0.0}
    )
    parking_occupancy: float = 0.6
    parked_car_jitter_m: float = 0.8
    traffic_car_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 40.0, "residential": 80.0, "highway": 60.0}
    )
    person_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 15.0, "residential": 60.0, "highway": 0.0}
    )
    car_models: int = 6


@dataclass
class CameraConfig:
    """Forward-looking pinhole camera; principal point at the image centre unless given."""

    image_size: list[int] = field(default_factory=lambda: [960, 600])  # W, H
    fx: float = 480.0
    fy: float = 480.0
    cx: float | None = None
    cy: float | None = None
    height_m: float = 1.6
    pitch_deg: float = 0.0  # positive looks down
    min_depth_m: float = 1.5
    max_depth_m: float = 70.0


@dataclass
class TraversalsConfig:
    """Which traversals exist and how they are driven."""

    reference_conditions: list[str] = field(default_factory=lambda: ["sunny", "night", "snowy"])
    train_conditions: list[str] = field(default_factory=lambda: ["sunny", "night", "snowy"])
    eval_conditions: list[str] = field(default_factory=lambda: ["sunny", "night", "snowy"])
    # held-out query drives (split "val"): the experiment fits its post-hoc recalibration of the
    # uncertainty models on them, never on the evaluation drives (docs/simulator.md); a condition
    # listed n times gets n drives (val_<c>, val_<c>_2, ..., val_<c>_n)
    val_conditions: list[str] = field(default_factory=lambda: ["sunny", "night", "snowy"])
    reference_spacing_m: float = 1.0
    query_spacing_m: dict[str, float] = field(
        default_factory=lambda: {"urban": 1.0, "residential": 1.0, "highway": 3.0}
    )
    spacing_jitter: float = 0.15  # fraction of the spacing
    speed_mps: dict[str, list[float]] = field(
        default_factory=lambda: {
            "urban": [7.0, 11.0],
            "residential": [8.0, 12.0],
            "highway": [22, 28],
        }
    )
    stops_per_km: float = 1.5  # in urban/residential stretches
    stop_duration_s: list[float] = field(default_factory=lambda: [5.0, 40.0])
    lateral_wander_m: float = 0.25  # slow lateral wobble inside the lane (std)
    lateral_wander_length_m: float = 60.0
    yaw_jitter_deg: float = 1.0  # camera heading wobble (std, slow)
    lane_change_per_km: float = 0.8  # lane changes on multi-lane stretches
    gps_bias_m: float = 1.2  # slowly drifting GPS bias (std per axis) on reference labels
    gps_bias_time_s: float = 60.0
    gps_white_m: float = 0.4  # white GPS noise (std per axis)


@dataclass
class ConditionConfig:
    """How one lighting/weather condition changes what the camera detects and matches."""

    # A landmark is *salient* under a condition with detect_prob[class] (drawn once per world, so
    # traversals of one condition see the same salient landmarks); a salient one is detected in
    # a frame with frame_detect_prob · exp(-(depth / range)^2).
    detect_prob: dict[str, float] = field(default_factory=dict)  # by class name; default below
    default_detect_prob: float = 0.8
    frame_detect_prob: float = 0.85
    range_m: dict[str, float] = field(default_factory=dict)  # detection falls off beyond it
    default_range_m: float = 50.0
    lit_detect_prob: float | None = None  # override for lit landmarks (lamps, lights, windows)
    lit_range_m: float | None = None
    change_prob: dict[str, float] = field(default_factory=dict)  # appearance changed (snow)
    pixel_noise_px: float = 1.0
    quality: float = 0.9  # base descriptor quality -> match score
    score_noise: float = 0.05
    seg_error_prob: float = 0.05  # observed class wrong (random) or unknown (255)
    global_noise: float = 0.3  # per-image corruption of the global descriptor
    global_style: float = 0.3  # condition-wide offset of the global descriptor (domain gap)
    outlier_rate: float = 2.0  # mean random wrong matches per image pair


def _default_conditions() -> dict[str, ConditionConfig]:
    return {c: ConditionConfig() for c in CONDITIONS}


@dataclass
class RetrievalConfig:
    """Global retrieval (top-n) then keypoint matching (most matches = closest)."""

    descriptor_dim: int = 64
    top_n: int = 10
    match_threshold: float = 0.2
    cross_condition_factor: float = 0.85  # score factor when query and reference differ
    geometric_sigma_px: float = 250.0  # matcher prefers nearby image positions (context)
    scale_sigma: float = 0.25  # descriptors fade with scale change ln(depth_q / depth_r)
    depth_quality_m: float = 80.0  # descriptor quality decays as exp(-depth/this)
    batch: int = 512  # queries per vectorised batch


@dataclass
class SimConfig:
    """The whole simulator configuration. ``SimConfig.load(path, profile)`` reads the JSON."""

    seed: int = 0
    profile: str = "demo"
    route: RouteConfig = field(default_factory=RouteConfig)
    landmarks: LandmarksConfig = field(default_factory=LandmarksConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    traversals: TraversalsConfig = field(default_factory=TraversalsConfig)
    conditions: dict[str, ConditionConfig] = field(default_factory=_default_conditions)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        profile: str | None = None,
        seed: int | None = None,
    ) -> SimConfig:
        """Read a JSON config (default: kse/configs/sim.json) and apply a profile."""
        path = Path(path) if path is not None else DEFAULT_CONFIG
        if not path.is_file():
            raise FileNotFoundError(f"simulator config not found: {path}")
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        return cls.from_dict(raw, profile=profile, seed=seed)

    @classmethod
    def from_dict(
        cls, raw: dict[str, Any], profile: str | None = None, seed: int | None = None
    ) -> SimConfig:
        raw = copy.deepcopy(raw)
        profiles = raw.pop("profiles", {})
        name = profile if profile is not None else raw.get("profile", "demo")
        if profiles or profile is not None:
            if name not in profiles:
                raise ValueError(f"profile must be one of {sorted(profiles)}, got {name!r}")
            raw = _merge(raw, profiles[name])
        raw["profile"] = name
        if seed is not None:
            raw["seed"] = int(seed)
        cfg = _build(cls, raw, "config")
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def condition(self, name: str) -> ConditionConfig:
        if name not in self.conditions:
            raise ValueError(f"condition must be one of {sorted(self.conditions)}, got {name!r}")
        return self.conditions[name]

    def validate(self) -> None:
        """Raise ValueError naming the knob that breaks a rule."""
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        r = self.route
        if not r.length_m > 0:
            raise ValueError(f"route.length_m must be > 0, got {r.length_m}")
        if not 0 < r.grid_m <= 5:
            raise ValueError(f"route.grid_m must lie in (0, 5], got {r.grid_m}")
        for t in r.pattern:
            if t not in STRETCH_TYPES:
                raise ValueError(f"route.pattern entries must be in {STRETCH_TYPES}, got {t!r}")
        if not r.pattern:
            raise ValueError("route.pattern must not be empty")
        c = self.camera
        if len(c.image_size) != 2 or min(c.image_size) < 2:
            raise ValueError(f"camera.image_size must be [W, H] >= 2, got {c.image_size}")
        if not (c.fx > 0 and c.fy > 0):
            raise ValueError(f"camera.fx/fy must be > 0, got {c.fx}, {c.fy}")
        if not 0 < c.min_depth_m < c.max_depth_m:
            raise ValueError("camera depths must satisfy 0 < min_depth_m < max_depth_m")
        tv = self.traversals
        for cond in (
            tv.reference_conditions + tv.train_conditions + tv.eval_conditions + tv.val_conditions
        ):
            self.condition(cond)
        if not tv.reference_conditions:
            raise ValueError("traversals.reference_conditions must not be empty")
        if not tv.reference_spacing_m > 0:
            raise ValueError("traversals.reference_spacing_m must be > 0")
        for k, v in tv.query_spacing_m.items():
            if not v > 0:
                raise ValueError(f"traversals.query_spacing_m[{k!r}] must be > 0, got {v}")
        for name, cc in self.conditions.items():
            for cls_name in (*cc.detect_prob, *cc.range_m, *cc.change_prob):
                if cls_name not in CLASS_ID:
                    raise ValueError(f"conditions.{name}: unknown class name {cls_name!r}")
        if self.retrieval.top_n < 1:
            raise ValueError(f"retrieval.top_n must be >= 1, got {self.retrieval.top_n}")
        if not 0 <= self.retrieval.match_threshold < 1:
            raise ValueError("retrieval.match_threshold must lie in [0, 1)")


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _build(tp: Any, raw: Any, where: str) -> Any:
    """Build dataclass tp from a dict, rejecting unknown keys (ignoring ``_comment`` keys)."""
    if not isinstance(raw, dict):
        raise ValueError(f"{where} must be an object, got {type(raw).__name__}")
    hints = typing.get_type_hints(tp)
    names = {f.name for f in dataclasses.fields(tp)}
    kw: dict[str, Any] = {}
    for key, val in raw.items():
        if key.startswith("_"):
            continue
        if key not in names:
            raise ValueError(f"{where}: unknown key {key!r}")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kw[key] = _build(hint, val, f"{where}.{key}")
        elif key == "conditions" and tp is SimConfig:
            if not isinstance(val, dict):
                raise ValueError(f"{where}.conditions must be an object")
            kw[key] = {
                n: _build(ConditionConfig, v, f"{where}.conditions.{n}")
                for n, v in val.items()
                if not n.startswith("_")
            }
        else:
            kw[key] = val
    return tp(**kw)
