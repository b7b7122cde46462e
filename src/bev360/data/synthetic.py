"""Synthetic Dur360BEV: street scenes sampled per frame, ray-cast through the dual-fisheye camera, written in
the official on-disk layout (data_and_eval.md §1) so that every reader, check and model runs on it unchanged.

What a generated root holds, and the choices behind it:

* ``image/data/*.png`` store the RAW camera arrangement (``upright_to_raw`` of the rendered upright frame,
  §2.3), so the dataset's ``raw_to_upright`` is exercised exactly as on real data.
* ``labels/data/*.txt`` use the real ``class h w l x y z yaw`` lines (§1.4). ``z`` is the **box centre**
  (the reference leaves centre vs bottom unverified; the rasteriser ignores z either way). Vehicles are
  ``Car``/``Bus``/``Truck``; distractors are labelled ``Pedestrian``, ``Cyclist``, ``Pole`` and ``Tree``
  (only Pedestrian is a class the reference keeps). Buildings and hedges are left unlabelled, as a 3D box
  annotation tool would. The ego car (roof visible below the camera) is never labelled (§1.4).
* ``oxts/data/*.txt`` hold one line of 6 floats (§1.6) along a plausible drive near Durham.
* ``ouster_points/`` exists **only** with ``lidar=True``. Without LiDAR the whole modality folder is absent
  (no data, no ``timestamps.txt``, no ``dataformat.txt``), so the timestamp line counts of all *present*
  modalities agree and a camera-only set passes ``check_layout(require_lidar=False)``.
* ``metadata/dataset_indices.pkl`` holds one contiguous held-out block starting at 70 % of the frames,
  like the real split (11510/16407 ≈ 0.70, §1.7); ``metadata/os1.json`` and ``md5sums.txt`` complete it.

Frames are independent given ``(seed, index)``: the per-frame generator is ``np.random.default_rng([seed,
index])``, so any number of workers writes the same bytes and an interrupted run resumes by rendering only
the frames whose files are missing. Files are written to a temporary name and renamed into place, so a
frame file that exists is complete.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from bev360.data import layout as L
from bev360.data.errors import DatasetLayoutError
from bev360.data.images import raw_to_upright, upright_to_raw
from bev360.geometry.camera import REFERENCE_IMAGE_SIZE, DualFisheyeCamera

__all__ = [
    "DEFAULT_ROOT",
    "DEFAULT_FRAMES",
    "VAL_START_FRACTION",
    "Part",
    "SceneObject",
    "Road",
    "Scene",
    "make_vehicle",
    "sample_scene",
    "frame_scene",
    "render_frame",
    "render_lidar",
    "lidar_rays",
    "generate",
    "ensure_default",
    "is_complete",
    "read_back_upright",
]

#: Where the embedded synthetic set lives by default (relative to the working directory).
DEFAULT_ROOT = "data/synthetic"
#: Frames of the default set: enough for the CPU quickstart, generated in a few minutes on 2 cores.
DEFAULT_FRAMES = 480
#: Start of the held-out block as a fraction of the frames (real split: 11510 / 16407, data_and_eval.md §1.7).
VAL_START_FRACTION = 0.70

#: Labelled vehicles are placed out to this distance (the BEV grid ends at 50 m; real labels go further).
MAX_VEHICLE_RANGE_M = 60.0
#: LiDAR returns beyond this range are misses (OS1-128 class range).
LIDAR_MAX_RANGE_M = 120.0
#: Vertical field of view of the OS1-128 (45°), beams evenly spaced from +22.5° (ring 0) to −22.5°.
LIDAR_VFOV_DEG = 45.0
#: One revolution at 10 Hz, the per-point ``t`` runs over this many nanoseconds.
LIDAR_SCAN_NS = 100_000_000

_SHAPES = ("box", "cylinder", "sphere")
_MATERIALS = ("plain", "facade", "foliage")
_TILE = 16  # pixels per side of a culling tile in the image
_EPS = 1e-4


# ================================================================================================ scene
@dataclass(frozen=True)
class Part:
    """One primitive of an object: an oriented box, a vertical cylinder or a sphere, with a flat albedo.

    ``size`` is (dx, dy, dz) for a box, (2r, 2r, height) for a cylinder and (2r, 2r, 2r) for a sphere;
    ``center`` is in the LiDAR frame; ``yaw`` only matters for boxes.
    """

    shape: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    colour: tuple[float, float, float]
    material: str = "plain"

    def __post_init__(self) -> None:
        if self.shape not in _SHAPES:
            raise ValueError(f"Part.shape must be one of {_SHAPES}, got {self.shape!r}")
        if self.material not in _MATERIALS:
            raise ValueError(f"Part.material must be one of {_MATERIALS}, got {self.material!r}")


@dataclass(frozen=True)
class SceneObject:
    """A scene object: its label box ``[x, y, z, dx, dy, dz, yaw]`` (z = centre) and the parts inside it."""

    cls: str
    box: tuple[float, ...]
    parts: tuple[Part, ...]
    labelled: bool = True

    def __post_init__(self) -> None:
        if len(self.box) != 7:
            raise ValueError(
                f"SceneObject.box needs 7 values [x, y, z, dx, dy, dz, yaw], got {len(self.box)}"
            )
        # Label files carry 0.1 mm precision; sub-millimetre differences to the parts are invisible.
        object.__setattr__(self, "box", tuple(round(float(v), 4) for v in self.box))

    @property
    def is_vehicle(self) -> bool:
        """True for the classes merged into the benchmark's vehicle class."""
        return self.cls in L.VEHICLE_CLASSES


