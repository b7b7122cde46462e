"""Drawing street scenes: palettes, object placement without overlaps, light and sensor settings, per-frame seeds.

``frame_scene(seed, index)`` draws from ``np.random.default_rng([seed, index])``, so every frame is
independent of every other one and of the order in which frames are made.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar, overload

import numpy as np

from bev360.data.synthetic.scene import (
    DEFAULT_CARGO,
    Part,
    Road,
    Scene,
    SceneObject,
    make_vehicle,
    placed_box,
)

__all__ = ["MAX_VEHICLE_RANGE_M", "sample_scene", "frame_scene"]

#: Labelled vehicles are placed out to this distance (the BEV grid ends at 50 m; real labels go further).
MAX_VEHICLE_RANGE_M = 60.0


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
_CARGO_COLOURS = (DEFAULT_CARGO, (0.62, 0.63, 0.65), (0.18, 0.30, 0.60), (0.75, 0.75, 0.70))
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


_T = TypeVar("_T")


def _jitter(
    rng: np.random.Generator, colour: Sequence[float] | float, amount: float = 0.05
) -> tuple[float, float, float]:
    c = np.clip(np.asarray(colour) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def _pick(rng: np.random.Generator, options: Sequence[_T]) -> _T:
    return options[int(rng.integers(len(options)))]


def _pedestrian(rng, x, y, yaw, ground_z) -> SceneObject:
    ln, wd, h = rng.uniform(0.45, 0.65), rng.uniform(0.50, 0.70), rng.uniform(1.55, 1.90)
    torso = _jitter(rng, _pick(rng, _CAR_COLOURS[:8] + ((0.75, 0.2, 0.3), (0.2, 0.5, 0.4)))[0], 0.1)
    parts = [
        placed_box(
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
        placed_box(x, y, yaw, ground_z, 0.0, 0.0, 0.47 * h, 0.84 * h, ln, wd, torso),
        Part("sphere", (x, y, ground_z + 0.84 * h + 0.12), (0.22, 0.22, 0.22), 0.0, _pick(rng, _SKIN)),
    ]
    return SceneObject("Pedestrian", (x, y, ground_z + h / 2, ln, wd, h, yaw), tuple(parts))


def _cyclist(rng, x, y, yaw, ground_z) -> SceneObject:
    ln, wd, h = rng.uniform(1.6, 1.8), 0.6, rng.uniform(1.6, 1.8)
    c, s = math.cos(yaw), math.sin(yaw)
    head = (x - 0.05 * c, y - 0.05 * s, ground_z + 0.84 * h + 0.12)
    parts = [
        placed_box(x, y, yaw, ground_z, 0.0, 0.0, 0.05, 0.95, ln, 0.12, (0.05, 0.05, 0.06)),
        placed_box(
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


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    """A length-3 array as a tuple of Python floats (an RGB colour)."""
    a, b, c = (float(v) for v in values)
    return (a, b, c)


def _car_weights() -> np.ndarray:
    w = np.array([wt for _, wt in _CAR_COLOURS])
    return w / w.sum()


@overload
def _r(a: float, b: float, /) -> tuple[float, float]: ...
@overload
def _r(a: float, b: float, c: float, /) -> tuple[float, float, float]: ...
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
    """The ego car's body under the camera mast (its roof is what the lower lens edge sees,
    docs/reference.md#image-side-facts).
    """
    roof = placed_box(0.0, 0.0, 0.0, ground_z, -0.3, 0.0, 1.10, 1.45, 2.4, 1.6, (0.16, 0.17, 0.19))
    body = placed_box(0.0, 0.0, 0.0, ground_z, -0.3, 0.0, 0.30, 1.10, 4.6, 1.85, (0.16, 0.17, 0.19))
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
        sky_zenith=_triple(np.clip(zenith * bright, 0, 1)),
        sky_horizon=_triple(np.clip(horizon * bright, 0, 1)),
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
