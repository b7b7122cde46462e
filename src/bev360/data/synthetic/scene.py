"""The scene model of one synthetic frame: primitives, labelled objects, roads and the frame's light and sensor.

Everything here is plain data plus the deterministic builder of a vehicle's parts; drawing scenes at random
lives in :mod:`bev360.data.synthetic.sampling`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bev360.data import layout

__all__ = [
    "Part",
    "SceneObject",
    "Road",
    "Scene",
    "make_vehicle",
    "placed_box",
    "GLASS",
    "TYRE",
    "DEFAULT_CARGO",
]

_SHAPES = ("box", "cylinder", "sphere")
_MATERIALS = ("plain", "facade", "foliage")
#: Albedo of windows (vehicle glass, facade windows).
GLASS = (0.06, 0.08, 0.11)
#: Albedo of tyres and the dark under-body.
TYRE = (0.045, 0.045, 0.05)
#: Cargo box of a truck when no colour is given.
DEFAULT_CARGO = (0.90, 0.90, 0.90)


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
        return self.cls in layout.VEHICLE_CLASSES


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

    def labels(self) -> list[layout.LabelObject]:
        """Label-file objects of this scene, in file order (labelled objects only)."""
        return [
            layout.LabelObject(o.cls, np.asarray(o.box, dtype=np.float64)) for o in self.objects if o.labelled
        ]

    def vehicle_boxes(self) -> np.ndarray:
        """(N, 7) float32 boxes of the Car/Bus/Truck objects."""
        boxes = [o.box for o in self.objects if o.is_vehicle and o.labelled]
        return np.asarray(boxes, dtype=np.float32).reshape(-1, 7)


def placed_box(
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
        parts.append(placed_box(x, y, yaw, ground_z, lx, ly, z0, z1, ln, wd, col))

    if cls == "Car":
        belt, roof = 0.62 * height, 0.94 * height
        cabin_len, cabin_x = 0.56 * length, -0.06 * length
        box(0.0, 0.0, 0.0, 0.30, length - 0.50, width - 0.08, TYRE)
        box(0.0, 0.0, 0.30, belt, length - 0.06, width, colour)
        box(cabin_x, 0.0, belt, roof, cabin_len, width - 0.12, GLASS)
        box(cabin_x, 0.0, roof, height, cabin_len - 0.10, width - 0.18, colour)
        light_z0, light_z1 = belt - 0.20, belt - 0.06
    elif cls == "Bus":
        box(0.0, 0.0, 0.0, 0.45, length - 0.4, width - 0.06, TYRE)
        box(0.0, 0.0, 0.45, 1.10, length - 0.06, width, colour)
        box(0.0, 0.0, 1.10, height - 0.40, length - 0.08, width - 0.04, GLASS)
        box(0.0, 0.0, height - 0.40, height, length - 0.06, width, colour)
        light_z0, light_z1 = 0.55, 0.75
    elif cls == "Truck":
        cab = min(2.2, 0.32 * length)
        cab_x = length / 2.0 - 0.03 - cab / 2.0
        cargo = length - cab - 0.25
        cargo_x = -length / 2.0 + cargo / 2.0
        box(0.0, 0.0, 0.0, 0.55, length - 0.30, width - 0.10, TYRE)
        box(cab_x, 0.0, 0.55, 1.55, cab, width, colour)
        box(cab_x + 0.05, 0.0, 1.55, 2.25, cab - 0.25, width - 0.06, GLASS)
        box(cab_x, 0.0, 2.25, 2.55, cab, width, colour)
        box(cargo_x, 0.0, 0.55, 1.00, cargo, width - 0.40, TYRE)
        box(cargo_x, 0.0, 1.00, height, cargo, width, second_colour or DEFAULT_CARGO)
        light_z0, light_z1 = 0.65, 0.85
    else:
        raise ValueError(
            f"make_vehicle: unknown vehicle class {cls!r}; expected one of {layout.VEHICLE_CLASSES}"
        )
    # Lights sit in the 3 cm the body leaves free at each end, so they stay inside the label box.
    for side in (-1.0, 1.0):
        front_x, rear_x = length / 2.0 - 0.015, -length / 2.0 + 0.015
        ly = side * (width / 2.0 - 0.28)
        box(front_x, ly, light_z0, light_z1, 0.03, 0.30, (0.95, 0.95, 0.85))
        box(rear_x, ly, light_z0, light_z1, 0.03, 0.30, (0.70, 0.04, 0.03))
    label = (x, y, ground_z + height / 2.0, length, width, height, yaw)
    return SceneObject(cls, tuple(float(v) for v in label), tuple(parts))