@dataclass(frozen=True)
class Road:
    """An infinite straight road: heading, lateral offset of its centre line from the ego, lanes."""

    heading: float
    offset: float
    lanes: int
    lane_width: float
    pavement: float
    yellow_edges: bool = False

    @property
    def half_width(self) -> float:
        """Half the carriageway width in metres."""
        return self.lanes * self.lane_width / 2.0

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR-frame ground (x, y) → (along, across) road coordinates; across is positive to the road's left."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return x * c + y * s, -x * s + y * c - self.offset

    def world(self, along: float, across: float) -> tuple[float, float]:
        """(along, across) road coordinates → LiDAR-frame ground (x, y)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        a = across + self.offset
        return along * c - a * s, along * s + a * c


@dataclass(frozen=True)
class Scene:
    """Everything one frame shows: ground, roads, objects, ego body, sky, light and sensor settings."""

    camera_height: float
    roads: tuple[Road, ...]
    objects: tuple[SceneObject, ...]
    ego: tuple[Part, ...]
    sun: tuple[float, float, float]
    ambient: float
    diffuse: float
    light_colour: tuple[float, float, float]
    sky_zenith: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    asphalt: tuple[float, float, float]
    verge: tuple[float, float, float]
    pavement_colour: tuple[float, float, float]
    fog_m: float
    exposure: float
    white_balance: tuple[float, float, float]
    vignetting: float
    noise_sigma: float
    noise_seed: int
    blur_sigma: float = 0.6
    oxts: tuple[float, ...] = field(default=(54.7753, -1.5849, 60.0, 0.0, 0.0, 0.0))

    @property
    def ground_z(self) -> float:
        """z of the ground plane in the LiDAR frame (the camera sits ``camera_height`` above it)."""
        return -self.camera_height

    def labels(self) -> list[L.LabelObject]:
        """Label-file objects of this scene, in file order (labelled objects only)."""
        return [L.LabelObject(o.cls, np.asarray(o.box, dtype=np.float64)) for o in self.objects if o.labelled]

    def vehicle_boxes(self) -> np.ndarray:
        """(N, 7) float32 boxes of the Car/Bus/Truck objects."""
        boxes = [o.box for o in self.objects if o.is_vehicle and o.labelled]
        return np.asarray(boxes, dtype=np.float32).reshape(-1, 7)


# ------------------------------------------------------------------------------------------ palettes
_CAR_COLOURS = (  # (albedo, weight): white, black, grey and silver dominate real traffic
    ((0.86, 0.86, 0.85), 0.22),
    ((0.07, 0.07, 0.08), 0.18),
    ((0.38, 0.39, 0.41), 0.15),
    ((0.63, 0.64, 0.66), 0.14),
    ((0.07, 0.11, 0.30), 0.08),
    ((0.16, 0.30, 0.62), 0.07),
    ((0.62, 0.07, 0.06), 0.08),
    ((0.34, 0.05, 0.06), 0.03),
    ((0.12, 0.28, 0.15), 0.02),
    ((0.70, 0.62, 0.48), 0.02),
    ((0.86, 0.70, 0.10), 0.01),
)
_BUS_COLOURS = (
    (0.72, 0.10, 0.08),
    (0.12, 0.42, 0.25),
    (0.90, 0.90, 0.88),
    (0.15, 0.25, 0.60),
    (0.88, 0.72, 0.10),
)
_CAB_COLOURS = (
    (0.90, 0.90, 0.88),
    (0.65, 0.10, 0.08),
    (0.15, 0.25, 0.55),
    (0.45, 0.46, 0.48),
    (0.85, 0.55, 0.10),
)
_CARGO_COLOURS = ((0.90, 0.90, 0.90), (0.62, 0.63, 0.65), (0.18, 0.30, 0.60), (0.75, 0.75, 0.70))
_GLASS = (0.06, 0.08, 0.11)
_TYRE = (0.045, 0.045, 0.05)
_FACADES = (
    (0.55, 0.30, 0.22),
    (0.72, 0.64, 0.50),
    (0.60, 0.60, 0.58),
    (0.85, 0.83, 0.78),
    (0.32, 0.31, 0.33),
)
_CROWNS = ((0.14, 0.33, 0.10), (0.20, 0.40, 0.12), (0.10, 0.26, 0.10), (0.48, 0.36, 0.12))
_TRUNK = (0.30, 0.22, 0.14)
_POLES = ((0.50, 0.50, 0.50), (0.10, 0.20, 0.12), (0.08, 0.08, 0.08))
_TROUSERS = ((0.08, 0.10, 0.20), (0.06, 0.06, 0.06), (0.35, 0.35, 0.36), (0.60, 0.52, 0.40))
_SKIN = ((0.85, 0.67, 0.55), (0.62, 0.45, 0.33), (0.36, 0.24, 0.17))


def _jitter(
    rng: np.random.Generator, colour: Sequence[float], amount: float = 0.05
) -> tuple[float, float, float]:
    c = np.clip(np.asarray(colour) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def _pick(rng: np.random.Generator, options: Sequence) -> object:
    return options[int(rng.integers(len(options)))]


# ------------------------------------------------------------------------------------------ object builders
def _placed_box(
    x: float, y: float, yaw: float, ground_z: float, lx: float, ly: float, z0: float, z1: float,
    length: float, width: float, colour: tuple[float, float, float], material: str = "plain",
) -> Part:  # fmt: skip
    """Box part given in the object's frame (lx forward, ly left, z0..z1 above ground)."""
    c, s = math.cos(yaw), math.sin(yaw)
    centre = (x + c * lx - s * ly, y + s * lx + c * ly, ground_z + (z0 + z1) / 2.0)
    return Part("box", centre, (length, width, z1 - z0), yaw, colour, material)


def make_vehicle(
    cls: str,
    x: float,
    y: float,
    yaw: float,
    size: tuple[float, float, float],
    ground_z: float,
    colour: tuple[float, float, float],
    second_colour: tuple[float, float, float] | None = None,
) -> SceneObject:
    """A Car, Bus or Truck of ``size`` (length, width, height) standing on the ground at (x, y), heading yaw.

    The parts mimic what makes a vehicle recognisable: body colour, a dark window band, dark wheels and
    under-body, head/tail lights; a truck is a cab plus a cargo box in ``second_colour``.
    """
    length, width, height = (float(v) for v in size)
    parts: list[Part] = []

    def box(lx, ly, z0, z1, ln, wd, col):
        parts.append(_placed_box(x, y, yaw, ground_z, lx, ly, z0, z1, ln, wd, col))

    if cls == "Car":
        belt, roof = 0.62 * height, 0.94 * height
        cabin_len, cabin_x = 0.56 * length, -0.06 * length
        box(0.0, 0.0, 0.0, 0.30, length - 0.50, width - 0.08, _TYRE)
        box(0.0, 0.0, 0.30, belt, length - 0.06, width, colour)
        box(cabin_x, 0.0, belt, roof, cabin_len, width - 0.12, _GLASS)
        box(cabin_x, 0.0, roof, height, cabin_len - 0.10, width - 0.18, colour)
        light_z0, light_z1 = belt - 0.20, belt - 0.06
    elif cls == "Bus":
        box(0.0, 0.0, 0.0, 0.45, length - 0.4, width - 0.06, _TYRE)
        box(0.0, 0.0, 0.45, 1.10, length - 0.06, width, colour)
        box(0.0, 0.0, 1.10, height - 0.40, length - 0.08, width - 0.04, _GLASS)
        box(0.0, 0.0, height - 0.40, height, length - 0.06, width, colour)
        light_z0, light_z1 = 0.55, 0.75
    elif cls == "Truck":
        cab = min(2.2, 0.32 * length)
        cab_x = length / 2.0 - 0.03 - cab / 2.0
        cargo = length - cab - 0.25
        cargo_x = -length / 2.0 + cargo / 2.0
        box(0.0, 0.0, 0.0, 0.55, length - 0.30, width - 0.10, _TYRE)
        box(cab_x, 0.0, 0.55, 1.55, cab, width, colour)
        box(cab_x + 0.05, 0.0, 1.55, 2.25, cab - 0.25, width - 0.06, _GLASS)
        box(cab_x, 0.0, 2.25, 2.55, cab, width, colour)
        box(cargo_x, 0.0, 0.55, 1.00, cargo, width - 0.40, _TYRE)
        box(cargo_x, 0.0, 1.00, height, cargo, width, second_colour or _CARGO_COLOURS[0])
        light_z0, light_z1 = 0.65, 0.85
    else:
        raise ValueError(f"make_vehicle: unknown vehicle class {cls!r}; expected one of {L.VEHICLE_CLASSES}")
    # Lights sit in the 3 cm the body leaves free at each end, so they stay inside the label box.
    for side in (-1.0, 1.0):
        front_x, rear_x = length / 2.0 - 0.015, -length / 2.0 + 0.015
        ly = side * (width / 2.0 - 0.28)
        box(front_x, ly, light_z0, light_z1, 0.03, 0.30, (0.95, 0.95, 0.85))
        box(rear_x, ly, light_z0, light_z1, 0.03, 0.30, (0.70, 0.04, 0.03))
    label = (x, y, ground_z + height / 2.0, length, width, height, yaw)
    return SceneObject(cls, tuple(float(v) for v in label), tuple(parts))


def _pedestrian(rng, x, y, yaw, ground_z) -> SceneObject:
    ln, wd, h = rng.uniform(0.45, 0.65), rng.uniform(0.50, 0.70), rng.uniform(1.55, 1.90)
    torso = _jitter(rng, _pick(rng, _CAR_COLOURS[:8] + ((0.75, 0.2, 0.3), (0.2, 0.5, 0.4)))[0], 0.1)
    parts = [
        _placed_box(
            x,
            y,
            yaw,
            ground_z,
            0.0,
            0.0,
            0.0,
            0.47 * h,
            0.6 * ln,
            0.8 * wd,
            _jitter(rng, _pick(rng, _TROUSERS)),
        ),
        _placed_box(x, y, yaw, ground_z, 0.0, 0.0, 0.47 * h, 0.84 * h, ln, wd, torso),
        Part("sphere", (x, y, ground_z + 0.84 * h + 0.12), (0.22, 0.22, 0.22), 0.0, _pick(rng, _SKIN)),
    ]
    return SceneObject("Pedestrian", (x, y, ground_z + h / 2, ln, wd, h, yaw), tuple(parts))


def _cyclist(rng, x, y, yaw, ground_z) -> SceneObject:
    ln, wd, h = rng.uniform(1.6, 1.8), 0.6, rng.uniform(1.6, 1.8)
    c, s = math.cos(yaw), math.sin(yaw)
    head = (x - 0.05 * c, y - 0.05 * s, ground_z + 0.84 * h + 0.12)
    parts = [
        _placed_box(x, y, yaw, ground_z, 0.0, 0.0, 0.05, 0.95, ln, 0.12, (0.05, 0.05, 0.06)),
        _placed_box(
            x, y, yaw, ground_z, -0.1, 0.0, 0.95, 0.84 * h, 0.45, 0.5, _jitter(rng, _pick(rng, _BUS_COLOURS))
        ),
        Part("sphere", head, (0.22, 0.22, 0.22), 0.0, _pick(rng, _SKIN)),
    ]
    return SceneObject("Cyclist", (x, y, ground_z + h / 2, ln, wd, h, yaw), tuple(parts))


