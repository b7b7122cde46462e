"""Pictures a person checks at a glance: 3D boxes drawn into the upright fisheye frame, BEV targets and
prediction overlays. Pure numpy + OpenCV; every function returns an RGB uint8 (H, W, 3) array.

Colours
-------
* Boxes in the fisheye frame, by class: Car green, Bus orange, Truck magenta, Pedestrian yellow, Cyclist
  cyan, any other class grey (``CLASS_COLOURS``); a box without a class is drawn in the Car colour.
* ``bev_overlay``: true positives green, false positives red, false negatives blue, on a dark background
  (``TP_COLOUR``, ``FP_COLOUR``, ``FN_COLOUR``, ``BEV_BACKGROUND``); the ego cell is marked white.
* BEV orientation everywhere: row 0 = 49.75 m ahead, column 0 = 49.75 m to the left
  (docs/reference.md#bev-grid), so "up" in a BEV picture is forward.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from bev360.geometry.camera import DualFisheyeCamera
from bev360.geometry.grid import BEVGrid

__all__ = [
    "CLASS_COLOURS",
    "OTHER_COLOUR",
    "TP_COLOUR",
    "FP_COLOUR",
    "FN_COLOUR",
    "BEV_BACKGROUND",
    "BOX_EDGES",
    "to_rgb8",
    "box_corners",
    "draw_boxes_fisheye",
    "bev_overlay",
    "bev_panel",
    "show_sample",
    "save_png",
]

CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "Car": (40, 230, 60),
    "Bus": (255, 150, 0),
    "Truck": (255, 40, 220),
    "Pedestrian": (255, 235, 0),
    "Cyclist": (0, 210, 255),
}
OTHER_COLOUR = (170, 170, 170)
TP_COLOUR = (40, 200, 70)
FP_COLOUR = (230, 50, 40)
FN_COLOUR = (50, 120, 255)
BEV_BACKGROUND = (22, 22, 26)

#: The 12 edges of a box as pairs of ``box_corners`` indices (bottom ring, top ring, uprights).
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def to_rgb8(image: np.ndarray | torch.Tensor) -> np.ndarray:
    """An image as RGB uint8 (H, W, 3): accepts HWC uint8, HWC float in [0, 1] or a CHW float tensor/array."""
    img = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
        img = np.transpose(img, (1, 2, 0))
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[-1] not in (1, 3):
        raise ValueError(f"expected an (H, W, 3) or (3, H, W) image, got shape {img.shape}")
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def box_corners(boxes: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """(N, 7) boxes ``[x, y, z, dx, dy, dz, yaw]`` (z = centre) → (N, 8, 3) corners; 0–3 bottom, 4–7 top."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64) / 2
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) / 2
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64) / 2
    lx, ly, lz = b[:, 3:4] * sx, b[:, 4:5] * sy, b[:, 5:6] * sz
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    x = b[:, 0:1] + c * lx - s * ly
    y = b[:, 1:2] + s * lx + c * ly
    return np.stack((x, y, b[:, 2:3] + lz), axis=-1)


def _colour(cls: str | None) -> tuple[int, int, int]:
    return CLASS_COLOURS["Car"] if cls is None else CLASS_COLOURS.get(cls, OTHER_COLOUR)


def draw_boxes_fisheye(
    upright_rgb: np.ndarray | torch.Tensor,
    boxes: np.ndarray | Sequence[Sequence[float]],
    camera: DualFisheyeCamera | None = None,
    classes: Sequence[str] | None = None,
    samples_per_edge: int = 48,
    thickness: int = 2,
) -> np.ndarray:
    """Copy of the upright frame with the 12 edges of each 3D box projected through ``camera``.

    Each edge is sampled densely and projected point by point, because straight lines curve in a fisheye;
    a curve is broken where it leaves a lens circle or jumps from one lens to the other.
    """
    img = to_rgb8(upright_rgb).copy()
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if classes is not None and len(classes) != len(b):
        raise ValueError(f"draw_boxes_fisheye: {len(classes)} class names for {len(b)} boxes")
    if len(b) == 0:
        return img
    h, w = img.shape[:2]
    camera = camera or DualFisheyeCamera(image_size=(h, w))
    corners = box_corners(b)
    ends = np.array(BOX_EDGES)
    k = np.linspace(0.0, 1.0, samples_per_edge)[None, None, :, None]
    pts = corners[:, ends[:, 0], None] * (1 - k) + corners[:, ends[:, 1], None] * k  # (N, 12, S, 3)
    uv_t = camera.project(torch.from_numpy(pts))
    inside = camera.in_lens(uv_t).numpy()
    uv = uv_t.numpy()
    # Pixels from normalised coordinates with this image's own size (align_corners=False).
    px = ((uv[..., 0] + 1.0) * w - 1.0) / 2.0
    py = ((uv[..., 1] + 1.0) * h - 1.0) / 2.0
    front = uv[..., 0] > 0
    shift = 4  # sub-pixel precision bits for cv2.polylines
    for n in range(len(b)):
        colour = _colour(None if classes is None else classes[n])
        runs = []
        for e in range(len(BOX_EDGES)):
            ok = inside[n, e]
            # Break between consecutive samples on different lenses, outside a lens, or far apart.
            link = ok[1:] & ok[:-1] & (front[n, e, 1:] == front[n, e, :-1])
            link &= np.hypot(np.diff(px[n, e]), np.diff(py[n, e])) < w / 8
            linked = np.flatnonzero(link)
            for group in np.split(linked, np.flatnonzero(np.diff(linked) > 1) + 1):
                if group.size:  # links i..j join samples i..j+1
                    sl = slice(group[0], group[-1] + 2)
                    seg = np.stack((px[n, e, sl], py[n, e, sl]), axis=1)
                    runs.append(np.round(seg * (1 << shift)).astype(np.int32))
        if runs:
            cv2.polylines(img, runs, False, colour, thickness, cv2.LINE_AA, shift)
    return img


