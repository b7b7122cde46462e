"""3D boxes → BEV training targets: segmentation footprint, centre heatmap and centre offsets.

Two modes:

* ``legacy`` reproduces the reference raster bit for bit (docs/reference.md#legacy-footprints,
  #centre-heatmap, #centre-offsets): truncated centre pixel, rectangle rotated by degrees(−yaw) + 90 clockwise
  on screen, corners truncated to int32, inclusive ``cv2.fillPoly``; Gaussian centre on the *rounded* centre;
  offsets summed where footprints overlap. Its footprints are ≈ 1 px larger per dimension and ≈ 0.5 px
  shifted toward lower indices (#footprint-bias).
* ``exact`` samples the true rotated rectangle at cell centres (convention B: cell (r, c) has its centre at
  continuous (r + 0.5, c + 0.5)), puts the Gaussian and the offsets on the exact continuous centre, and gives an
  overlapped cell the offset of its nearest object.

All maps are float32 numpy arrays on the ``BEVGrid`` (200 × 200 at 0.5 m by default).

Label names reach the class groups (``vehicle``, ``pedestrian``) through a class map (``data.class_map``): label
name → group, or None for a name ignored on purpose. The default, ``DEFAULT_CLASS_MAP``, keeps the reference's
classes (docs/reference.md#label-files): Car, Bus, Truck → vehicle (the benchmark's "Car"), Pedestrian →
pedestrian; it also ignores by name the synthetic set's distractors (Cyclist, Pole, Tree), which the reference
ignores like every class it does not keep. Matching is exact, case included: a name the map does not list is
ignored and reported (``unknown_classes``), so an export that writes ``car`` adds ``car: vehicle`` to the map.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from bev360.data.layout import VEHICLE_CLASSES, LabelObject
from bev360.geometry.grid import BEVGrid

#: Centre-heatmap Gaussian σ in pixels, and the value below which it is zeroed
#: (docs/reference.md#centre-heatmap).
CENTER_SIGMA_PX = 3.0
CENTER_FLOOR = 1e-3
MODES = ("legacy", "exact")
#: Label-class groups that can become ``bev_seg`` channels; "vehicle" is the benchmark's "Car"
#: (docs/reference.md#label-files).
CLASS_GROUPS: dict[str, tuple[str, ...]] = {"vehicle": VEHICLE_CLASSES, "pedestrian": ("Pedestrian",)}
#: Label names the synthetic generator writes for its distractors; ignored by name (bev360.data.synthetic).
IGNORED_CLASSES = ("Cyclist", "Pole", "Tree")
#: Label name → class group, or None (ignored on purpose): the reference's classes (see the module docstring).
DEFAULT_CLASS_MAP: dict[str, str | None] = {
    **{name: group for group, names in CLASS_GROUPS.items() for name in names},
    **dict.fromkeys(IGNORED_CLASSES),
}

ClassMap = Mapping[str, str | None]


def check_class_map(class_map: ClassMap | None = None) -> dict[str, str | None]:
    """``class_map`` as a checked dict (None → ``DEFAULT_CLASS_MAP``); errors name the ``data.class_map`` key."""
    if class_map is None:
        return dict(DEFAULT_CLASS_MAP)
    if not isinstance(class_map, Mapping):
        raise TypeError(
            f"data.class_map must map label names to a class group, got {type(class_map).__name__}"
        )
    checked: dict[str, str | None] = {}
    for name, group in class_map.items():
        if not isinstance(name, str) or not name or any(ch.isspace() for ch in name):
            raise ValueError(
                f"data.class_map: {name!r} is not a label name (one word, as the label files write it)"
            )
        if group is not None and group not in CLASS_GROUPS:
            raise ValueError(
                f"data.class_map.{name}: {group!r} is not a class group; map each label name to one of "
                f"{tuple(CLASS_GROUPS)}, or to null to ignore it"
            )
        checked[name] = group
    if "vehicle" not in checked.values():
        raise ValueError(
            f"data.class_map maps no label name to 'vehicle', so every vehicle target would be empty; "
            f"the default is {DEFAULT_CLASS_MAP}"
        )
    return checked


def unknown_classes(counts: Mapping[str, int], class_map: ClassMap | None = None) -> dict[str, int]:
    """The entries of ``counts`` (label name → objects) whose name the class map does not list, by name."""
    known = check_class_map(class_map)
    return {name: n for name, n in sorted(counts.items()) if name not in known}


def describe_unknown(unknown: Mapping[str, int], class_map: ClassMap | None = None) -> str:
    """``"car: 12 (did you mean Car?), Van: 3"``: unknown names with their counts and a casing hint."""
    by_lower = {name.lower(): name for name in check_class_map(class_map)}
    parts = []
    for name, n in unknown.items():
        near = by_lower.get(name.lower())
        parts.append(f"{name}: {n}" + (f" (did you mean {near}?)" if near else ""))
    return ", ".join(parts)


def _check_boxes(boxes: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"boxes must be (N, 7) [x, y, z, dx, dy, dz, yaw], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("boxes contain NaN or inf")
    if np.any(arr[:, 3:5] < 0):
        raise ValueError("boxes have a negative extent dx or dy")
    return arr


#: Largest pixel coordinate the legacy raster's int32 corner cast holds.
_INT32_MAX = np.iinfo(np.int32).max


def _check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"unknown target mode {mode!r}; expected one of {MODES}")
    return mode


def _pixel_index_grids(grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.meshgrid(
        np.arange(grid.rows, dtype=np.float64), np.arange(grid.cols, dtype=np.float64), indexing="ij"
    )
    return rows, cols


# ---------------------------------------------------------------------------------------------- footprints
def _legacy_footprint(box: np.ndarray, grid: BEVGrid) -> np.ndarray:
    x, y, _, dx, dy, _, yaw = box
    r_c, c_c = grid.metric_to_pixel(x, y)
    row0, col0 = float(np.trunc(r_c)), float(np.trunc(c_c))  # Python int(): toward zero
    half_w, half_h = (
        dx / grid.resolution / 2.0,
        dy / grid.resolution / 2.0,
    )  # length along columns before rotation
    theta = np.radians(np.degrees(-yaw) + 90.0)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    local = np.array([[-half_w, -half_h], [half_w, -half_h], [half_w, half_h], [-half_w, half_h]])
    # (col, row) with row pointing down: this rotation turns clockwise on screen for positive theta.
    pts = np.stack(
        (col0 + local[:, 0] * cos_t - local[:, 1] * sin_t, row0 + local[:, 0] * sin_t + local[:, 1] * cos_t),
        axis=1,
    )
    if not np.all(np.abs(pts) < _INT32_MAX):
        # The reference casts the corners to int32; past that range the cast wraps and the box vanishes.
        raise ValueError(
            f"box {box.tolist()} reaches pixel {np.abs(pts).max():.3g}, past the legacy raster's int32 corners; "
            "check its size and position (read_labels refuses such lines)"
        )
    mask = np.zeros(grid.shape, dtype=np.uint8)
    cv2.fillPoly(mask, [pts.astype(np.int32).reshape(-1, 1, 2)], 1)
    return mask.astype(bool)


def _exact_footprint(box: np.ndarray, grid: BEVGrid, cell_x: np.ndarray, cell_y: np.ndarray) -> np.ndarray:
    x, y, _, dx, dy, _, yaw = box
    ex, ey = cell_x - x, cell_y - y
    along = ex * np.cos(yaw) + ey * np.sin(yaw)
    across = -ex * np.sin(yaw) + ey * np.cos(yaw)
    # Half-open intervals so that adjacent boxes sharing an edge never both claim a cell centre lying on it.
    return (along >= -dx / 2) & (along < dx / 2) & (across >= -dy / 2) & (across < dy / 2)


def _footprints(boxes: np.ndarray, mode: str, grid: BEVGrid) -> list[np.ndarray]:
    if mode == "legacy":
        return [_legacy_footprint(b, grid) for b in boxes]
    rows, cols = _pixel_index_grids(grid)
    cell_x, cell_y = grid.pixel_to_metric(rows + 0.5, cols + 0.5)
    return [_exact_footprint(b, grid, cell_x, cell_y) for b in boxes]


def _segmentation(boxes: np.ndarray, mode: str, grid: BEVGrid) -> np.ndarray:
    seg = np.zeros(grid.shape, dtype=bool)
    for mask in _footprints(boxes, mode, grid):
        seg |= mask
    return seg.astype(np.float32)


# ---------------------------------------------------------------------------------------------- centre and offset
def _center_offset(boxes: np.ndarray, mode: str, grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    center = np.zeros(grid.shape, dtype=np.float64)
    offset = np.zeros((2, *grid.shape), dtype=np.float64)
    if len(boxes) == 0:
        return center.astype(np.float32), offset.astype(np.float32)
    rows, cols = _pixel_index_grids(grid)
    if mode == "exact":
        rows, cols = rows + 0.5, cols + 0.5  # sample at cell centres (convention B)
    best = np.full(grid.shape, np.inf)
    for box, mask in zip(boxes, _footprints(boxes, mode, grid)):
        r_c, c_c = grid.metric_to_pixel(box[0], box[1])
        if mode == "legacy":
            r_c, c_c = np.round(r_c), np.round(c_c)  # half to even, like torch.round in the reference
        d_row, d_col = r_c - rows, c_c - cols
        dist2 = d_row**2 + d_col**2
        heat = np.exp(-dist2 / (2.0 * CENTER_SIGMA_PX**2))
        heat[heat < CENTER_FLOOR] = 0.0
        np.maximum(center, heat, out=center)
        if mode == "legacy":
            # Reference quirk (docs/reference.md#centre-offsets, #quirk-overlapping-offsets-summed): each
            # object's offsets are masked by its own footprint and summed.
            offset[0] += d_row * mask
            offset[1] += d_col * mask
        else:
            take = mask & (dist2 < best)
            best[take] = dist2[take]
            offset[0][take] = d_row[take]
            offset[1][take] = d_col[take]
    return center.astype(np.float32), offset.astype(np.float32)


# ---------------------------------------------------------------------------------------------- public API
def rasterize(
    boxes: np.ndarray | Sequence[Sequence[float]],
    mode: str = "legacy",
    grid: BEVGrid | None = None,
    classes: Sequence[int] | np.ndarray | None = None,
    num_channels: int | None = None,
) -> dict[str, np.ndarray]:
    """Boxes (N, 7) ``[x, y, z, dx, dy, dz, yaw]`` → float32 ``bev_seg`` (C, R, C), ``center`` (1, …), ``offset`` (2, …).

    ``classes`` optionally gives each box's ``bev_seg`` channel (default: all in channel 0); ``num_channels``
    fixes the channel count (default: highest channel + 1). Centre and offset come from channel-0 boxes.
    """
    _check_mode(mode)
    grid = grid or BEVGrid()
    boxes = _check_boxes(boxes)
    channel = np.zeros(len(boxes), dtype=np.int64) if classes is None else np.asarray(classes, dtype=np.int64)
    if channel.shape != (len(boxes),):
        raise ValueError(f"classes must give one channel per box ({len(boxes)}), got shape {channel.shape}")
    if channel.size and channel.min() < 0:
        raise ValueError("classes holds a negative channel index")
    n_ch = num_channels if num_channels is not None else (int(channel.max()) + 1 if channel.size else 1)
    if channel.size and channel.max() >= n_ch:
        raise ValueError(f"class channel {int(channel.max())} does not fit num_channels={n_ch}")
    seg = np.stack([_segmentation(boxes[channel == k], mode, grid) for k in range(n_ch)])
    center, offset = _center_offset(boxes[channel == 0], mode, grid)
    return {"bev_seg": seg, "center": center[None], "offset": offset}


def class_boxes(
    objects: Sequence[LabelObject], group: str = "vehicle", class_map: ClassMap | None = None
) -> np.ndarray:
    """(N, 7) float64 boxes of the objects whose class the class map sends to ``group``."""
    if group not in CLASS_GROUPS:
        raise ValueError(f"unknown class group {group!r}; expected one of {tuple(CLASS_GROUPS)}")
    groups = check_class_map(class_map)
    picked = [o.box for o in objects if groups.get(o.cls) == group]
    return _check_boxes(np.stack(picked)) if picked else np.zeros((0, 7))


def rasterize_labels(
    objects: Sequence[LabelObject],
    mode: str = "legacy",
    classes: Sequence[str] = ("vehicle",),
    grid: BEVGrid | None = None,
    class_map: ClassMap | None = None,
) -> dict[str, np.ndarray]:
    """Label objects → targets with one ``bev_seg`` channel per class group; centre/offset from vehicles only.

    ``class_map`` (label name → group or None; default ``DEFAULT_CLASS_MAP``) decides each object's group.
    """
    _check_mode(mode)
    grid = grid or BEVGrid()
    classes = tuple(classes)
    if not classes or len(set(classes)) != len(classes):
        raise ValueError(
            f"classes must be a non-empty list of distinct groups from {tuple(CLASS_GROUPS)}, got {classes}"
        )
    groups = check_class_map(class_map)
    seg = np.stack([_segmentation(class_boxes(objects, g, groups), mode, grid) for g in classes])
    center, offset = _center_offset(class_boxes(objects, "vehicle", groups), mode, grid)
    return {"bev_seg": seg, "center": center[None], "offset": offset}