def _pole(rng, x, y, ground_z) -> SceneObject:
    r, h = rng.uniform(0.08, 0.14), rng.uniform(4.5, 9.0)
    part = Part("cylinder", (x, y, ground_z + h / 2), (2 * r, 2 * r, h), 0.0, _pick(rng, _POLES))
    return SceneObject("Pole", (x, y, ground_z + h / 2, 2 * r, 2 * r, h, 0.0), (part,))


def _tree(rng, x, y, ground_z) -> SceneObject:
    rt, th, rc = rng.uniform(0.15, 0.3), rng.uniform(1.8, 3.2), rng.uniform(1.2, 2.8)
    top = th + 1.5 * rc
    parts = (
        Part("cylinder", (x, y, ground_z + (th + 0.5 * rc) / 2), (2 * rt, 2 * rt, th + 0.5 * rc), 0.0, _TRUNK),
        Part("sphere", (x, y, ground_z + th + 0.5 * rc), (2 * rc, 2 * rc, 2 * rc), 0.0,
             _jitter(rng, _pick(rng, _CROWNS)), "foliage"),
    )  # fmt: skip
    return SceneObject("Tree", (x, y, ground_z + top / 2, 2 * rc, 2 * rc, top, 0.0), parts)


# ------------------------------------------------------------------------------------------ placement
def _rect(x: float, y: float, length: float, width: float, yaw: float, margin: float = 0.0) -> np.ndarray:
    """(4, 2) corners of a footprint rectangle grown by ``margin`` on every side."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2.0 + margin, width / 2.0 + margin
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


class _Placer:
    """Keeps the footprints placed so far and refuses overlapping ones."""

    def __init__(self, roads: Sequence[Road]) -> None:
        self.roads = roads
        self.footprints: list[np.ndarray] = []

    def free(self, rect: np.ndarray) -> bool:
        return not any(_rects_overlap(rect, other) for other in self.footprints)

    def off_road(self, rect: np.ndarray, clearance: float) -> bool:
        """True when the footprint keeps ``clearance`` metres outside every carriageway."""
        for road in self.roads:
            _, across = road.local(rect[:, 0], rect[:, 1])
            limit = road.half_width + clearance
            if not (across.min() > limit or across.max() < -limit):
                return False
        return True

    def add(self, rect: np.ndarray) -> None:
        self.footprints.append(rect)


def _sample_roads(rng: np.random.Generator) -> tuple[Road, ...]:
    lanes = int(rng.choice([2, 2, 2, 4]))
    lane_w = rng.uniform(3.1, 3.7)
    # The ego drives in a left-hand lane (UK traffic): its lane centre lies left of the centre line.
    ego_lane = int(rng.integers(lanes // 2))
    ego_across = (ego_lane + 0.5) * lane_w + rng.normal(0.0, 0.2)
    heading = rng.normal(0.0, 0.06) if rng.random() < 0.85 else rng.uniform(-0.6, 0.6)
    main = Road(heading, -ego_across, lanes, lane_w, rng.uniform(1.8, 3.5), bool(rng.random() < 0.3))
    roads = [main]
    if rng.random() < 0.3:  # a junction: a perpendicular road crossing ahead or behind
        along = rng.uniform(12.0, 45.0) * (1 if rng.random() < 0.7 else -1)
        roads.append(Road(heading + math.pi / 2, -along, 2, rng.uniform(3.0, 3.5), rng.uniform(1.5, 3.0)))
    return tuple(roads)


def _sample_vehicles(rng, roads, placer, ground_z, objects) -> None:
    count = int(min(15, rng.poisson(7.0)))
    placed, tries = 0, 0
    while placed < count and tries < 40 * count + 40:
        tries += 1
        cls = str(rng.choice(["Car", "Bus", "Truck"], p=[0.80, 0.08, 0.12]))
        if cls == "Car":
            size = (rng.uniform(4.2, 4.9), rng.uniform(1.7, 2.0), rng.uniform(1.4, 1.7))
            colour = _jitter(rng, _CAR_COLOURS[rng.choice(len(_CAR_COLOURS), p=_car_weights())][0])
            second = None
        elif cls == "Bus":
            size = (rng.uniform(10.0, 12.0), rng.uniform(2.45, 2.55), rng.uniform(2.9, 3.2))
            colour, second = _jitter(rng, _pick(rng, _BUS_COLOURS)), None
        else:
            size = (rng.uniform(6.0, 9.0), rng.uniform(2.3, 2.5), rng.uniform(2.9, 3.4))
            colour, second = _jitter(rng, _pick(rng, _CAB_COLOURS)), _jitter(rng, _pick(rng, _CARGO_COLOURS))
        road = roads[0] if len(roads) == 1 or rng.random() < 0.75 else roads[1]
        mode = rng.random()
        along = rng.uniform(-MAX_VEHICLE_RANGE_M, MAX_VEHICLE_RANGE_M)
        if mode < 0.65:  # driving in a lane: left half with the road, right half oncoming
            lane = int(rng.integers(road.lanes))
            across = (lane + 0.5 - road.lanes / 2.0) * road.lane_width + rng.normal(0.0, 0.25)
            yaw = road.heading + (0.0 if across > 0 else math.pi) + rng.normal(0.0, 0.04)
        elif mode < 0.9:  # parked at the kerb, facing the traffic of that side (mostly)
            side = 1.0 if rng.random() < 0.5 else -1.0
            across = side * (road.half_width - size[1] / 2.0 - rng.uniform(0.1, 0.4))
            yaw = road.heading + (0.0 if side > 0 else math.pi) + (math.pi if rng.random() < 0.15 else 0.0)
            yaw += rng.normal(0.0, 0.03)
        else:  # off-road: a car park or a driveway, any heading
            side = 1.0 if rng.random() < 0.5 else -1.0
            across = side * (road.half_width + road.pavement + rng.uniform(2.0, 14.0))
            yaw = rng.uniform(-math.pi, math.pi)
        x, y = road.world(along, across)
        if math.hypot(x, y) > MAX_VEHICLE_RANGE_M:
            continue
        rect = _rect(x, y, size[0], size[1], yaw)
        if not placer.free(_rect(x, y, size[0], size[1], yaw, margin=0.35)):
            continue
        placer.add(rect)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        objects.append(make_vehicle(cls, *_r(x, y, yaw), _r(*size), ground_z, colour, second))
        placed += 1


def _car_weights() -> np.ndarray:
    w = np.array([wt for _, wt in _CAR_COLOURS])
    return w / w.sum()


def _r(*values: float) -> tuple[float, ...]:
    # Label files carry millimetre precision; the renderer uses the same rounded numbers.
    return tuple(round(float(v), 3) for v in values)


def _sample_buildings(rng, roads, placer, ground_z, objects) -> None:
    main = roads[0]
    # Buildings (unlabelled) line both sides behind the pavement.
    for side in (-1.0, 1.0):
        along = -80.0 + rng.uniform(0.0, 10.0)
        while along < 80.0:
            length = rng.uniform(8.0, 25.0)
            if rng.random() < 0.7:
                depth, height = rng.uniform(8.0, 18.0), rng.uniform(4.0, 16.0)
                setback = main.half_width + main.pavement + rng.uniform(1.0, 9.0)
                across = side * (setback + depth / 2.0)
                x, y = main.world(along + length / 2.0, across)
                rect = _rect(x, y, length, depth, main.heading)
                if placer.off_road(rect, 1.0) and placer.free(rect):
                    placer.add(rect)
                    colour = _jitter(rng, _pick(rng, _FACADES), 0.08)
                    part = Part("box", (x, y, ground_z + height / 2), (length, depth, height), main.heading,
                                colour, "facade")  # fmt: skip
                    objects.append(SceneObject("Building", (x, y, ground_z + height / 2, length, depth, height,
                                                            main.heading), (part,), labelled=False))  # fmt: skip
            along += length + rng.uniform(2.0, 12.0)
    # Hedges and low walls (unlabelled) along the back of the pavement.
    for _ in range(int(rng.integers(0, 4))):
        side = 1.0 if rng.random() < 0.5 else -1.0
        length, height = rng.uniform(4.0, 15.0), rng.uniform(0.6, 1.6)
        across = side * (main.half_width + main.pavement + 0.5)
        x, y = main.world(rng.uniform(-50, 50), across)
        rect = _rect(x, y, length, 0.7, main.heading)
        if placer.off_road(rect, 0.2) and placer.free(rect):
            placer.add(rect)
            green = rng.random() < 0.6
            colour = _jitter(rng, _pick(rng, _CROWNS) if green else _pick(rng, _FACADES), 0.08)
            part = Part("box", (x, y, ground_z + height / 2), (length, 0.7, height), main.heading, colour,
                        "foliage" if green else "plain")  # fmt: skip
            objects.append(SceneObject("Hedge", (x, y, ground_z + height / 2, length, 0.7, height, main.heading),
                                       (part,), labelled=False))  # fmt: skip


def _sample_street_furniture(rng, roads, placer, ground_z, objects) -> None:
    main = roads[0]

    def try_place(make, along_range, across_fn, size, tries=12):
        for _ in range(tries):
            along = rng.uniform(*along_range)
            across = across_fn()
            road = main if len(roads) == 1 or rng.random() < 0.8 else roads[1]
            x, y = road.world(along, across)
            if math.hypot(x, y) < 3.0 or math.hypot(x, y) > 70.0:
                continue
            yaw = rng.uniform(-math.pi, math.pi)
            rect = _rect(x, y, size, size, yaw, margin=0.2)
            if placer.free(rect):
                placer.add(rect)
                objects.append(make(x, y, yaw))
                return

    def kerbside(lo, hi):
        return lambda: (1.0 if rng.random() < 0.5 else -1.0) * (main.half_width + rng.uniform(lo, hi))

    for _ in range(int(rng.integers(0, 7))):
        try_place(
            lambda x, y, yaw: _tree(rng, *_r(x, y), ground_z), (-60, 60), kerbside(main.pavement, 9.0), 4.0
        )
    for _ in range(int(rng.integers(0, 7))):
        try_place(lambda x, y, yaw: _pole(rng, *_r(x, y), ground_z), (-55, 55), kerbside(0.4, 1.0), 0.4)
    for _ in range(int(rng.integers(0, 7))):
        crossing = rng.random() < 0.2
        across = (lambda: rng.uniform(-main.half_width, main.half_width)) if crossing else kerbside(0.3, 2.5)
        try_place(lambda x, y, yaw: _pedestrian(rng, *_r(x, y, yaw), ground_z), (-40, 40), across, 0.8)
    for _ in range(int(rng.integers(0, 3))):

        def make_cyclist(x, y, yaw):
            heading = main.heading + (0.0 if main.local(x, y)[1] > 0 else math.pi)
            return _cyclist(rng, *_r(x, y, heading), ground_z)

        try_place(make_cyclist, (-45, 45), kerbside(-1.0, -0.6), 1.8)


def _ego_parts(ground_z: float) -> tuple[Part, ...]:
    """The ego car's body under the camera mast (its roof is what the lower lens edge sees, §3.6)."""
    roof = _placed_box(0.0, 0.0, 0.0, ground_z, -0.3, 0.0, 1.10, 1.45, 2.4, 1.6, (0.16, 0.17, 0.19))
    body = _placed_box(0.0, 0.0, 0.0, ground_z, -0.3, 0.0, 0.30, 1.10, 4.6, 1.85, (0.16, 0.17, 0.19))
    return (roof, body)


