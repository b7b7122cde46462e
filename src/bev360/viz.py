"""Pictures a person checks at a glance: a model's BEV prediction, a validation step, a dataset item.

One renderer draws every picture (Matplotlib, Agg backend, one ``Figure`` per call, no pyplot state):
``prediction_picture`` (predict), ``validation_picture`` (the training callback) and ``show_sample``
(``python -m bev360.data show``) lay out titled panels on a fixed pixel grid and return an RGB uint8
(H, W, 3) array whose size depends only on which picture it is, never on the input frame's size or the data,
so the frames of a video stack into one mp4 (both sides are even, as H.264 wants).

BEV panels
----------
* Axes in metres of the LiDAR frame, ``imshow`` with the grid's ``extent``: x forward **up**, y left **to
  the left** (row 0 = the farthest cell ahead, column 0 = the farthest cell to the left,
  docs/reference.md#bev-grid, ``BEVGrid.metric_to_pixel``); the horizontal axis therefore reads +y at the
  left edge and −y at the right.
* Dashed squares mark the evaluation crops (``BEVGrid.crop``; 100/50/20 m by default), each labelled with
  its side; the ego vehicle is an arrow-shaped marker at the origin pointing forward (a symbol, 6 % of the
  panel side long, not to scale) in ``EGO_COLOUR``, a colour no map takes, outlined in black; a scale bar sits
  in the lower right; probability and heat maps have a colour bar; a legend below the panels names every colour.
* Every label and the scale bar drawn over the map (light on dark) carry a dark halo (``HALO``), so they stay
  readable over any cell, a predicted white or yellow one included.
* ``render_prediction``, ``render_validation`` and ``render_sample`` return a ``Picture``: the array and,
  per BEV panel, the transform from metres to its pixels (``Picture.pixel_of``) and where its marks lie
  (``Picture.marks``).

Input frames
------------
The input panel shows the frame upright, as the network sees it and as the training pictures show it: a raw
dual-fisheye frame (``input_format="dual_fisheye"``, what ``python -m bev360.predict`` reads) is turned upright
by ``bev360.data.images.raw_to_upright``; an upright frame (a dataset item) and an equirectangular panorama are
shown as they are.

Colours
-------
* Boxes in the fisheye frame, by class: Car green, Bus orange, Truck magenta, Pedestrian yellow, Cyclist
  cyan, any other class grey (``CLASS_COLOURS``); a box without a class is drawn in the Car colour.
* ``bev_overlay``: true positives green, false positives red, false negatives blue, on a dark background
  (``TP_COLOUR``, ``FP_COLOUR``, ``FN_COLOUR``, ``BEV_BACKGROUND``). Binary maps (ground truth, a
  thresholded prediction, the segmentation target) are ``MASK_COLOUR`` on ``BEV_BACKGROUND``;
  probabilities use the ``viridis`` colour map over [0, 1].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from matplotlib import patheffects
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.patches import Patch, Polygon, Rectangle

from bev360.data.images import raw_to_upright
from bev360.geometry.camera import DualFisheyeCamera
from bev360.geometry.grid import REFERENCE_RANGES_M, BEVGrid

__all__ = [
    "CLASS_COLOURS",
    "OTHER_COLOUR",
    "TP_COLOUR",
    "FP_COLOUR",
    "FN_COLOUR",
    "MASK_COLOUR",
    "BEV_BACKGROUND",
    "EGO_COLOUR",
    "HALO",
    "INPUT_FORMATS",
    "PROB_CMAP",
    "BOX_EDGES",
    "Picture",
    "to_rgb8",
    "box_corners",
    "draw_boxes_fisheye",
    "bev_overlay",
    "render_prediction",
    "prediction_picture",
    "render_validation",
    "validation_picture",
    "render_sample",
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
MASK_COLOUR = (235, 235, 235)
BEV_BACKGROUND = (22, 22, 26)
#: The ego marker's fill: a magenta no map colour takes (viridis, the masks, TP/FP/FN), outlined in black.
EGO_COLOUR = (255, 0, 200)
#: The dark outline under light text and the scale bar, so they read over a light cell as over a dark one.
HALO = (patheffects.withStroke(linewidth=1.8, foreground="black"),)
#: How the frame given to ``prediction_picture`` is laid out: ``upright`` (as a dataset item), the raw camera
#: frame ``dual_fisheye`` (turned upright for the picture) or an ``equirect`` panorama (shown as it is).
INPUT_FORMATS = ("upright", "dual_fisheye", "equirect")
#: Matplotlib colour map of probabilities and heat maps (0 → dark purple, 1 → yellow).
PROB_CMAP = "viridis"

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


# ---------------------------------------------------------------------------------------------- inputs
def _array(values: np.ndarray | torch.Tensor) -> np.ndarray:
    return values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)


def _mask2d(mask: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    m = np.squeeze(_array(mask))
    if m.ndim != 2:
        raise ValueError(
            f"{name} must be one (H, W) mask (a leading 1 is allowed), got shape {np.shape(mask)}"
        )
    return m > 0.5 if m.dtype != np.bool_ else m


def _frame(image: np.ndarray | torch.Tensor, where: str) -> np.ndarray:
    """The input frame as RGB uint8 (H, W, 3); anything but an (H, W, 3) or (3, H, W) image is a ValueError."""
    shape = tuple(image.shape) if isinstance(image, torch.Tensor) else np.shape(image)
    if len(shape) != 3 or 3 not in (shape[0], shape[-1]):
        raise ValueError(
            f"{where}: image must be an RGB frame, (H, W, 3) uint8 or (3, H, W) float in [0, 1], "
            f"got shape {shape}"
        )
    return to_rgb8(image)


def _upright(frame: np.ndarray, input_format: str, where: str) -> np.ndarray:
    """The frame as the input panel shows it: a raw dual-fisheye frame turned upright, any other as it is."""
    if input_format not in INPUT_FORMATS:
        raise ValueError(
            f"{where}: input_format={input_format!r}: expected one of {', '.join(INPUT_FORMATS)}"
        )
    if input_format != "dual_fisheye":
        return frame
    h, w = frame.shape[:2]
    if w != 2 * h:
        # A display copy a pixel off 2:1 (rounding when it was shrunk): the two lens squares are what matter.
        frame = cv2.resize(frame, (2 * h, h), interpolation=cv2.INTER_AREA)
    return raw_to_upright(frame)


def _bev_map(values: np.ndarray | torch.Tensor, name: str, where: str, grid: BEVGrid) -> np.ndarray:
    """One (R, C) map on ``grid`` as float32; another number of axes or another shape is a ValueError."""
    arr = _array(values)
    if arr.ndim != 2:
        raise ValueError(f"{where}: {name} must be one (R, C) BEV map, got shape {arr.shape}")
    if arr.shape != grid.shape:
        raise ValueError(
            f"{where}: {name} has shape {arr.shape} but the grid is {grid.rows}×{grid.cols} (R, C); pass the "
            "grid the map lies on (a model's output grid: model.grid)"
        )
    return arr.astype(np.float32)


def _sigmoid(logits: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * logits))  # no overflow for large |logits|


def _mark_ego(img: np.ndarray, scale: int) -> None:
    h, w = img.shape[:2]
    cy, cx = h // 2, w // 2
    cv2.rectangle(
        img, (cx - scale, cy - 2 * scale), (cx + scale - 1, cy + 2 * scale - 1), (255, 255, 255), -1
    )


def bev_overlay(
    pred_mask: np.ndarray | torch.Tensor, gt_mask: np.ndarray | torch.Tensor, mark_ego: bool = True
) -> np.ndarray:
    """(H, W, 3) uint8 comparison of two BEV masks: TP green, FP red, FN blue, the rest dark.

    Masks are boolean or 0/1 (threshold 0.5); pass ``logits > 0`` for a prediction. ``mark_ego`` paints the
    2 × 4 cells at the centre white (the renderer draws its own ego marker and turns this off).
    """
    pred, gt = _mask2d(pred_mask, "pred_mask"), _mask2d(gt_mask, "gt_mask")
    if pred.shape != gt.shape:
        raise ValueError(f"bev_overlay: pred_mask {pred.shape} and gt_mask {gt.shape} differ in shape")
    img = np.empty(pred.shape + (3,), dtype=np.uint8)
    img[:] = BEV_BACKGROUND
    img[pred & gt] = TP_COLOUR
    img[pred & ~gt] = FP_COLOUR
    img[~pred & gt] = FN_COLOUR
    if mark_ego:
        _mark_ego(img, 1)
    return img


# ---------------------------------------------------------------------------------------------- the renderer
# Fixed layout in pixels at _DPI (figure inches = pixels / _DPI), so the output size never depends on the data.
_DPI = 100
_PANEL = 280  # side of a BEV panel (the 200-cell reference grid at 1.4 px per cell)
_YAXIS = 62  # left of a row's first BEV panel: tick labels and the axis label
_YTICKS = 40  # left of a later BEV panel: tick labels only
_CBAR_GAP, _CBAR_W, _CBAR_TAIL = 8, 11, 52  # colour bar: gap, bar, its tick labels and label
_TOP = 34  # the figure title
_TITLE = 22  # a panel title
_XAXIS = 40  # below a BEV panel: tick labels and the axis label
_LEGEND = 28
_MARGIN = 12
_GAP = 10  # between the frame of show_sample and the BEV row
_FONT = 8.0
_RANGE_COLOUR = "#c9c9c9"
_BOX_EDGE = "0.35"


def _rgb(colour: tuple[int, int, int]) -> tuple[float, float, float]:
    return (colour[0] / 255.0, colour[1] / 255.0, colour[2] / 255.0)


@dataclass(frozen=True)
class _Slot:
    """One panel of a row: ``lead`` px of room on its left, the axes ``width`` px, a colour bar if labelled."""

    key: str
    lead: int
    width: int
    colorbar: str | None = None

    @property
    def span(self) -> int:
        return self.lead + self.width + (_CBAR_GAP + _CBAR_W + _CBAR_TAIL if self.colorbar else 0)


@dataclass
class _Layout:
    """A figure of fixed pixel size and the rectangles (x, y, w, h in px from the bottom left) of its axes."""

    fig: Figure
    canvas: FigureCanvasAgg
    rects: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)
    colorbars: dict[str, tuple[tuple[int, int, int, int], str]] = field(default_factory=dict)
    titles: dict[str, str] = field(default_factory=dict)
    legend: tuple[str, ...] = ()
    marks: dict[str, dict[str, Artist]] = field(default_factory=dict)

    def axes(self, key: str) -> Axes:
        return _add_axes(self.fig, self.rects[key])

    def colorbar(self, key: str, image: AxesImage) -> None:
        """The colour bar of panel ``key``'s ``image``, beside it, labelled as its slot says."""
        rect, label = self.colorbars[key]
        cb = self.fig.colorbar(image, cax=_add_axes(self.fig, rect))
        cb.set_label(label, fontsize=_FONT)
        cb.ax.tick_params(labelsize=_FONT - 1, length=2, pad=1)


