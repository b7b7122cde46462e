"""LiDAR points for BEV models: a batch's per-frame sweeps packed into one list of points with their BEV cells.

The dataset reads a frame's OS1-128 sweep only with ``load_lidar=True`` (``data.load_lidar``): the camera models
never pay for the 9 MB per frame (docs/reference.md#quirk-lidar-loaded-every-sample). Its items then carry
``points`` float32 (N, 9) with the columns ``layout.LIDAR_FIELDS``, as stored, and ``collate_bev`` keeps them as a
per-frame list, since every sweep has its own number of returns. :func:`pack_points` turns that list into what a
pillar encoder scatters: the points that fall inside the BEV grid (misses and points out of the grid or out of the
height band dropped), their features, their frame in the batch and their cell. Packing, not padding: a pad to the
longest sweep would carry up to 262,144 rows of nothing per frame.

:func:`lidar_root_problem` says why a root cannot serve LiDAR (the data module's error before training), and
:func:`synthetic_lidar_missing` whether a synthetic set must first be completed with its sweeps
(``data.synthetic.lidar=true`` on a set generated without them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from bev360.data import layout
from bev360.geometry import BEVGrid

#: Per-point features the pillar encoder may read: stored fields by name (``layout.LIDAR_FIELDS``).
POINT_FIELDS = layout.LIDAR_FIELDS
_RANGE = POINT_FIELDS.index("range")


@dataclass(frozen=True)
class PackedPoints:
    """The points of a batch inside the BEV grid, frame after frame.

    Attributes:
        features: (M, F) float32, the requested fields of each point in ``fields`` order.
        xyz: (M, 3) float32 metric coordinates (LiDAR frame: x forward, y left, z up).
        batch: (M,) int64 frame of each point in the batch.
        cell: (M,) int64 flat cell ``row · cols + col`` of each point on the grid.
        batch_size: number of frames (a frame may have no point left).
        grid_cells: rows · cols of the grid the cells index.
    """

    features: Tensor
    xyz: Tensor
    batch: Tensor
    cell: Tensor
    batch_size: int
    grid_cells: int

    @property
    def flat_index(self) -> Tensor:
        """(M,) int64 index into a (batch_size · rows · cols) cell list: ``batch · rows · cols + cell``."""
        return self.batch * self.grid_cells + self.cell


def _field_columns(fields: Sequence[str]) -> list[int]:
    unknown = [f for f in fields if f not in POINT_FIELDS]
    if unknown or not fields:
        raise ValueError(
            f"point fields {list(fields)}: each must be one of {list(POINT_FIELDS)} (the stored LiDAR columns, "
            "bev360.data.layout.LIDAR_FIELDS); set model.lidar_net.point_fields to a non-empty list of them"
        )
    return [POINT_FIELDS.index(f) for f in fields]


def pack_points(
    points: Sequence[Tensor] | Tensor,
    grid: BEVGrid,
    fields: Sequence[str] = ("x", "y", "z", "intensity"),
    z_range: tuple[float, float] = (-5.0, 5.0),
) -> PackedPoints:
    """Pack a batch's sweeps (a list of (N_i, 9) tensors, or one (B, N, 9) tensor) into the points on ``grid``.

    Kept: returns (range > 0; a miss has range 0, docs/reference.md#lidar-files) whose (x, y) lies inside the grid
    and whose z lies in ``z_range`` (metres, LiDAR frame, up-positive). Cell of a point: ``row = ⌊rows/2 − x/res⌋``,
    ``col = ⌊cols/2 − y/res⌋`` (``BEVGrid.metric_to_pixel``), so row 0 is ahead and column 0 on the left.
    """
    sweeps = list(points.unbind(0)) if isinstance(points, Tensor) else list(points)
    if not sweeps:
        raise ValueError("pack_points got no sweep: the batch must hold one (N, 9) points tensor per frame")
    columns = _field_columns(fields)
    z_lo, z_hi = float(z_range[0]), float(z_range[1])
    if not z_lo < z_hi:
        raise ValueError(f"z_range {tuple(z_range)} must be (low, high) with low < high (metres, z up)")
    feats, coords, frames, cells = [], [], [], []
    for b, sweep in enumerate(sweeps):
        if sweep.dim() != 2 or sweep.shape[1] != len(POINT_FIELDS):
            raise ValueError(
                f"frame {b} of the batch holds points of shape {tuple(sweep.shape)}, expected (N, "
                f"{len(POINT_FIELDS)}) with columns {list(POINT_FIELDS)}; load them with data.load_lidar=true"
            )
        sweep = sweep.float()
        x, y, z = sweep[:, 0], sweep[:, 1], sweep[:, 2]
        row = torch.floor(grid.rows / 2 - x / grid.resolution)
        col = torch.floor(grid.cols / 2 - y / grid.resolution)
        keep = (
            (sweep[:, _RANGE] > 0)
            & torch.isfinite(sweep[:, :3]).all(dim=1)
            & (row >= 0)
            & (row < grid.rows)
            & (col >= 0)
            & (col < grid.cols)
            & (z >= z_lo)
            & (z <= z_hi)
        )
        kept = sweep[keep]
        feats.append(kept[:, columns])
        coords.append(kept[:, :3])
        frames.append(torch.full((kept.shape[0],), b, dtype=torch.int64, device=sweep.device))
        cells.append(row[keep].long() * grid.cols + col[keep].long())
    return PackedPoints(
        features=torch.cat(feats),
        xyz=torch.cat(coords),
        batch=torch.cat(frames),
        cell=torch.cat(cells),
        batch_size=len(sweeps),
        grid_cells=grid.rows * grid.cols,
    )


def lidar_root_problem(root: str | Path, version: str, synthetic: Mapping[str, Any] | None) -> str | None:
    """Why ``root`` cannot serve LiDAR points (``data.load_lidar=true``), with the fix; None when it can.

    A synthetic set generated without LiDAR is completed by the data module when ``data.synthetic.lidar`` is
    true (the generator renders only the missing sweeps), so that case is no problem here.
    """
    tree = layout.Layout(Path(root))
    if tree.timestamps_path("ouster_points").is_file():
        return None
    if synthetic is not None and bool(synthetic.get("lidar", False)):
        return None
    if synthetic is not None:
        return (
            f"data.load_lidar=true but the synthetic set {tree.root} has no LiDAR sweeps "
            f"({tree.data_dir('ouster_points')} missing): set data.synthetic.lidar=true to render them into it"
        )
    return (
        f"data.load_lidar=true but {tree.root} has no LiDAR sweeps ({tree.data_dir('ouster_points')} missing): "
        f"download the {version!r} release with its ouster_points, or set data.load_lidar=false"
    )


def synthetic_lidar_missing(root: str | Path, synthetic: Mapping[str, Any] | None) -> bool:
    """True when ``data.synthetic.lidar`` asks for LiDAR sweeps that the synthetic set at ``root`` lacks.

    The data module then runs the generator again, which renders only the missing sweeps into the existing set
    (``synthetic.generate`` resumes per modality) and writes the LiDAR timestamps last, so an interrupted
    completion is resumed too.
    """
    if synthetic is None or not bool(synthetic.get("lidar", False)):
        return False
    return not layout.Layout(Path(root)).timestamps_path("ouster_points").is_file()