def sample_scene(rng: np.random.Generator) -> Scene:
    """Draw one street scene (roads, vehicles, distractors, light, sensor settings) from ``rng``."""
    height = round(float(rng.uniform(1.9, 2.3)), 3)
    ground_z = -height
    roads = _sample_roads(rng)
    placer = _Placer(roads)
    placer.add(_rect(-0.3, 0.0, 4.6, 1.85, 0.0, margin=0.8))  # keep everything off the ego car
    # Buildings first (they define the street), then vehicles, then the small distractors in the gaps.
    objects: list[SceneObject] = []
    _sample_buildings(rng, roads, placer, ground_z, objects)
    _sample_vehicles(rng, roads, placer, ground_z, objects)
    _sample_street_furniture(rng, roads, placer, ground_z, objects)
    # Vehicles then distractors, shuffled within the labelled objects like an annotation export.
    labelled = [o for o in objects if o.labelled]
    unlabelled = [o for o in objects if not o.labelled]
    order = rng.permutation(len(labelled))
    objects = [labelled[i] for i in order] + unlabelled

    overcast = rng.random() < 0.35
    sun_el = math.radians(rng.uniform(15.0, 70.0))
    sun_az = rng.uniform(-math.pi, math.pi)
    sun = (math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el))
    bright = rng.uniform(0.8, 1.15)
    if overcast:
        zenith, horizon = np.array([0.62, 0.64, 0.68]), np.array([0.82, 0.82, 0.84])
        ambient, diffuse = rng.uniform(0.65, 0.85), rng.uniform(0.10, 0.25)
    else:
        zenith, horizon = np.array([0.24, 0.44, 0.85]), np.array([0.70, 0.80, 0.93])
        ambient, diffuse = rng.uniform(0.35, 0.50), rng.uniform(0.55, 0.80)
    warm = max(0.0, 1.0 - math.degrees(sun_el) / 35.0) * 0.15  # low sun is warmer
    light = (1.0 + warm, 1.0, 1.0 - warm)
    lat = 54.7753 + rng.uniform(-0.02, 0.02)
    lon = -1.5849 + rng.uniform(-0.03, 0.03)
    yaw = roads[0].heading + rng.uniform(-math.pi, math.pi)
    oxts = (
        lat,
        lon,
        rng.uniform(40.0, 110.0),
        rng.normal(0, 0.01),
        rng.normal(0, 0.02),
        math.remainder(yaw, 2 * math.pi),
    )
    return Scene(
        camera_height=height,
        roads=roads,
        objects=tuple(objects),
        ego=_ego_parts(ground_z),
        sun=sun,
        ambient=float(ambient),
        diffuse=float(diffuse),
        light_colour=light,
        sky_zenith=tuple(float(v) for v in np.clip(zenith * bright, 0, 1)),
        sky_horizon=tuple(float(v) for v in np.clip(horizon * bright, 0, 1)),
        asphalt=_jitter(rng, (0.30, 0.30, 0.32), 0.12),
        verge=_jitter(rng, _pick(rng, ((0.22, 0.38, 0.13), (0.30, 0.40, 0.16), (0.40, 0.38, 0.30))), 0.08),
        pavement_colour=_jitter(rng, (0.56, 0.54, 0.51), 0.08),
        fog_m=float(rng.uniform(400.0, 1500.0)),
        exposure=float(rng.uniform(0.78, 1.22)),
        white_balance=_jitter(rng, (1.0, 1.0, 1.0), 0.06),
        vignetting=float(rng.uniform(0.0, 0.35)),
        noise_sigma=float(rng.uniform(1.0, 4.0)),
        noise_seed=int(rng.integers(2**31)),
        blur_sigma=float(rng.uniform(0.45, 0.8)),
        oxts=oxts,
    )


def frame_scene(seed: int, index: int) -> Scene:
    """The scene of frame ``index`` of a set generated with ``seed`` (independent of every other frame)."""
    return sample_scene(np.random.default_rng([int(seed), int(index)]))