def _even(px: int) -> int:
    return px + px % 2


def _add_axes(fig: Figure, rect: tuple[int, int, int, int]) -> Axes:
    w, h = fig.bbox.width, fig.bbox.height
    x, y, rw, rh = rect
    return fig.add_axes((x / w, y / h, rw / w, rh / h))


def _layout(slots: Sequence[_Slot], title: str | None, frame_height: int = 0) -> _Layout:
    """A row of panels (legend below, titles above), under a full-width ``frame`` panel if ``frame_height`` > 0."""
    width = _even(2 * _MARGIN + sum(s.span for s in slots))
    row_y = _MARGIN + _LEGEND + _XAXIS
    height = row_y + _PANEL + _TITLE + _TOP
    if frame_height:
        height += _GAP + frame_height + _TITLE
    height = _even(height)
    fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    layout = _Layout(fig, FigureCanvasAgg(fig))  # the canvas attaches itself: Agg, never a pyplot window
    x = _MARGIN
    for s in slots:
        layout.rects[s.key] = (x + s.lead, row_y, s.width, _PANEL)
        if s.colorbar:
            layout.colorbars[s.key] = ((x + s.lead + s.width + _CBAR_GAP, row_y, _CBAR_W, _PANEL), s.colorbar)
        x += s.span
    if frame_height:
        layout.rects["frame"] = (_MARGIN, row_y + _PANEL + _TITLE + _GAP, width - 2 * _MARGIN, frame_height)
    if title:
        fig.suptitle(title, x=0.5, y=1.0 - 8 / height, va="top", fontsize=_FONT + 2, fontweight="bold")
    return layout


