"""The ego-centred BEV grid shared by targets, models, the renderer and the visualisations.

Facts: docs/reference.md (#lifting-lattice, #bev-grid, #iou-crops). Orientation: row 0 is the cell 49.75 m
ahead, column 0 the cell 49.75 m to the left; cell i has its centre at (size/2 − 0.5 − i)·resolution metres.
The continuous pixel coordinate of a metric point is ``row = rows/2 − x/res``, ``col = cols/2 − y/res``
(cell i covers [i, i + 1)).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

#: Height samples per pillar in metres below the camera (down-positive), docs/reference.md#lifting-lattice.
REFERENCE_HEIGHTS = (-3.375, -2.125, -0.875, 0.375, 1.625, 2.875, 4.125, 5.375)
#: Evaluation ranges in metres (full side of the centred square), docs/reference.md#iou-crops.
REFERENCE_RANGES_M = (100, 50, 20)


@dataclass(frozen=True)
class BEVGrid:
    """Square ego-centred BEV grid with pillars of ``len(heights)`` points each."""

    rows: int = 200
    cols: int = 200
    resolution: float = 0.5
    heights: Sequence[float] = field(default=REFERENCE_HEIGHTS)

    def __post_init__(self) -> None:
        if self.rows <= 0 or self.cols <= 0:
            raise ValueError(f"BEVGrid needs positive rows/cols, got {self.rows}×{self.cols}")
        if self.resolution <= 0:
            raise ValueError(f"BEVGrid.resolution must be > 0, got {self.resolution}")
        object.__setattr__(self, "heights", tuple(float(h) for h in self.heights))
        if len(self.heights) == 0:
            raise ValueError("BEVGrid.heights must hold at least one height")

    # ------------------------------------------------------------------ sizes
    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def num_heights(self) -> int:
        return len(self.heights)

    @property
    def extent_m(self) -> tuple[float, float]:
        """Half-extent (forward, lateral) in metres: ±50 m for the default grid."""
        return (self.rows * self.resolution / 2.0, self.cols * self.resolution / 2.0)

    def coarsened(self, stride: int = 1, heights: Sequence[float] | None = None) -> BEVGrid:
        """The grid over the same square with cells ``stride`` times larger (and other heights, if given).

        A model's sampling lattice: its outputs are upsampled ×``stride`` back to this grid.
        """
        if isinstance(stride, bool) or int(stride) != stride or stride < 1:
            raise ValueError(f"lattice stride must be a whole number >= 1, got {stride!r}")
        stride = int(stride)
        if self.rows % stride or self.cols % stride:
            raise ValueError(
                f"lattice stride {stride} does not divide the {self.rows}×{self.cols} grid: choose a stride that "
                f"divides both rows and cols"
            )
        return BEVGrid(
            rows=self.rows // stride,
            cols=self.cols // stride,
            resolution=self.resolution * stride,
            heights=self.heights if heights is None else heights,
        )

    # ------------------------------------------------------------------ conversions
    def metric_to_pixel(self, x, y):
        """LiDAR-frame (x, y) metres → continuous (row, col); works on floats, numpy arrays and tensors."""
        return (self.rows / 2.0 - x / self.resolution, self.cols / 2.0 - y / self.resolution)

    def pixel_to_metric(self, row, col):
        """Continuous (row, col) → LiDAR-frame (x, y) metres; cell centres are at row + 0.5, col + 0.5."""
        return ((self.rows / 2.0 - row) * self.resolution, (self.cols / 2.0 - col) * self.resolution)

    def cell_center(self, row, col):
        """Integer cell index (row, col) → metric (x, y) of that cell's centre."""
        return self.pixel_to_metric(row + 0.5, col + 0.5)

    def cell_of(self, x, y):
        """Metric (x, y) → integer cell (row, col) containing it (may lie outside the grid)."""
        r, c = self.metric_to_pixel(x, y)
        return (np.floor(r).astype(np.int64), np.floor(c).astype(np.int64))

    def cell_centers(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """(rows, cols, 2) tensor of the metric (x, y) of every cell centre."""
        r = torch.arange(self.rows, dtype=torch.float64) + 0.5
        c = torch.arange(self.cols, dtype=torch.float64) + 0.5
        x = (self.rows / 2.0 - r) * self.resolution
        y = (self.cols / 2.0 - c) * self.resolution
        xx, yy = torch.meshgrid(x, y, indexing="ij")
        return torch.stack((xx, yy), dim=-1).to(dtype)

    def lattice(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """(rows, cols, heights, 3) LiDAR-frame (x, y, z) of every lattice point; z = −height (heights are down)."""
        xy = self.cell_centers(torch.float64)
        z = -torch.tensor(self.heights, dtype=torch.float64)
        pts = torch.empty(self.rows, self.cols, self.num_heights, 3, dtype=torch.float64)
        pts[..., 0] = xy[..., 0, None]
        pts[..., 1] = xy[..., 1, None]
        pts[..., 2] = z
        return pts.to(dtype)

    def normalized_coords(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """(rows, cols, heights, 3) lattice coordinates scaled to [−1, 1] per axis (for coordinate embeddings)."""
        pts = self.lattice(torch.float64)
        hx, hy = self.extent_m
        h = torch.tensor(self.heights, dtype=torch.float64)
        zc, zr = -(h.max() + h.min()) / 2.0, max((h.max() - h.min()).item() / 2.0, 1e-9)
        out = torch.stack((pts[..., 0] / hx, pts[..., 1] / hy, (pts[..., 2] - zc) / zr), dim=-1)
        return out.to(dtype)

    # ------------------------------------------------------------------ crops
    def crop(self, range_m: float) -> tuple[slice, slice]:
        """Centred (row, col) slices of a square of side ``range_m`` metres: 100 → [0:200], 50 → [50:150], 20 → [80:120]."""
        half = range_m / (2.0 * self.resolution)
        if abs(half - round(half)) > 1e-6:
            raise ValueError(f"range {range_m} m is not a whole number of {self.resolution} m cells")
        half = int(round(half))
        if half <= 0 or 2 * half > min(self.rows, self.cols):
            raise ValueError(
                f"range {range_m} m does not fit the {self.rows}×{self.cols} grid at {self.resolution} m"
            )
        r0, c0 = self.rows // 2 - half, self.cols // 2 - half
        return (slice(r0, r0 + 2 * half), slice(c0, c0 + 2 * half))