# ================================================================================================ ray casting
@dataclass
class _RayBundle:
    """Rays sorted by culling tile: each tile has a mean direction and an angular radius."""

    dirs: np.ndarray  # (N, 3) float32 unit rays, sorted by tile
    order: np.ndarray  # (N,) int64 flat output position of each sorted ray
    tile_dir: np.ndarray  # (T, 3) float64
    tile_radius: np.ndarray  # (T,) float64 radians
    starts: np.ndarray  # (T,) int64
    counts: np.ndarray  # (T,) int64
    _slope: np.ndarray | None = None  # (N, 2) x/−z, y/−z of descending rays, built on first use

    @classmethod
    def build(cls, dirs: np.ndarray, positions: np.ndarray, tiles: np.ndarray) -> _RayBundle:
        order = np.argsort(tiles, kind="stable")
        dirs = np.ascontiguousarray(dirs[order], dtype=np.float32)
        tiles = tiles[order]
        uniq, starts, counts = np.unique(tiles, return_index=True, return_counts=True)
        sums = np.add.reduceat(dirs.astype(np.float64), starts, axis=0)
        tile_dir = sums / np.linalg.norm(sums, axis=1, keepdims=True)
        cos = np.einsum("ij,ij->i", dirs, np.repeat(tile_dir, counts, axis=0).astype(np.float32))
        min_cos = np.minimum.reduceat(cos.astype(np.float64), starts)
        radius = np.arccos(np.clip(min_cos, -1.0, 1.0)) + 1e-3
        del uniq
        return cls(dirs, positions[order].astype(np.int64), tile_dir, radius, starts.astype(np.int64),
                   counts.astype(np.int64))  # fmt: skip

    def select_below(self, x0: float, x1: float, y0: float, y1: float, z_top: float) -> np.ndarray:
        """Indices of the descending rays that cross the plane ``z_top`` < 0 inside [x0, x1] × [y0, y1].

        Exact for a body below the camera whose footprint contains the origin: a ray's (x, y) only moves
        away from the origin as it descends, so a ray outside the rectangle at ``z_top`` stays outside.
        """
        if z_top >= 0:
            return np.arange(len(self.dirs))
        if self._slope is None:
            with np.errstate(divide="ignore", invalid="ignore"):
                down = self.dirs[:, 2] < 0
                self._slope = np.where(down[:, None], self.dirs[:, :2] / -self.dirs[:, 2:3], np.inf)
        p = self._slope * np.float32(-z_top)
        ok = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
        return np.nonzero(ok)[0]

    def select(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the rays that may hit a sphere (centre, radius) around an object."""
        dist = float(np.linalg.norm(centre))
        if dist <= radius:
            return np.arange(len(self.dirs))
        beta = math.asin(radius / dist)
        ang = np.arccos(np.clip(self.tile_dir @ (centre / dist), -1.0, 1.0))
        sel = np.nonzero(ang <= self.tile_radius + beta)[0]
        if sel.size == 0:
            return np.zeros(0, dtype=np.int64)
        counts = self.counts[sel]
        first = np.cumsum(counts) - counts
        return np.repeat(self.starts[sel] - first, counts) + np.arange(int(counts.sum()))


def _hit_part(part: Part, d: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, ...]:
    """Rays (from the origin) against one primitive, keeping only hits nearer than ``depth``.

    Returns (which, t, world normal, albedo) for the rays ``d[which]`` that hit closer than before.
    """
    cx, cy, cz = part.center
    sx, sy, sz = part.size
    f32 = np.float32
    if part.shape == "box":
        c, s = math.cos(part.yaw), math.sin(part.yaw)
        o = (-(c * cx + s * cy), -(-s * cx + c * cy), -cz)
        half = (sx / 2, sy / 2, sz / 2)
        dl = (c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2])
        near = far = None
        tmins = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(3):
                inv = 1.0 / dl[k]
                t1, t2 = (f32(-half[k] - o[k])) * inv, (f32(half[k] - o[k])) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                tmins.append(lo)
                near = lo if near is None else np.maximum(near, lo)
                far = hi if far is None else np.minimum(far, hi)
        which = np.nonzero((near <= far) & (near > _EPS) & (near < depth))[0]
        t = near[which]
        axis = np.where(t == tmins[0][which], 0, np.where(t == tmins[1][which], 1, 2))
        dlw = np.stack([comp[which] for comp in dl], axis=1)
        nl = np.zeros_like(dlw)
        rows = np.arange(len(which))
        nl[rows, axis] = -np.sign(dlw[rows, axis])
        normal = np.stack((c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]), axis=1)
        albedo = None
        if part.material != "plain":
            albedo = _albedo(part, np.asarray(o, f32) + t[:, None] * dlw, axis, np.asarray(half, f32))
    elif part.shape == "cylinder":
        r, hz = sx / 2, sz / 2
        a = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        b = d[:, 0] * f32(cx) + d[:, 1] * f32(cy)
        disc = b * b - a * f32(cx * cx + cy * cy - r * r)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (b - np.sqrt(disc)) / a
            z = t * d[:, 2]
            which = np.nonzero((t > _EPS) & (t < depth) & (z >= cz - hz) & (z <= cz + hz))[0]
        t = t[which]
        p = t[:, None] * d[which, :2] - np.array([cx, cy], f32)
        normal = np.concatenate((p / f32(r), np.zeros((len(which), 1), f32)), axis=1)
        albedo = None
    else:
        r = sx / 2
        centre = np.array(part.center, dtype=f32)
        b = d @ centre
        disc = b * b - f32(float(centre @ centre) - r * r)
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(disc)
            which = np.nonzero((t > _EPS) & (t < depth))[0]
        t = t[which]
        p = t[:, None] * d[which] - centre
        normal = p / f32(r)
        albedo = _albedo(part, p, None, None) if part.material != "plain" else None
    if albedo is None:
        albedo = np.broadcast_to(np.asarray(part.colour, dtype=f32), (len(which), 3))
    return which, t.astype(f32), normal.astype(f32), albedo


def _albedo(part: Part, p: np.ndarray, axis: np.ndarray | None, half: np.ndarray | None) -> np.ndarray:
    """Textured albedo at local hit points ``p`` (box: relative to the centre; sphere: from the centre)."""
    base = np.asarray(part.colour, dtype=np.float32)
    if part.material == "foliage":
        # Cheap leafy mottling: a product of sines of the hit position.
        k = 3.1
        m = np.sin(k * p[:, 0] + 1.3) * np.sin(k * p[:, 1] + 0.7) * np.sin(k * p[:, 2] + 2.1)
        return base[None] * (0.85 + 0.3 * m)[:, None]
    # Facade: a grid of dark windows on the walls, a darker flat roof.
    z = p[:, 2] + half[2]
    u = np.where(axis == 0, p[:, 1] + half[1], p[:, 0] + half[0])
    window = ((u % 3.5) > 0.9) & ((u % 3.5) < 2.6) & ((z % 3.0) > 0.9) & ((z % 3.0) < 2.3) & (z > 0.8)
    window &= z < 2 * half[2] - 0.5
    out = np.where(window[:, None], np.asarray(_GLASS, np.float32)[None] * 1.4, base[None])
    return np.where((axis == 2)[:, None], base[None] * 0.55, out)


def _ground_albedo(scene: Scene, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Albedo of ground points: verge, pavement, kerb, asphalt, lane markings (vectorised)."""
    n = len(gx)
    noise = 0.5 + 0.25 * np.sin(0.37 * gx + 1.7 * np.sin(0.23 * gy)) + 0.25 * np.sin(1.9 * gy + 0.8 * gx)
    albedo = np.asarray(scene.verge, np.float32)[None] * (0.8 + 0.3 * noise)[:, None]
    layers = []
    for road in scene.roads:
        along, across = road.local(gx, gy)
        a = np.abs(across)
        hw = road.half_width
        layers.append((road, along, a))
        pave = a < hw + road.pavement
        albedo[pave] = np.asarray(scene.pavement_colour, np.float32) * (0.93 + 0.1 * noise[pave, None])
        kerb = (a >= hw) & (a < hw + 0.22)
        albedo[kerb] = (0.68, 0.67, 0.65)
    for road, _, a in layers:
        surface = a < road.half_width
        albedo[surface] = np.asarray(scene.asphalt, np.float32) * (0.9 + 0.15 * noise[surface, None])
    paint = np.asarray((0.86, 0.86, 0.84), np.float32)
    for i, (road, along, a) in enumerate(layers):
        hw = road.half_width
        others = np.zeros(n, dtype=bool)
        for j, (o_road, _, o_a) in enumerate(layers):
            if j != i:
                others |= o_a < o_road.half_width + 0.5
        dashed = (along % 9.0) < 3.0
        lines = (a < 0.07) & dashed  # centre line
        for k in range(1, road.lanes // 2):
            lines |= (np.abs(a - k * road.lane_width) < 0.06) & dashed
        edge = np.abs(a - (hw - 0.30)) < 0.06
        lines = (lines & ~others if i > 0 else lines) | (edge & ~others)
        albedo[lines] = paint
        if road.yellow_edges:
            yellow = (np.abs(a - (hw - 0.12)) < 0.05) & ~others
            albedo[yellow] = (0.80, 0.66, 0.12)
    return albedo


@dataclass
class _Hits:
    """Nearest hit per ray: depth, object id (0 = none), albedo, normal; ground flag."""

    depth: np.ndarray
    inst: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    ground: np.ndarray


def _cast(scene: Scene, bundle: _RayBundle) -> _Hits:
    """Z-buffered nearest hit of every ray of ``bundle`` against ground, ego body and objects."""
    d = bundle.dirs
    n = len(d)
    down = d[:, 2] < -1e-6
    depth = np.full(n, np.inf, dtype=np.float32)
    depth[down] = scene.ground_z / d[down, 2]
    ground = down.copy()
    albedo = np.zeros((n, 3), dtype=np.float32)
    gi = np.nonzero(down)[0]
    gx, gy = depth[gi] * d[gi, 0], depth[gi] * d[gi, 1]
    albedo[gi] = _ground_albedo(scene, gx, gy)
    normal = np.zeros((n, 3), dtype=np.float32)
    normal[:, 2] = 1.0
    inst = np.zeros(n, dtype=np.int32)

    def draw(parts: Sequence[Part], centre: np.ndarray | None, radius: float, oid: int, idx=None) -> None:
        if idx is None:
            idx = bundle.select(centre, radius)
        if idx.size == 0:
            return
        sub = d[idx]
        for part in parts:
            which, t, nrm, alb = _hit_part(part, sub, depth[idx])
            if which.size == 0:
                continue
            w = idx[which]
            depth[w] = t
            inst[w] = oid
            normal[w] = nrm
            albedo[w] = alb
            ground[w] = False

    for obj_id, obj in enumerate(scene.objects, start=1):
        x, y, z, dx, dy, dz, _ = obj.box
        draw(obj.parts, np.array([x, y, z]), 0.5 * math.sqrt(dx * dx + dy * dy + dz * dz) + 0.05, obj_id)
    if scene.ego:
        draw(scene.ego, None, 0.0, 0, idx=bundle.select_below(*_ego_extent(scene.ego)))
    return _Hits(depth, inst, albedo, normal, ground)


def _ego_extent(parts: Sequence[Part]) -> tuple[float, float, float, float, float]:
    """(x0, x1, y0, y1, z_top) bounding the (axis-aligned) ego parts, grown by 5 cm."""
    lo = np.min([np.asarray(p.center) - np.abs(np.asarray(p.size)) / 2 for p in parts], axis=0) - 0.05
    hi = np.max([np.asarray(p.center) + np.abs(np.asarray(p.size)) / 2 for p in parts], axis=0) + 0.05
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(hi[2])


def _shadow_factor(scene: Scene, bundle: _RayBundle, hits: _Hits) -> tuple[np.ndarray, np.ndarray]:
    """Per-ray (direct-light factor, ambient factor) on the ground from cast and contact shadows."""
    n = len(bundle.dirs)
    direct = np.ones(n, dtype=np.float32)
    ambient = np.ones(n, dtype=np.float32)
    sun = np.asarray(scene.sun)
    step = sun[:2] / max(sun[2], 0.2)
    casters = [o for o in scene.objects if o.labelled and o.cls not in ("Pole",)]
    casters += [o for o in scene.objects if not o.labelled and o.box[5] < 2.0]
    for obj in casters:
        x, y, _, dx, dy, dz, yaw = obj.box
        shift = step * dz
        centre = np.array([x - shift[0] / 2, y - shift[1] / 2, scene.ground_z])
        radius = 0.5 * math.hypot(dx, dy) + 0.5 * float(np.linalg.norm(shift)) + 0.6
        idx = bundle.select(centre, radius)
        if idx.size == 0:
            continue
        idx = idx[hits.ground[idx]]
        if idx.size == 0:
            continue
        p = hits.depth[idx, None] * bundle.dirs[idx, :2]
        c, s = math.cos(yaw), math.sin(yaw)
        shadowed = np.zeros(len(idx), dtype=bool)
        for k in np.linspace(0.0, 1.0, 6):
            q = p + k * shift
            lx = (q[:, 0] - x) * c + (q[:, 1] - y) * s
            ly = -(q[:, 0] - x) * s + (q[:, 1] - y) * c
            shadowed |= (np.abs(lx) < dx / 2 + 0.05) & (np.abs(ly) < dy / 2 + 0.05)
        lx = (p[:, 0] - x) * c + (p[:, 1] - y) * s
        ly = -(p[:, 0] - x) * s + (p[:, 1] - y) * c
        under = (np.abs(lx) < dx / 2 + 0.25) & (np.abs(ly) < dy / 2 + 0.25)
        direct[idx[shadowed]] = 0.0
        ambient[idx[under]] *= 0.55
    return direct, ambient


def _shade(scene: Scene, bundle: _RayBundle, hits: _Hits) -> np.ndarray:
    """Lit, fogged linear colour (N, 3) in [0, ~1.3] before exposure and sensor effects."""
    d = bundle.dirs
    sun = np.asarray(scene.sun, dtype=np.float32)
    direct, amb = _shadow_factor(scene, bundle, hits)
    lambert = np.clip(hits.normal @ sun, 0.0, None) * direct
    light = (scene.ambient * amb + scene.diffuse * lambert)[:, None] * np.asarray(
        scene.light_colour, np.float32
    )
    colour = hits.albedo * light
    sky = ~np.isfinite(hits.depth)
    up = np.sqrt(np.clip(d[sky, 2], 0.0, 1.0))[:, None]
    zen, hor = np.asarray(scene.sky_zenith, np.float32), np.asarray(scene.sky_horizon, np.float32)
    glow = np.clip((d[sky] @ sun - 0.97) / 0.03, 0.0, 1.0)[:, None] ** 2
    colour[sky] = hor + (zen - hor) * up + glow * (1.2 - hor)
    fog = np.exp(-np.where(sky, 0.0, hits.depth) / scene.fog_m)[:, None]
    colour = np.where(sky[:, None], colour, colour * fog + hor * (1.0 - fog))
    return colour


# ------------------------------------------------------------------------------------------ camera rays
_CAMERA_CACHE: dict[tuple, tuple[_RayBundle, np.ndarray, np.ndarray]] = {}


def _camera_key(camera: DualFisheyeCamera, image_size: tuple[int, int]) -> tuple:
    def as_tuple(t: object) -> tuple[float, ...] | None:
        return None if t is None else tuple(np.asarray(t, dtype=np.float64).ravel().tolist())

    return (camera.poly_front, camera.poly_rear, camera.center_front, camera.center_rear, camera.max_angle,
            as_tuple(camera.rotation), as_tuple(camera.translation), tuple(image_size))  # fmt: skip


def _camera_bundle(
    camera: DualFisheyeCamera, image_size: tuple[int, int]
) -> tuple[_RayBundle, np.ndarray, np.ndarray]:
    """Rays through the pixel centres of the upright frame (inside the lens circles), culling tiles, lens radius."""
    key = _camera_key(camera, image_size)
    if key not in _CAMERA_CACHE:
        h, w = image_size
        py, px = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        # Pixel centres in grid_sample coordinates (align_corners=False), independent of camera.image_size.
        uv = torch.from_numpy(np.stack(((2 * px + 1) / w - 1, (2 * py + 1) / h - 1), axis=-1))
        inside = camera.in_lens(uv).numpy().reshape(-1)
        rays = camera.unproject(uv).numpy().reshape(-1, 3)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        pos = np.nonzero(inside)[0]
        tiles_per_row = (w + _TILE - 1) // _TILE
        tile = (pos // w // _TILE) * tiles_per_row + (pos % w) // _TILE
        bundle = _RayBundle.build(rays[pos], pos, tile)
        # Radius inside each lens (for vignetting): lens-local r of every in-lens pixel.
        xg, yg = uv[..., 0].numpy().reshape(-1), uv[..., 1].numpy().reshape(-1)
        u = np.where(xg > 0, 2 * xg - 1, 2 * xg + 1)
        radius = np.sqrt(u * u + yg * yg)[bundle.order].astype(np.float32)
        _CAMERA_CACHE.clear()  # one geometry at a time is all a generation run needs
        _CAMERA_CACHE[key] = (bundle, inside.reshape(h, w), radius)
    return _CAMERA_CACHE[key]


def render_frame(
    scene: Scene, camera: DualFisheyeCamera | None = None, image_size: tuple[int, int] = REFERENCE_IMAGE_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one upright frame: (RGB uint8 (H, W, 3), instance map int32 (H, W)).

    Instance ids are 1 + the index of the object in ``scene.objects``; 0 is sky, ground, the ego car and
    the black area outside both lens circles.
    """
    h, w = int(image_size[0]), int(image_size[1])
    if w != 2 * h or h % 2:
        raise ValueError(f"image_size must be (H, 2H) with even H, like (640, 1280); got {image_size}")
    camera = camera or DualFisheyeCamera(image_size=(h, w))
    bundle, inside, lens_r = _camera_bundle(camera, (h, w))
    hits = _cast(scene, bundle)
    colour = _shade(scene, bundle, hits)
    colour *= scene.exposure * np.asarray(scene.white_balance, np.float32)
    colour *= (1.0 - scene.vignetting * lens_r**2.5)[:, None]
    img = np.zeros((h * w, 3), dtype=np.float32)
    img[bundle.order] = colour
    img = img.reshape(h, w, 3)
    if scene.blur_sigma > 0:  # optics are never pixel-sharp; also softens the ray-casting aliasing
        img = cv2.GaussianBlur(img, (0, 0), scene.blur_sigma)
    noise_rng = np.random.default_rng(scene.noise_seed)
    img += noise_rng.standard_normal(img.shape, dtype=np.float32) * np.float32(scene.noise_sigma / 255.0)
    img[~inside] = 0.0
    rgb = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    inst = np.zeros(h * w, dtype=np.int32)
    inst[bundle.order] = hits.inst
    return rgb, inst.reshape(h, w)


# ------------------------------------------------------------------------------------------ LiDAR
def lidar_rays(os1: dict) -> np.ndarray:
    """(128 · 2048, 3) unit rays of the OS1-128 in stored (staggered, row-major) order.

    Destaggered column v looks at azimuth π·(1 − 2(v + ½)/W) (forward at the centre column, left on the
    left); stored column j of ring u is destaggered column (j + shift[u]) mod W (data_and_eval.md §2.4).
    """
    fmt = os1["data_format"]
    rows, cols = int(fmt["pixels_per_column"]), int(fmt["columns_per_frame"])
    shifts = np.asarray(fmt["pixel_shift_by_row"], dtype=np.int64)
    if shifts.shape != (rows,):
        raise ValueError(f"os1 metadata: pixel_shift_by_row must list {rows} shifts, got {shifts.shape}")
    if "beam_altitude_angles" in os1:
        elev = np.radians(np.asarray(os1["beam_altitude_angles"], dtype=np.float64))
    else:
        elev = np.radians(np.linspace(LIDAR_VFOV_DEG / 2, -LIDAR_VFOV_DEG / 2, rows))
    v = (np.arange(cols)[None, :] + shifts[:, None]) % cols
    az = math.pi * (1.0 - 2.0 * (v + 0.5) / cols)
    el = np.broadcast_to(elev[:, None], az.shape)
    rays = np.stack((np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)
    return rays.reshape(-1, 3).astype(np.float32)


_LIDAR_CACHE: dict[tuple, _RayBundle] = {}


def render_lidar(scene: Scene, os1: dict | None = None) -> np.ndarray:
    """Ray-cast one OS1-128 sweep: float32 (128 · 2048, 9) ``x y z intensity t reflectivity ring ambient range``.

    Misses (sky, beyond 120 m) have x = y = z = intensity = reflectivity = range = 0; like a real sensor
    they keep their ring, time and ambient values. Range is in millimetres (§1.5).
    """
    os1 = os1 or L.default_os1_metadata()
    fmt = os1["data_format"]
    rows, cols = int(fmt["pixels_per_column"]), int(fmt["columns_per_frame"])
    key = (rows, cols, tuple(fmt["pixel_shift_by_row"]), tuple(os1.get("beam_altitude_angles", ())))
    if key not in _LIDAR_CACHE:
        rays = lidar_rays(os1)
        ring, col = np.divmod(np.arange(rows * cols), cols)
        tiles = (ring // 4) * ((cols + 31) // 32) + col // 32
        _LIDAR_CACHE.clear()
        _LIDAR_CACHE[key] = _RayBundle.build(rays, np.arange(rows * cols), tiles)
    bundle = _LIDAR_CACHE[key]
    hits = _cast(scene, bundle)
    colour = _shade(scene, bundle, hits)
    rng_m = hits.depth
    valid = np.isfinite(rng_m) & (rng_m <= LIDAR_MAX_RANGE_M)
    lum = hits.albedo @ np.array([0.3, 0.59, 0.11], np.float32)
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, bundle.dirs))
    reflectivity = np.clip(lum * 255.0, 1.0, 255.0)
    intensity = reflectivity * cos_inc * 4000.0 / np.maximum(np.where(valid, rng_m, 1.0), 2.0) ** 2
    ambient = 60.0 + 900.0 * (colour @ np.array([0.3, 0.59, 0.11], np.float32))
    out = np.zeros((rows * cols, 9), dtype=np.float32)
    r = np.where(valid, rng_m, 0.0)
    out[:, 0:3] = r[:, None] * bundle.dirs + 0.0  # + 0.0 turns the −0.0 of misses into 0.0
    out[:, 3] = np.where(valid, intensity, 0.0)
    ring, col = np.divmod(bundle.order, cols)
    out[:, 4] = col * (LIDAR_SCAN_NS / cols)  # measurement blocks are fired in stored column order
    out[:, 5] = np.where(valid, reflectivity, 0.0)
    out[:, 6] = ring
    out[:, 7] = ambient
    out[:, 8] = r * 1000.0
    result = np.zeros_like(out)
    result[bundle.order] = out
    return result


# ================================================================================================ writing
_TMP_PREFIX = ".tmp-"


def _atomic(path: Path, write: Callable[..., object], *args: object) -> None:
    """Write through ``write(tmp, *args)`` then rename, so a file that exists is complete."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{_TMP_PREFIX}{os.getpid()}-{path.name}")
    try:
        write(tmp, *args)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _frame_paths(layout: L.Layout, s: str, lidar: bool) -> list[Path]:
    paths = [layout.image_path(s), layout.label_path(s), layout.oxts_path(s)]
    return paths + ([layout.lidar_path(s)] if lidar else [])


def _png_size(path: Path) -> tuple[int, int] | None:
    """(H, W) from a PNG header, or None when the file is not a PNG."""
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def _frame_missing(
    layout: L.Layout, s: str, lidar: bool, image_size: tuple[int, int], n_points: int
) -> list[str]:
    """Modalities of frame ``s`` whose file is absent or incomplete (header, size or parse checks)."""
    missing = []
    for modality, path in zip(("image", "labels", "oxts", "ouster_points"), _frame_paths(layout, s, lidar)):
        if not path.is_file() or path.stat().st_size == 0:
            missing.append(modality)
            continue
        try:
            if modality == "image":
                ok = _png_size(path) == tuple(image_size)
            elif modality == "labels":
                ok = L.read_labels(path) is not None
            elif modality == "oxts":
                ok = L.read_oxts(path) is not None
            else:
                ok = path.stat().st_size == n_points * 4 * len(L.LIDAR_FIELDS)
        except L.DatasetFormatError:
            ok = False
        if not ok:
            missing.append(modality)
    return missing


def _render_raw(seed: int, index: int, image_size: tuple[int, int]) -> tuple[Scene, np.ndarray]:
    scene = frame_scene(seed, index)
    upright, _ = render_frame(scene, None, image_size)
    return scene, upright_to_raw(upright)


def _write_frame(
    root: str, seed: int, index: int, image_size: tuple[int, int], modalities: Sequence[str], os1: dict
) -> int:
    """Render frame ``index`` and write the files of ``modalities``; returns the index (worker entry point)."""
    layout = L.Layout(Path(root))
    s = L.stem(index)
    scene = frame_scene(seed, index)
    if "image" in modalities:
        upright, _ = render_frame(scene, None, image_size)
        _atomic(layout.image_path(s), L.write_image, upright_to_raw(upright))
    if "labels" in modalities:
        _atomic(layout.label_path(s), L.write_labels, scene.labels())
    if "oxts" in modalities:
        _atomic(layout.oxts_path(s), L.write_oxts, scene.oxts)
    if "ouster_points" in modalities:
        _atomic(layout.lidar_path(s), L.write_lidar, render_lidar(scene, os1))
    return index


def _worker_init() -> None:
    # Each worker is one process on one core; nested thread pools would only fight over the cores.
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _timestamps(n: int, modality: str) -> list[str]:
    """KITTI-raw style stamps at 10 Hz from a fixed start; the camera is triggered 12 ms after the sweep."""
    base = 1_686_650_400_000_000_000  # 2023-06-13 10:00:00 UTC in ns
    offset = {"image": 12_000_000, "ouster_points": 0, "labels": 0, "oxts": 4_000_000}[modality]
    out = []
    for i in range(n):
        ns = base + i * 100_000_000 + offset
        secs, frac = divmod(ns, 1_000_000_000)
        out.append(time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(secs)) + f".{frac:09d}")
    return out


class _Progress:
    """One status line on stderr: carriage-return updates on a terminal, a line every ~10 % otherwise."""

    def __init__(self, total: int, enabled: bool, label: str = "synth") -> None:
        self.total, self.enabled, self.label = total, enabled and total > 0, label
        self.tty = sys.stderr.isatty()
        self.start = time.monotonic()
        self.last_pct = -1
        self.done = 0

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        pct = int(100 * self.done / self.total)
        if not self.tty and pct // 10 == self.last_pct // 10 and self.done != self.total:
            return
        self.last_pct = pct
        el = time.monotonic() - self.start
        rate = self.done / max(el, 1e-9)
        eta = (self.total - self.done) / max(rate, 1e-9)
        msg = f"{self.label}: {self.done}/{self.total} frames ({pct}%), {rate:.2f} frames/s, eta {eta:.0f}s"
        print(("\r" + msg) if self.tty else msg, end="" if self.tty else "\n", file=sys.stderr, flush=True)
        if self.tty and self.done == self.total:
            print(file=sys.stderr)


def _check_existing(
    layout: L.Layout, frames: int, seed: int, lidar: bool, image_size: tuple[int, int]
) -> None:
    """Refuse to mix frames of a different set (seed, size, frame count, LiDAR) into an existing folder."""
    root = layout.root
    if not layout.data_dir("image").is_dir():
        return
    stems = layout.list_stems("complete")
    extra = [s for s in stems if int(s) >= frames]
    if extra:
        raise DatasetLayoutError(
            f"{layout.data_dir('image')} already holds {len(stems)} frames (up to {extra[-1]}) but {frames} were "
            f"asked for; pass --frames {int(stems[-1]) + 1} or use a new --out folder",
            root,
            hint=False,
        )
    if (
        not lidar
        and layout.data_dir("ouster_points").is_dir()
        and any(layout.data_dir("ouster_points").iterdir())
    ):
        raise DatasetLayoutError(
            f"{layout.data_dir('ouster_points')} holds LiDAR frames; regenerate with lidar=True (--lidar) or use a "
            "new --out folder",
            root,
            hint=False,
        )
    # Re-render the first stored frame: a different seed, renderer or image size cannot give the same bytes.
    for s in stems:
        path = layout.image_path(s)
        if _png_size(path) is None:
            continue
        stored = L.read_image(path) if _png_size(path) == tuple(image_size) else None
        _, raw = _render_raw(seed, int(s), image_size)
        if stored is None or not np.array_equal(stored, raw):
            raise DatasetLayoutError(
                f"{path} was not generated with seed={seed}, image_size={tuple(image_size)} by this renderer; "
                f"regenerate into a new --out folder (or delete {root})",
                root,
                hint=False,
            )
        return


def is_complete(root: str | Path, frames: int | None = None, check_md5: bool = True) -> bool:
    """True when ``root`` is a finished synthetic set: layout valid, ``frames`` frames, md5sums matching."""
    layout = L.Layout(Path(root))
    try:
        stems = L.check_layout(
            layout.root, "initial", require_lidar=layout.data_dir("ouster_points").is_dir()
        )
        if frames is not None and len(stems) != frames:
            return False
        if not layout.md5_path().is_file():
            return False
        return not (check_md5 and L.check_md5sums(layout.root))
    except (DatasetLayoutError, OSError):
        return False


def _val_block(frames: int, val_fraction: float) -> tuple[int, int]:
    val_len = min(frames - 1, max(1, round(frames * val_fraction)))
    val_start = min(int(VAL_START_FRACTION * frames), frames - val_len)
    return val_start, val_len


def generate(
    out: str | Path,
    frames: int,
    seed: int = 0,
    lidar: bool = False,
    val_fraction: float = 0.1,
    image_size: tuple[int, int] = REFERENCE_IMAGE_SIZE,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Write (or finish) a synthetic Dur360BEV set of ``frames`` frames in the official layout; returns its root."""
    frames, seed, workers = int(frames), int(seed), int(workers)
    image_size = (int(image_size[0]), int(image_size[1]))
    if frames < 2:
        raise ValueError(f"frames must be >= 2 (one training and one held-out frame), got {frames}")
    if frames > 10**6:
        raise ValueError(f"frames={frames} does not fit the initial release's 0000xxxxxx stems (max 1000000)")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    if image_size[1] != 2 * image_size[0] or image_size[0] % 2 or image_size[0] < 16:
        raise ValueError(f"image_size must be (H, 2H) with even H >= 16, like (640, 1280); got {image_size}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    root = Path(out)
    layout = L.Layout(root)
    _check_existing(layout, frames, seed, lidar, image_size)
    for modality in L.MODALITIES:  # leftovers of an interrupted run
        folder = layout.data_dir(modality)
        if folder.is_dir():
            for p in folder.glob(f"{_TMP_PREFIX}*"):
                p.unlink()
    os1 = L.default_os1_metadata()
    n_points = int(os1["data_format"]["pixels_per_column"]) * int(os1["data_format"]["columns_per_frame"])
    jobs = []
    for i in range(frames):
        missing = _frame_missing(layout, L.stem(i), lidar, image_size, n_points)
        if missing:
            jobs.append((str(root), seed, i, image_size, tuple(missing), os1))
    bar = _Progress(len(jobs), progress)
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            _write_frame(*job)
            bar.step()
    else:
        # spawn: a forked child of a process that already ran torch ops can deadlock in its thread pool.
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init) as pool:
            for _ in pool.imap_unordered(_star_write_frame, jobs):
                bar.step()

    modalities = ["image", "labels", "oxts"] + (["ouster_points"] if lidar else [])
    for modality in modalities:
        _atomic(layout.timestamps_path(modality), L.write_timestamps, _timestamps(frames, modality))
        if modality != "image":
            _atomic(layout.dataformat_path(modality), L.write_dataformat, modality)
    train, test = L.contiguous_split(frames, *_val_block(frames, val_fraction))
    _atomic(layout.split_path("initial"), L.write_split, train, test)
    _atomic(layout.os1_path(), L.write_os1, os1)
    L.write_md5sums(root.resolve())  # absolute: the md5 list is written relative to it
    return root


def _star_write_frame(args: tuple) -> int:
    return _write_frame(*args)


def ensure_default(
    root: str | Path = DEFAULT_ROOT, frames: int = DEFAULT_FRAMES, seed: int = 0, **kwargs
) -> Path:
    """Return ``root`` once it holds a complete synthetic set of ``frames`` frames, generating what is missing."""
    if is_complete(root, frames):
        return Path(root)
    return generate(root, frames, seed=seed, **kwargs)


def read_back_upright(root: str | Path, index: int) -> np.ndarray:
    """Upright RGB frame of ``index`` as stored (raw PNG → ``raw_to_upright``), for checks and viewers."""
    layout = L.Layout(Path(root))
    return raw_to_upright(L.read_image(layout.image_path(L.stem(index))))