def _fit(frame: np.ndarray, width: int, height: int) -> np.ndarray:
    """The frame shrunk (INTER_AREA) to fit ``width`` × ``height`` px; a frame that fits is returned as is."""
    h, w = frame.shape[:2]
    s = min(width / w, height / h)
    if s >= 1.0:
        return frame
    return cv2.resize(frame, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _frame_axes(layout: _Layout, key: str, frame: np.ndarray, title: str) -> Axes:
    """A titled panel of a camera frame (no axes), the frame scaled to fit, aspect kept."""
    ax = layout.axes(key)
    _, _, w, h = layout.rects[key]
    ax.imshow(_fit(frame, w, h), interpolation="nearest", aspect="equal")
    ax.set_axis_off()  # a photo: no ticks (and none to lay out)
    ax.set_title(title, fontsize=_FONT + 1, pad=4)
    layout.titles[key] = title
    return ax


def _nice_length(target: float) -> float:
    """The largest 1, 2 or 5 × 10^k not above ``target`` (a scale bar length)."""
    base = 10.0 ** np.floor(np.log10(target))
    return float(max(m * base for m in (1.0, 2.0, 5.0) if m * base <= target))


def _check_ranges(grid: BEVGrid, ranges_m: Sequence[float], where: str) -> list[tuple[float, slice, slice]]:
    out = []
    for r in ranges_m:
        try:
            rows, cols = grid.crop(r)
        except ValueError as err:
            raise ValueError(
                f"{where}: ranges_m={tuple(ranges_m)}: {err}; pass ranges that fit the grid"
            ) from err
        out.append((float(r), rows, cols))
    return out


def _bev_axes(
    layout: _Layout,
    key: str,
    data: np.ndarray,
    grid: BEVGrid,
    ranges: Sequence[tuple[float, slice, slice]],
    title: str,
    ylabel: bool,
    **imshow: Any,
) -> tuple[Axes, AxesImage]:
    """A BEV panel: ``data`` (R, C) or (R, C, 3) on ``grid`` in metres, range squares, ego marker, scale bar."""
    ax = layout.axes(key)
    ex, ey = grid.extent_m
    ax.set_facecolor(_rgb(BEV_BACKGROUND))
    # extent (left, right, bottom, top): +y (left) at the left edge, +x (forward) at the top; row 0 on top.
    im = ax.imshow(
        data, extent=(ey, -ey, -ex, ex), origin="upper", interpolation="nearest", aspect="equal", **imshow
    )
    ax.set_xlim(ey, -ey)
    ax.set_ylim(-ex, ex)
    ax.set_title(title, fontsize=_FONT + 1, pad=4)
    layout.titles[key] = title
    ax.set_xlabel("y: left (m)", fontsize=_FONT, labelpad=1)
    if ylabel:
        ax.set_ylabel("x: forward (m)", fontsize=_FONT, labelpad=1)
    ax.tick_params(labelsize=_FONT - 1, length=2, pad=1)
    marks = layout.marks.setdefault(key, {})
    for side, rows, cols in ranges:
        x_top, y_left = grid.pixel_to_metric(rows.start, cols.start)
        x_bottom, y_right = grid.pixel_to_metric(rows.stop, cols.stop)
        ax.add_patch(
            Rectangle(
                (y_right, x_bottom),
                y_left - y_right,
                x_top - x_bottom,
                fill=False,
                edgecolor=_RANGE_COLOUR,
                linestyle=(0, (4, 3)),
                linewidth=0.9,
                path_effects=[patheffects.withStroke(linewidth=1.8, foreground="black")],
            )
        )
        marks[f"range {side:g} m"] = ax.annotate(
            f"{side:g} m",
            (y_left, x_top),
            xytext=(2, -2),
            textcoords="offset points",
            ha="left",
            va="top",
            fontsize=_FONT - 1.5,
            color=_RANGE_COLOUR,
            path_effects=list(HALO),
        )
    # The ego vehicle: an arrow-shaped marker at the origin pointing forward, 6 % of the panel side long.
    length = 0.12 * ex
    half = 0.2 * length
    ego = [
        (half, -length / 2),
        (-half, -length / 2),
        (-half, length / 6),
        (0.0, length / 2),
        (half, length / 6),
    ]
    marks["ego"] = ax.add_patch(
        Polygon(ego, closed=True, facecolor=_rgb(EGO_COLOUR), edgecolor="black", linewidth=1.0, zorder=4)
    )
    # The scale bar in the lower right corner (x axis runs from +y on the left to -y on the right), its length
    # written above it; both white with the dark halo.
    bar = _nice_length(0.4 * ey)
    inset, thick = 0.05 * ey, 0.02 * ex
    marks["scale bar"] = ax.add_patch(
        Rectangle(
            (-ey + inset, -ex + inset),
            bar,
            thick,
            facecolor="white",
            edgecolor="none",
            path_effects=list(HALO),
            zorder=5,
        )
    )
    marks["scale label"] = ax.annotate(
        f"{bar:g} m",
        (-ey + inset + bar / 2, -ex + inset + thick),
        xytext=(0, 2),
        textcoords="offset points",
        ha="center",
        va="bottom",
        fontsize=_FONT - 1,
        color="white",
        path_effects=list(HALO),
        zorder=5,
    )
    return ax, im


def _patch(colour: tuple[int, int, int], label: str) -> Patch:
    return Patch(facecolor=_rgb(colour), edgecolor=_BOX_EDGE, linewidth=0.6, label=label)


def _bev_handles(ranges: Sequence[tuple[float, slice, slice]]) -> list[Patch]:
    """Legend entries every BEV picture shares: the ego marker and the range squares."""
    handles = [
        Patch(facecolor=_rgb(EGO_COLOUR), edgecolor="black", linewidth=0.8, label="ego vehicle (forward up)")
    ]
    if ranges:
        sides = "/".join(f"{side:g}" for side, _, _ in ranges)
        handles.append(
            Patch(
                facecolor="none",
                edgecolor="0.55",
                linestyle="--",
                linewidth=1.0,
                label=f"range squares {sides} m",
            )
        )
    return handles


def _legend(layout: _Layout, handles: Sequence[Patch]) -> None:
    fig = layout.fig
    layout.legend = tuple(str(h.get_label()) for h in handles)
    fig.legend(
        handles=list(handles),
        loc="lower center",
        bbox_to_anchor=(0.5, (_MARGIN - 4) / fig.bbox.height),
        ncol=len(handles),
        frameon=False,
        fontsize=_FONT,
        handlelength=1.6,
        columnspacing=1.6,
        borderaxespad=0.0,
    )


@dataclass(frozen=True)
class Picture:
    """A rendered picture: the RGB uint8 (H, W, 3) ``image`` and where its BEV panels lie in it.

    ``panels`` maps each BEV panel's name to the 3 × 3 affine that takes LiDAR-frame metres ``(y, x, 1)``
    to image pixels ``(col, row, 1)`` (continuous: pixel i covers [i, i + 1)), read from the axes'
    ``transData`` after drawing. ``titles`` holds every panel's title by name (the BEV panels and the
    ``"input"`` or ``"frame"`` panel), ``legend`` the labels of the legend below the panels, in order.
    ``marks`` maps each BEV panel's name to the boxes ``(row0, row1, col0, col1)`` (image pixels, end
    exclusive) of what is drawn over its map: ``"ego"``, ``"scale bar"``, ``"scale label"`` and
    ``"range <side> m"`` (each range square's label).
    """

    image: np.ndarray
    panels: Mapping[str, np.ndarray]
    titles: Mapping[str, str]
    legend: tuple[str, ...]
    marks: Mapping[str, Mapping[str, tuple[int, int, int, int]]] = field(default_factory=dict)

    def pixel_of(self, panel: str, x_m: Any, y_m: Any) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) in ``image`` of the point ``x_m`` metres forward, ``y_m`` metres left, in ``panel``."""
        if panel not in self.panels:
            raise KeyError(f"no BEV panel {panel!r} in this picture; it has {sorted(self.panels)}")
        m = self.panels[panel]
        x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
        return m[1, 0] * y + m[1, 1] * x + m[1, 2], m[0, 0] * y + m[0, 1] * x + m[0, 2]


def _finish(layout: _Layout, bev: Mapping[str, Axes]) -> Picture:
    """Draw the figure once with Agg; its RGB pixels and the metres → pixel transform of each BEV panel."""
    layout.canvas.draw()
    image = np.ascontiguousarray(np.asarray(layout.canvas.buffer_rgba())[..., :3])
    # Display coordinates grow upwards from the bottom left; array rows grow downwards from the top.
    flip = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, image.shape[0]], [0.0, 0.0, 1.0]])
    panels = {key: flip @ ax.transData.get_affine().get_matrix() for key, ax in bev.items()}
    renderer = layout.canvas.get_renderer()
    marks = {
        key: {
            name: _box(artist, renderer, image.shape[0]) for name, artist in layout.marks.get(key, {}).items()
        }
        for key in bev
    }
    return Picture(image=image, panels=panels, titles=dict(layout.titles), legend=layout.legend, marks=marks)


def _box(artist: Artist, renderer: Any, height: int) -> tuple[int, int, int, int]:
    """An artist's drawn extent as image pixels ``(row0, row1, col0, col1)``, end exclusive."""
    b = artist.get_window_extent(renderer)
    return (
        int(np.floor(height - b.y1)),
        int(np.ceil(height - b.y0)),
        int(np.floor(b.x0)),
        int(np.ceil(b.x1)),
    )


