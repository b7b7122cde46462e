"""The ray-cast renderer: culling ray bundles, nearest hits on ground and primitives, shading, the camera frame.

The same hit and shading code serves the LiDAR (:mod:`bev360.data.synthetic.lidar`); the camera adds
exposure, white balance, vignetting, blur and sensor noise, and keeps the black area outside the lenses.
:func:`render_equirect` casts the same scene from the same centre through the pixels of a 2:1
equirectangular panorama (:mod:`bev360.geometry.equirect`), the input of ``predict input_format=equirect``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from bev360.data.synthetic.sampling import frame_scene
from bev360.data.synthetic.scene import GLASS, Part, Scene
from bev360.geometry.camera import REFERENCE_IMAGE_SIZE, DualFisheyeCamera
from bev360.geometry.equirect import equirect_directions

__all__ = ["RayBundle", "Hits", "cast", "shade", "render_frame", "render_equirect", "equirect_frame"]

_TILE = 16  # pixels per side of a culling tile in the image
_EPS = 1e-4


@dataclass
class RayBundle:
    """Rays sorted by culling tile: each tile has a mean direction and an angular radius."""

    dirs: np.ndarray  # (N, 3) float32 unit rays, sorted by tile
    order: np.ndarray  # (N,) int64 flat output position of each sorted ray
    tile_dir: np.ndarray  # (T, 3) float64
    tile_radius: np.ndarray  # (T,) float64 radians
    starts: np.ndarray  # (T,) int64
    counts: np.ndarray  # (T,) int64
    _slope: np.ndarray | None = None  # (N, 2) x/−z, y/−z of descending rays, built on first use

    @classmethod
    def build(cls, dirs: np.ndarray, positions: np.ndarray, tiles: np.ndarray) -> RayBundle:
        """Sort ``dirs`` (at flat output ``positions``) by their ``tiles`` and bound every tile's cone."""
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
        assert near is not None and far is not None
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
    assert axis is not None and half is not None  # box hits only (a facade is a box)
    z = p[:, 2] + half[2]
    u = np.where(axis == 0, p[:, 1] + half[1], p[:, 0] + half[0])
    window = ((u % 3.5) > 0.9) & ((u % 3.5) < 2.6) & ((z % 3.0) > 0.9) & ((z % 3.0) < 2.3) & (z > 0.8)
    window &= z < 2 * half[2] - 0.5
    out = np.where(window[:, None], np.asarray(GLASS, np.float32)[None] * 1.4, base[None])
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
class Hits:
    """Nearest hit per ray: depth, object id (0 = none), albedo, normal; ground flag."""

    depth: np.ndarray
    inst: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    ground: np.ndarray


def cast(scene: Scene, bundle: RayBundle) -> Hits:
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
            assert centre is not None  # callers pass either idx or centre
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
    return Hits(depth, inst, albedo, normal, ground)


def _ego_extent(parts: Sequence[Part]) -> tuple[float, float, float, float, float]:
    """(x0, x1, y0, y1, z_top) bounding the (axis-aligned) ego parts, grown by 5 cm."""
    lo = np.min([np.asarray(p.center) - np.abs(np.asarray(p.size)) / 2 for p in parts], axis=0) - 0.05
    hi = np.max([np.asarray(p.center) + np.abs(np.asarray(p.size)) / 2 for p in parts], axis=0) + 0.05
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(hi[2])