def _mask2d(mask: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    m = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
    m = np.squeeze(m)
    if m.ndim != 2:
        raise ValueError(
            f"{name} must be one (H, W) mask (a leading 1 is allowed), got shape {np.shape(mask)}"
        )
    return m > 0.5 if m.dtype != np.bool_ else m


def _mark_ego(img: np.ndarray, scale: int) -> None:
    h, w = img.shape[:2]
    cy, cx = h // 2, w // 2
    cv2.rectangle(
        img, (cx - scale, cy - 2 * scale), (cx + scale - 1, cy + 2 * scale - 1), (255, 255, 255), -1
    )


def bev_overlay(pred_mask: np.ndarray | torch.Tensor, gt_mask: np.ndarray | torch.Tensor) -> np.ndarray:
    """(H, W, 3) uint8 comparison of two BEV masks: TP green, FP red, FN blue, the rest dark.

    Masks are boolean or 0/1 (threshold 0.5); pass ``logits > 0`` for a prediction.
    """
    pred, gt = _mask2d(pred_mask, "pred_mask"), _mask2d(gt_mask, "gt_mask")
    if pred.shape != gt.shape:
        raise ValueError(f"bev_overlay: pred_mask {pred.shape} and gt_mask {gt.shape} differ in shape")
    img = np.empty(pred.shape + (3,), dtype=np.uint8)
    img[:] = BEV_BACKGROUND
    img[pred & gt] = TP_COLOUR
    img[pred & ~gt] = FP_COLOUR
    img[~pred & gt] = FN_COLOUR
    _mark_ego(img, 1)
    return img


def _colormap(values: np.ndarray, vmax: float, cmap: int) -> np.ndarray:
    v = np.clip(values / max(vmax, 1e-9), 0.0, 1.0)
    bgr = cv2.applyColorMap((v * 255).astype(np.uint8), cmap)
    return bgr[..., ::-1]


def _footprint_px(boxes: np.ndarray, grid: BEVGrid, scale: int) -> list[np.ndarray]:
    """Exact footprint polygons of boxes in (col, row) pixels of a BEV image scaled by ``scale``."""
    polys = []
    for corners in box_corners(boxes)[:, :4, :2]:
        row, col = grid.metric_to_pixel(corners[:, 0], corners[:, 1])
        polys.append(np.round(np.stack((col, row), axis=1) * scale * 16).astype(np.int32))
    return polys


def _titled(tile: np.ndarray, title: str) -> np.ndarray:
    band = np.zeros((26, tile.shape[1], 3), dtype=np.uint8)
    cv2.putText(band, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (235, 235, 235), 1, cv2.LINE_AA)
    return np.concatenate((band, tile), axis=0)


def bev_panel(
    bev_seg: np.ndarray | torch.Tensor,
    center: np.ndarray | torch.Tensor,
    offset: np.ndarray | torch.Tensor,
    boxes: np.ndarray | Sequence[Sequence[float]] | None = None,
    grid: BEVGrid | None = None,
    scale: int = 2,
    gap: int = 8,
) -> np.ndarray:
    """Three titled BEV tiles side by side: segmentation (with exact box outlines), centre heatmap, |offset|.

    Tiles are the grid enlarged ``scale`` times with nearest neighbour; squares mark the 20 m and 50 m
    evaluation crops; the ego cell is white.
    """
    grid = grid or BEVGrid()
    seg = _mask2d(bev_seg if np.ndim(bev_seg) == 2 else np.asarray(bev_seg)[0], "bev_seg")
    cen = np.squeeze(np.asarray(center.detach().cpu() if isinstance(center, torch.Tensor) else center))
    off = np.asarray(offset.detach().cpu() if isinstance(offset, torch.Tensor) else offset)
    if cen.shape != seg.shape or off.shape != (2,) + seg.shape:
        raise ValueError(
            f"bev_panel: shapes disagree: bev_seg {seg.shape}, center {cen.shape}, offset {off.shape}"
        )

    def up(a: np.ndarray) -> np.ndarray:
        return np.repeat(np.repeat(a, scale, axis=0), scale, axis=1)

    seg_img = np.empty(seg.shape + (3,), dtype=np.uint8)
    seg_img[:] = BEV_BACKGROUND
    seg_img[seg] = (235, 235, 235)
    seg_img = np.ascontiguousarray(up(seg_img))
    for range_m in (20, 50):
        rows, cols = grid.crop(range_m)
        cv2.rectangle(seg_img, (cols.start * scale, rows.start * scale), (cols.stop * scale - 1, rows.stop * scale - 1),
                      (90, 90, 100), 1)  # fmt: skip
    if boxes is not None and len(np.asarray(boxes).reshape(-1, 7)):
        polys = _footprint_px(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), grid, scale)
        cv2.polylines(seg_img, polys, True, CLASS_COLOURS["Car"], 1, cv2.LINE_AA, 4)
    _mark_ego(seg_img, scale)

    cen_img = np.ascontiguousarray(up(_colormap(cen, 1.0, cv2.COLORMAP_INFERNO)))
    mag = np.hypot(off[0], off[1])
    off_img = np.ascontiguousarray(up(_colormap(mag, max(float(mag.max()), 1.0), cv2.COLORMAP_VIRIDIS)))
    tiles = [
        _titled(seg_img, f"bev_seg ({int(seg.sum())} cells)"),
        _titled(cen_img, f"center (max {float(cen.max()):.2f})"),
        _titled(off_img, f"|offset| px (max {float(mag.max()):.1f})"),
    ]
    spacer = np.zeros((tiles[0].shape[0], gap, 3), dtype=np.uint8)
    return np.concatenate([tiles[0], spacer, tiles[1], spacer, tiles[2]], axis=1)