# ---------------------------------------------------------------------------------------------- the pictures
def render_prediction(
    image: np.ndarray | torch.Tensor,
    prob: np.ndarray | torch.Tensor,
    grid: BEVGrid,
    threshold: float = 0.5,
    title: str | None = None,
    ranges_m: Sequence[float] = REFERENCE_RANGES_M,
    input_size: tuple[int, int] | None = None,
    input_format: str = "upright",
) -> Picture:
    """``prediction_picture`` with the panel transforms: BEV panels ``"prob"`` and ``"mask"``."""
    where = "prediction_picture"
    given = _frame(image, where)
    frame = _upright(given, input_format, where)
    p = _bev_map(prob, "prob", where, grid)
    if not 0.0 <= float(threshold) <= 1.0:
        raise ValueError(f"{where}: threshold must be a probability in [0, 1], got {threshold}")
    ranges = _check_ranges(grid, ranges_m, where)
    layout = _layout(
        [
            _Slot("input", 0, 2 * _PANEL),
            _Slot("prob", _YAXIS, _PANEL, colorbar="P(vehicle)"),
            _Slot("mask", _YTICKS, _PANEL),
        ],
        title,
    )
    w, h = input_size if input_size is not None else (given.shape[1], given.shape[0])
    _frame_axes(layout, "input", frame, f"input ({w}×{h} px)")
    ax_prob, im = _bev_axes(
        layout, "prob", p, grid, ranges, "P(vehicle)", True, cmap=PROB_CMAP, vmin=0.0, vmax=1.0
    )
    layout.colorbar("prob", im)
    mask = p > threshold
    rgb = np.empty(p.shape + (3,), dtype=np.uint8)
    rgb[:] = BEV_BACKGROUND
    rgb[mask] = MASK_COLOUR
    ax_mask, _ = _bev_axes(
        layout, "mask", rgb, grid, ranges, f"vehicle: P > {threshold:g} ({int(mask.sum())} cells)", False
    )
    _legend(layout, [_patch(MASK_COLOUR, f"vehicle (P > {threshold:g})"), *_bev_handles(ranges)])
    return _finish(layout, {"prob": ax_prob, "mask": ax_mask})


