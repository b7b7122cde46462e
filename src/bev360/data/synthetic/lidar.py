"""The OS1-128 LiDAR: beam directions in the stored (staggered) order and one ray-cast sweep per scene."""

from __future__ import annotations

import math

import numpy as np

from bev360.data import layout
from bev360.data.synthetic.render import RayBundle, cast, shade
from bev360.data.synthetic.scene import Scene

__all__ = ["LIDAR_MAX_RANGE_M", "LIDAR_VFOV_DEG", "LIDAR_SCAN_NS", "lidar_rays", "render_lidar"]

#: LiDAR returns beyond this range are misses (OS1-128 class range).
LIDAR_MAX_RANGE_M = 120.0
#: Vertical field of view of the OS1-128 (45°), beams evenly spaced from +22.5° (ring 0) to −22.5°.
LIDAR_VFOV_DEG = 45.0
#: One revolution at 10 Hz, the per-point ``t`` runs over this many nanoseconds.
LIDAR_SCAN_NS = 100_000_000


def lidar_rays(os1: dict) -> np.ndarray:
    """(128 · 2048, 3) unit rays of the OS1-128 in stored (staggered, row-major) order.

    Destaggered column v looks at azimuth π·(1 − 2(v + ½)/W) (forward at the centre column, left on the left);
    stored column j of ring u is destaggered column (j + shift[u]) mod W (docs/reference.md#lidar-images).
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


_LIDAR_CACHE: dict[tuple, RayBundle] = {}


def render_lidar(scene: Scene, os1: dict | None = None) -> np.ndarray:
    """Ray-cast one OS1-128 sweep: float32 (128 · 2048, 9) ``x y z intensity t reflectivity ring ambient range``.

    Misses (sky, beyond 120 m) have x = y = z = intensity = reflectivity = range = 0; like a real sensor
    they keep their ring, time and ambient values. Range is in millimetres (docs/reference.md#lidar-files).
    """
    os1 = os1 or layout.default_os1_metadata()
    fmt = os1["data_format"]
    rows, cols = int(fmt["pixels_per_column"]), int(fmt["columns_per_frame"])
    key = (rows, cols, tuple(fmt["pixel_shift_by_row"]), tuple(os1.get("beam_altitude_angles", ())))
    if key not in _LIDAR_CACHE:
        rays = lidar_rays(os1)
        ring, col = np.divmod(np.arange(rows * cols), cols)
        tiles = (ring // 4) * ((cols + 31) // 32) + col // 32
        _LIDAR_CACHE.clear()
        _LIDAR_CACHE[key] = RayBundle.build(rays, np.arange(rows * cols), tiles)
    bundle = _LIDAR_CACHE[key]
    hits = cast(scene, bundle)
    colour = shade(scene, bundle, hits)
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