def show_sample(
    item: Mapping[str, Any],
    labels: Sequence[Any] | None = None,
    camera: DualFisheyeCamera | None = None,
    grid: BEVGrid | None = None,
) -> np.ndarray:
    """One dataset item as a picture: the upright frame with its 3D boxes above the BEV target panel.

    ``labels``: optional label objects (``.cls``, ``.box``) to draw by class, e.g. every object of the
    label file; without them the item's vehicle ``boxes`` are drawn. The picture is as wide as the frame.
    """
    frame = to_rgb8(item["image"])
    h, w = frame.shape[:2]
    if labels is not None:
        boxes = np.array([np.asarray(o.box, dtype=np.float64) for o in labels]).reshape(-1, 7)
        classes = [o.cls for o in labels]
    else:
        raw = item.get("boxes", np.zeros((0, 7)))
        boxes = np.asarray(raw.detach().cpu() if isinstance(raw, torch.Tensor) else raw).reshape(-1, 7)
        classes = None
    top = draw_boxes_fisheye(frame, boxes, camera, classes, thickness=max(1, round(h / 320)))
    if "stem" in item:
        cv2.putText(
            top, str(item["stem"]), (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA
        )
    vehicle = item.get("boxes")
    vehicle = (
        None
        if vehicle is None
        else np.asarray(vehicle.detach().cpu() if isinstance(vehicle, torch.Tensor) else vehicle)
    )
    grid = grid or BEVGrid()
    scale = 2
    while scale > 1 and 3 * grid.cols * scale + 16 > w:
        scale -= 1
    panel = bev_panel(item["bev_seg"], item["center"], item["offset"], vehicle, grid, scale=scale)
    if panel.shape[1] > w:  # a very small frame: shrink the panel to the frame width
        # cv2's default (bilinear) interpolation: a third positional argument would be cv2.resize's `dst`.
        panel = cv2.resize(panel, (w, max(1, round(panel.shape[0] * w / panel.shape[1]))))
    pad_total = w - panel.shape[1]
    pad = np.zeros((panel.shape[0], pad_total, 3), dtype=np.uint8)
    panel = np.concatenate((pad[:, : pad_total // 2], panel, pad[:, pad_total // 2 :]), axis=1)
    return np.concatenate((top, np.zeros((6, w, 3), np.uint8), panel), axis=0)


def save_png(path: str | Path, img: np.ndarray) -> Path:
    """Write an RGB image as PNG (creating parent folders); returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"save_png writes PNG files; {path} does not end in .png")
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = to_rgb8(img)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"OpenCV could not write {path}")
    return path