def prediction_picture(
    image: np.ndarray | torch.Tensor,
    prob: np.ndarray | torch.Tensor,
    grid: BEVGrid,
    threshold: float = 0.5,
    title: str | None = None,
    ranges_m: Sequence[float] = REFERENCE_RANGES_M,
    input_size: tuple[int, int] | None = None,
    input_format: str = "upright",
) -> np.ndarray:
    """RGB uint8 (416, 1318, 3) picture of one prediction: ``input | P(vehicle) | vehicle > threshold``.

    ``image``: the input frame as the user gave it, RGB uint8 (H, W, 3) of any size or a (3, H, W) float
    tensor in [0, 1], laid out as ``input_format`` says (``INPUT_FORMATS``; a raw ``dual_fisheye`` frame is
    shown upright, ``raw_to_upright``); it is shrunk to its 560 × 280 px panel, aspect kept. ``input_size``
    (W, H): the size the panel title gives, when ``image`` is already a reduced copy of the frame (default:
    ``image``'s own). ``prob``: the (R, C) vehicle probability on ``grid``. A cell is a vehicle when
    ``prob > threshold``. The size is the same for every input, so the pictures of a video's frames stack into
    one mp4. Raises ValueError naming the argument and its shape for an image that is not HWC/CHW RGB, a
    ``prob`` that is not 2-D or not ``grid.shape``, a threshold outside [0, 1], an unknown ``input_format``
    and ``ranges_m`` that do not fit the grid.
    """
    return render_prediction(image, prob, grid, threshold, title, ranges_m, input_size, input_format).image


