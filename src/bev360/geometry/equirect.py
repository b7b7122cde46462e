"""Equirectangular 360° panoramas and their remap, through the camera model, to the upright dual-fisheye frame.

A panorama is another way to store the directions one camera centre sees. Resampling it through
:meth:`DualFisheyeCamera.unproject` gives the upright frame (front lens right, rear lens left) that the
network takes, so a 2:1 equirectangular image from any 360° camera or stitcher can be fed to a model trained
on dual-fisheye frames.

Panorama convention
-------------------
* Directions are in the LiDAR / world frame: x forward, y left, z up. The panorama's centre is the camera
  centre; the camera's translation (a position) does not change directions and is ignored, its rotation is
  applied by ``unproject``.
* Longitude λ ∈ [−180°, 180°): column 0 starts at λ = −180° (straight behind), the centre of the image
  (λ = 0°) looks forward (+x), and going right in the image turns right (towards −y): λ = +90° is −y.
* Latitude from +90° (top edge of row 0, straight up) to −90° (bottom edge of the last row).
* Pixel centres sit at half-integers of the continuous image coordinates: column j covers
  λ ∈ [−180° + 360° · j / W, −180° + 360° · (j + 1) / W) and its centre is at (j + ½) / W of the width, the
  same convention as ``DualFisheyeCamera.to_pixels`` (``align_corners=False``). In ``cv2.remap`` pixel
  coordinates (pixel centre j at j): p_x = (λ + π) / (2π) · W − ½, p_y = (π/2 − φ) / π · H − ½.
* The ray of longitude λ and latitude φ is (cos φ cos λ, −cos φ sin λ, sin φ).
* A panorama is W = 2H pixels (±1 px for odd stitcher sizes), stored (H, W) or (H, W, C).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from bev360.geometry.camera import DualFisheyeCamera

__all__ = [
    "equirect_directions",
    "directions_to_equirect",
    "equirect_remap",
    "equirect_to_upright",
    "check_equirect_shape",
]

#: Image dtypes ``cv2.remap`` resamples.
_REMAP_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)
#: Remap tables kept at once (one per camera × frame size × panorama size of a job).
_CACHE_SIZE = 8
_REMAP_CACHE: OrderedDict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()


def _size(size: Sequence[int], name: str) -> tuple[int, int]:
    """``size`` as a checked (H, W) tuple of positive ints."""
    if len(size) != 2 or int(size[0]) < 1 or int(size[1]) < 1:
        raise ValueError(f"{name} must be (H, W) with H, W >= 1, got {tuple(size)}")
    return int(size[0]), int(size[1])


def equirect_directions(size: Sequence[int]) -> np.ndarray:
    """Unit rays (H, W, 3) float64 through the pixel centres of an (H, W) equirectangular panorama.

    Rays are in the LiDAR frame (x forward, y left, z up); see the module docstring for the convention.
    """
    h, w = _size(size, "size")
    lon = (np.arange(w, dtype=np.float64) + 0.5) / w * (2.0 * math.pi) - math.pi
    lat = math.pi / 2.0 - (np.arange(h, dtype=np.float64) + 0.5) / h * math.pi
    lat_g, lon_g = np.meshgrid(lat, lon, indexing="ij")
    cos_lat = np.cos(lat_g)
    return np.stack((cos_lat * np.cos(lon_g), -cos_lat * np.sin(lon_g), np.sin(lat_g)), axis=-1)


def directions_to_equirect(dirs: np.ndarray, pano_size: Sequence[int]) -> np.ndarray:
    """Rays (..., 3) in the LiDAR frame (any length > 0) → ``cv2.remap`` pixel coordinates (..., 2) as (p_x, p_y).

    p_x ∈ [−½, W − ½] (λ = ±180° lands on either end: the seam), p_y ∈ [−½, H − ½].
    """
    h, w = _size(pano_size, "pano_size")
    dirs = np.asarray(dirs, dtype=np.float64)
    if dirs.shape[-1] != 3:
        raise ValueError(f"directions_to_equirect expects (..., 3) rays, got shape {dirs.shape}")
    lon = np.arctan2(-dirs[..., 1], dirs[..., 0])
    lat = np.arctan2(dirs[..., 2], np.hypot(dirs[..., 0], dirs[..., 1]))
    px = (lon + math.pi) / (2.0 * math.pi) * w - 0.5
    py = (math.pi / 2.0 - lat) / math.pi * h - 0.5
    return np.stack((px, py), axis=-1)


def _camera_key(camera: DualFisheyeCamera) -> tuple:
    """Everything in ``camera`` that changes a ray (not its ``image_size``, which only the pixel helpers use)."""

    def as_tuple(t: torch.Tensor | None) -> tuple[float, ...] | None:
        return None if t is None else tuple(t.to(torch.float64).reshape(-1).tolist())

    return (camera.poly_front, camera.poly_rear, camera.center_front, camera.center_rear, camera.max_angle,
            as_tuple(camera.rotation))  # fmt: skip


def equirect_remap(
    camera: DualFisheyeCamera, out_size: Sequence[int], pano_size: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remap tables from an (H_p, W_p) panorama to the (H, W) = ``out_size`` upright frame of ``camera``.

    Returns ``(map_x, map_y, in_lens)``: float32 (H, W) ``cv2.remap`` pixel coordinates, in the panorama, of
    each upright-frame pixel centre (normalised ``grid_sample`` coordinates, ``align_corners=False``, so
    ``camera.image_size`` plays no part), and the bool (H, W) mask of the pixels inside either lens circle.
    ``map_x`` lies in [−½, W_p − ½]: sampling must wrap around horizontally (see :func:`equirect_to_upright`).

    The tables are cached by (camera geometry, ``out_size``, ``pano_size``) and returned read-only: a predict
    job remaps thousands of frames of one size with one camera.
    """
    out_h, out_w = _size(out_size, "out_size")
    pano = _size(pano_size, "pano_size")
    key = (_camera_key(camera), (out_h, out_w), pano)
    hit = _REMAP_CACHE.get(key)
    if hit is not None:
        _REMAP_CACHE.move_to_end(key)
        return hit
    px = np.arange(out_w, dtype=np.float64)
    py = np.arange(out_h, dtype=np.float64)
    gy, gx = np.meshgrid((2.0 * py + 1.0) / out_h - 1.0, (2.0 * px + 1.0) / out_w - 1.0, indexing="ij")
    uv = torch.from_numpy(np.stack((gx, gy), axis=-1))
    rays = camera.unproject(uv).numpy()
    pix = directions_to_equirect(rays, pano)
    map_x = np.ascontiguousarray(pix[..., 0], dtype=np.float32)
    map_y = np.ascontiguousarray(pix[..., 1], dtype=np.float32)
    inside = camera.in_lens(uv).numpy().astype(bool)
    for a in (map_x, map_y, inside):
        a.setflags(write=False)
    _REMAP_CACHE[key] = (map_x, map_y, inside)
    while len(_REMAP_CACHE) > _CACHE_SIZE:
        _REMAP_CACHE.popitem(last=False)
    return map_x, map_y, inside