def _shadow_factor(scene: Scene, bundle: RayBundle, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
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


def shade(scene: Scene, bundle: RayBundle, hits: Hits) -> np.ndarray:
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
_CAMERA_CACHE: dict[tuple, tuple[RayBundle, np.ndarray, np.ndarray]] = {}


def _camera_key(camera: DualFisheyeCamera, image_size: tuple[int, int]) -> tuple:
    def as_tuple(t: object) -> tuple[float, ...] | None:
        return None if t is None else tuple(np.asarray(t, dtype=np.float64).ravel().tolist())

    return (camera.poly_front, camera.poly_rear, camera.center_front, camera.center_rear, camera.max_angle,
            as_tuple(camera.rotation), as_tuple(camera.translation), tuple(image_size))  # fmt: skip


def _camera_bundle(
    camera: DualFisheyeCamera, image_size: tuple[int, int]
) -> tuple[RayBundle, np.ndarray, np.ndarray]:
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
        bundle = RayBundle.build(rays[pos], pos, tile)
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
    hits = cast(scene, bundle)
    colour = shade(scene, bundle, hits)
    colour *= scene.exposure * np.asarray(scene.white_balance, np.float32)
    colour *= (1.0 - scene.vignetting * lens_r**2.5)[:, None]
    img: np.ndarray = np.zeros((h * w, 3), dtype=np.float32)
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


# ------------------------------------------------------------------------------------------ equirect camera
#: Panorama size of :func:`equirect_frame` (H, W): 0.35° per pixel, finer than the reference frame's lenses.
EQUIRECT_SIZE = (512, 1024)
# Kept apart from the camera-ray cache, so rendering panoramas never evicts the frames' rays (and back).
_EQUIRECT_CACHE: dict[tuple[int, int], RayBundle] = {}


def _equirect_bundle(image_size: tuple[int, int]) -> RayBundle:
    """Rays through every pixel centre of an (H, W) panorama, sorted into culling tiles."""
    if image_size not in _EQUIRECT_CACHE:
        h, w = image_size
        rays = equirect_directions((h, w)).reshape(-1, 3)
        pos = np.arange(h * w, dtype=np.int64)
        tiles_per_row = (w + _TILE - 1) // _TILE
        tile = (pos // w // _TILE) * tiles_per_row + (pos % w) // _TILE
        _EQUIRECT_CACHE.clear()  # one panorama size at a time is all a job needs
        _EQUIRECT_CACHE[image_size] = RayBundle.build(rays, pos, tile)
    return _EQUIRECT_CACHE[image_size]


@functools.lru_cache(maxsize=1)
def _equirect_lens_radius(image_size: tuple[int, int]) -> np.ndarray:
    """Lens-local radius (H·W,) of the pixel each panorama ray lands on in :func:`render_frame`'s default camera.

    The lens that sees a direction is the one it is in front of (angle ≤ 90°), so every radius is inside the
    lens circle; :func:`render_frame` darkens that pixel by ``vignetting · r^2.5``. Cached (read-only): a
    panorama job renders many frames of one size.
    """
    rays = torch.from_numpy(equirect_directions(image_size).reshape(-1, 3))
    uv = DualFisheyeCamera(image_size=image_size).project(rays).numpy()
    xg, yg = uv[:, 0], uv[:, 1]
    u = np.where(xg > 0, 2 * xg - 1, 2 * xg + 1)
    radius = np.minimum(np.sqrt(u * u + yg * yg), 1.0).astype(np.float32)
    radius.setflags(write=False)
    return radius


def render_equirect(
    scene: Scene, image_size: tuple[int, int] = EQUIRECT_SIZE, lens_vignetting: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one 2:1 equirectangular panorama of ``scene``: (RGB uint8 (H, W, 3), instance map int32 (H, W)).

    The rays leave the camera centre of :func:`render_frame` (the LiDAR origin) through the pixel centres of
    the panorama convention of :mod:`bev360.geometry.equirect` (centre column forward, right = towards −y).
    Hits, shading, exposure, white balance, blur (``scene.blur_sigma`` panorama pixels) and sensor noise
    (``scene.noise_sigma``, drawn from ``scene.noise_seed`` for this image shape) are the frame's; a panorama
    has no black area outside lens circles. By default it has no vignetting either (a flat-field corrected
    stitch); ``lens_vignetting`` darkens each direction by ``scene.vignetting · r^2.5``, r the lens radius of the
    frame pixel that sees it, as a panorama stitched from the frames without that correction would be. Instance
    ids are those of :func:`render_frame`.
    """
    h, w = int(image_size[0]), int(image_size[1])
    if w != 2 * h or h < 16:
        raise ValueError(
            f"image_size must be (H, 2H) with H >= 16, like (512, 1024); got {tuple(image_size)}"
        )
    bundle = _equirect_bundle((h, w))
    hits = cast(scene, bundle)
    colour = shade(scene, bundle, hits)
    colour *= scene.exposure * np.asarray(scene.white_balance, np.float32)
    if lens_vignetting:
        colour *= (1.0 - scene.vignetting * _equirect_lens_radius((h, w))[bundle.order] ** 2.5)[:, None]
    img: np.ndarray = np.zeros((h * w, 3), dtype=np.float32)
    img[bundle.order] = colour
    img = img.reshape(h, w, 3)
    if scene.blur_sigma > 0:
        # Wrap the seam: the left and right edges are neighbours on the sphere.
        pad = int(math.ceil(4 * scene.blur_sigma))
        wide = np.concatenate((img[:, -pad:], img, img[:, :pad]), axis=1)
        img = cv2.GaussianBlur(wide, (0, 0), scene.blur_sigma)[:, pad : pad + w]
    noise_rng = np.random.default_rng(scene.noise_seed)
    img += noise_rng.standard_normal(img.shape, dtype=np.float32) * np.float32(scene.noise_sigma / 255.0)
    rgb = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    inst = np.zeros(h * w, dtype=np.int32)
    inst[bundle.order] = hits.inst
    return rgb, inst.reshape(h, w)


def equirect_frame(
    seed: int, index: int, image_size: tuple[int, int] = EQUIRECT_SIZE, lens_vignetting: bool = False
) -> np.ndarray:
    """RGB uint8 (H, W, 3) panorama of frame ``index`` of the synthetic set generated with ``seed``.

    The scene is the one ``synthetic.generate(..., seed=seed)`` writes as frame ``index``
    (:func:`~bev360.data.synthetic.sampling.frame_scene`), so its labels are that frame's label file.
    ``lens_vignetting``: see :func:`render_equirect`.
    """
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(
            f"seed and index must be >= 0 (a frame of a generated set), got seed={seed}, index={index}"
        )
    rgb, _ = render_equirect(frame_scene(int(seed), int(index)), image_size, lens_vignetting)
    return rgb