def render_validation(
    image: np.ndarray | torch.Tensor,
    target: np.ndarray | torch.Tensor,
    logits: np.ndarray | torch.Tensor,
    grid: BEVGrid,
    ranges_m: Sequence[float] = REFERENCE_RANGES_M,
    title: str | None = None,
) -> Picture:
    """``validation_picture`` with the panel transforms: BEV panels ``"truth"``, ``"prob"``, ``"overlay"``."""
    where = "validation_picture"
    frame = _frame(image, where)
    gt = _bev_map(target, "target", where, grid) > 0.5
    lg = _bev_map(logits, "logits", where, grid)
    ranges = _check_ranges(grid, ranges_m, where)
    layout = _layout(
        [
            _Slot("input", 0, 2 * _PANEL),
            _Slot("truth", _YAXIS, _PANEL),
            _Slot("prob", _YTICKS, _PANEL, colorbar="P(vehicle)"),
            _Slot("overlay", _YTICKS, _PANEL),
        ],
        title,
    )
    _frame_axes(layout, "input", frame, f"input ({frame.shape[1]}×{frame.shape[0]} px)")
    truth = np.empty(gt.shape + (3,), dtype=np.uint8)
    truth[:] = BEV_BACKGROUND
    truth[gt] = MASK_COLOUR
    ax_truth, _ = _bev_axes(
        layout, "truth", truth, grid, ranges, f"ground truth ({int(gt.sum())} cells)", True
    )
    ax_prob, im = _bev_axes(
        layout, "prob", _sigmoid(lg), grid, ranges, "P(vehicle)", False, cmap=PROB_CMAP, vmin=0.0, vmax=1.0
    )
    layout.colorbar("prob", im)
    pred = lg > 0
    union = int((pred | gt).sum())
    iou = f"IoU {int((pred & gt).sum()) / union:.2f}" if union else "nothing predicted or labelled"
    ax_overlay, _ = _bev_axes(
        layout,
        "overlay",
        bev_overlay(pred, gt, mark_ego=False),
        grid,
        ranges,
        f"logit > 0 vs truth: {iou}",
        False,
    )
    handles = [
        _patch(TP_COLOUR, "true positive"),
        _patch(FP_COLOUR, "false positive"),
        _patch(FN_COLOUR, "false negative"),
        _patch(MASK_COLOUR, "ground truth"),
        *_bev_handles(ranges),
    ]
    _legend(layout, handles)
    return _finish(layout, {"truth": ax_truth, "prob": ax_prob, "overlay": ax_overlay})