def check_equirect_shape(shape: Sequence[int], what: str = "panorama") -> tuple[int, int]:
    """(H, W) of an equirectangular image of array shape ``shape``; ValueError naming it unless 2:1.

    Accepts (H, W) or (H, W, C) with W = 2H ± 1 and H >= 2.
    """
    shape = tuple(int(s) for s in shape)
    if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] < 1):
        raise ValueError(
            f"{what} must be an (H, W) or (H, W, C) image in the 2:1 equirectangular layout (W = 2H), "
            f"got array shape {shape}"
        )
    h, w = shape[0], shape[1]
    if h < 2 or abs(w - 2 * h) > 1:
        raise ValueError(
            f"{what} of shape {shape} (H={h}, W={w}) is not a 2:1 equirectangular panorama: expected W = 2H "
            f"(±1 px) in an (H, W) or (H, W, C) array, e.g. (512, 1024, 3) or (2048, 4096, 3)"
        )
    return h, w


def equirect_to_upright(pano: np.ndarray, camera: DualFisheyeCamera, out_size: Sequence[int]) -> np.ndarray:
    """Resample an equirectangular panorama into the upright dual-fisheye frame of ``camera``.

    Args:
        pano: (H_p, W_p) or (H_p, W_p, C) image, W_p = 2 H_p (±1 px), dtype uint8, uint16, int16, float32 or
            float64, in the convention of this module (centre column forward).
        camera: the camera model of the upright frame.
        out_size: (H, W) of the upright frame to make (the network's input size).

    Returns:
        (H, W) or (H, W, C) array of ``pano``'s dtype: bilinear samples (``cv2.remap``, wrapping around the
        ±180° seam) inside the lens circles and 0 outside both, as the camera records them.
    """
    if not isinstance(pano, np.ndarray):
        raise TypeError(f"pano must be a numpy (H, W[, C]) array, got {type(pano).__name__}")
    h, w = check_equirect_shape(pano.shape)
    if pano.dtype.type not in _REMAP_DTYPES:
        names = ", ".join(np.dtype(t).name for t in _REMAP_DTYPES)
        raise ValueError(f"panorama dtype {pano.dtype} cannot be resampled; convert it to one of: {names}")
    map_x, map_y, inside = equirect_remap(camera, out_size, (h, w))
    # One column of the other side on each end makes bilinear sampling across λ = ±180° continuous; rows are
    # clamped (the poles are a single direction each).
    padded = np.concatenate((pano[:, -1:], pano, pano[:, :1]), axis=1)
    channels = 1 if pano.ndim == 2 else pano.shape[2]
    chunks = [padded] if channels <= 4 else [padded[..., i : i + 4] for i in range(0, channels, 4)]
    shifted_x = map_x + np.float32(1.0)  # into the padded image
    parts = [
        cv2.remap(
            np.ascontiguousarray(c), shifted_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        for c in chunks
    ]
    parts = [p[..., None] if p.ndim == 2 and pano.ndim == 3 else p for p in parts]
    out = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=2)
    out[~inside] = 0
    return out