def validation_picture(
    image: np.ndarray | torch.Tensor,
    target: np.ndarray | torch.Tensor,
    logits: np.ndarray | torch.Tensor,
    grid: BEVGrid,
    ranges_m: Sequence[float] = REFERENCE_RANGES_M,
    title: str | None = None,
) -> np.ndarray:
    """RGB uint8 (416, 1638, 3) picture of one validation sample: ``input | ground truth | P(vehicle) | TP/FP/FN``.

    ``image`` as in ``prediction_picture``; ``target`` the (R, C) vehicle mask (> 0.5) and ``logits`` the
    (R, C) logits on ``grid``. A cell is predicted when its logit is > 0, as RangeIoU counts it; the last
    panel is ``bev_overlay`` (TP green, FP red, FN blue) and its title gives this map's IoU. Raises ValueError
    naming the argument and its shape for a bad image, a map that is not 2-D or not ``grid.shape``, and
    ``ranges_m`` that do not fit the grid.
    """
    return render_validation(image, target, logits, grid, ranges_m, title).image


def _channel0(values: np.ndarray | torch.Tensor) -> np.ndarray:
    arr = _array(values)
    return arr[0] if arr.ndim == 3 else arr


def render_sample(
    item: Mapping[str, Any],
    labels: Sequence[Any] | None = None,
    camera: DualFisheyeCamera | None = None,
    grid: BEVGrid | None = None,
    ranges_m: Sequence[float] = REFERENCE_RANGES_M,
) -> Picture:
    """``show_sample`` with the panel transforms: BEV panels ``"seg"``, ``"center"``, ``"offset"``."""
    where = "show_sample"
    frame = _frame(item["image"], where)
    h = frame.shape[0]
    if labels is not None:
        boxes = np.array([np.asarray(o.box, dtype=np.float64) for o in labels]).reshape(-1, 7)
        classes: list[str] | None = [o.cls for o in labels]
    else:
        boxes = _array(item.get("boxes", np.zeros((0, 7)))).astype(np.float64).reshape(-1, 7)
        classes = None
    grid = grid or BEVGrid()
    seg = _bev_map(_channel0(item["bev_seg"]), "bev_seg", where, grid) > 0.5
    center = _bev_map(_channel0(item["center"]), "center", where, grid)
    offset = _array(item["offset"]).astype(np.float32)
    if offset.shape != (2, *grid.shape):
        raise ValueError(
            f"{where}: offset has shape {offset.shape}, expected (2, {grid.rows}, {grid.cols}) on the "
            f"{grid.rows}×{grid.cols} grid"
        )
    ranges = _check_ranges(grid, ranges_m, where)
    slots = [
        _Slot("seg", _YAXIS, _PANEL),
        _Slot("center", _YTICKS, _PANEL, colorbar="heat"),
        _Slot("offset", _YTICKS, _PANEL, colorbar="cells"),
    ]
    frame_width = sum(s.span for s in slots)
    title = f"frame {item['stem']}" if "stem" in item else None
    layout = _layout(slots, title, frame_height=frame_width // 2)

    drawn = draw_boxes_fisheye(frame, boxes, camera, classes, thickness=max(1, round(h / 320)))
    ax_frame = _frame_axes(
        layout, "frame", drawn, f"upright frame ({frame.shape[1]}×{h} px) with {len(boxes)} 3D boxes"
    )
    names = ["vehicle box"] if classes is None else sorted(set(classes))
    if len(boxes):
        ax_frame.legend(
            handles=[_patch(CLASS_COLOURS["Car"] if classes is None else _colour(n), n) for n in names],
            loc="upper right",
            fontsize=_FONT - 1,
            framealpha=0.7,
            ncol=min(len(names), 5),
        )

    rgb = np.empty(seg.shape + (3,), dtype=np.uint8)
    rgb[:] = BEV_BACKGROUND
    rgb[seg] = MASK_COLOUR
    ax_seg, _ = _bev_axes(layout, "seg", rgb, grid, ranges, f"bev_seg ({int(seg.sum())} vehicle cells)", True)
    vehicle = item.get("boxes")
    footprints = np.zeros((0, 7)) if vehicle is None else _array(vehicle).astype(np.float64).reshape(-1, 7)
    for corners in box_corners(footprints)[:, :4, :2]:
        ax_seg.add_patch(
            Polygon(
                corners[:, ::-1], closed=True, fill=False, edgecolor=_rgb(CLASS_COLOURS["Car"]), linewidth=0.9
            )
        )
    ax_center, im = _bev_axes(
        layout,
        "center",
        center,
        grid,
        ranges,
        f"centre heatmap (max {float(center.max()):.2f})",
        False,
        cmap=PROB_CMAP,
        vmin=0.0,
        vmax=1.0,
    )
    layout.colorbar("center", im)
    magnitude = np.hypot(offset[0], offset[1])
    top = max(float(magnitude.max()), 1.0)
    ax_offset, im = _bev_axes(
        layout,
        "offset",
        magnitude,
        grid,
        ranges,
        f"|offset| to the centre (max {float(magnitude.max()):.1f})",
        False,
        cmap=PROB_CMAP,
        vmin=0.0,
        vmax=top,
    )
    layout.colorbar("offset", im)
    handles = [
        _patch(MASK_COLOUR, "vehicle target (bev_seg)"),
        Patch(
            facecolor="none",
            edgecolor=_rgb(CLASS_COLOURS["Car"]),
            linewidth=1.0,
            label="vehicle box footprint",
        ),
        *_bev_handles(ranges),
    ]
    _legend(layout, handles)
    return _finish(layout, {"seg": ax_seg, "center": ax_center, "offset": ax_offset})


def show_sample(
    item: Mapping[str, Any],
    labels: Sequence[Any] | None = None,
    camera: DualFisheyeCamera | None = None,
    grid: BEVGrid | None = None,
    ranges_m: Sequence[float] = REFERENCE_RANGES_M,
) -> np.ndarray:
    """One dataset item as an RGB uint8 (1010, 1148, 3) picture: the frame with its 3D boxes above its targets.

    The upright frame (``item["image"]``) has its boxes drawn by ``draw_boxes_fisheye`` through ``camera``:
    ``labels`` (objects with ``.cls`` and ``.box``, e.g. every object of the label file) by class, or else
    the item's vehicle ``boxes``. Below it three BEV panels on ``grid`` (default ``BEVGrid()``; pass the
    dataset's ``grid``): the segmentation target with the vehicle box footprints, the centre heatmap and
    |offset| (cells to the object's centre). Shape mismatches with ``grid`` are a ValueError naming the key.
    """
    return render_sample(item, labels, camera, grid, ranges_m).image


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
