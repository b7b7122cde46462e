"""The LiDAR BEV teacher: OS1-128 points → pillar encoder → the dense model's BEV U-Net and heads.

A teacher for camera students (``bev360.distill``, docs/distillation.md): it predicts the same outputs (seg logits,
centerness, offsets) on the same grid with the same targets and loss as the camera models, so its logits and its
BEV features can be distilled into one. Pure PyTorch: the points are packed per batch
(``bev360.data.lidar.pack_points``), each goes through a shared per-point MLP, and each cell keeps the channel-wise
maximum over its points (``Tensor.scatter_reduce`` with ``amax``), a PointPillars encoder without custom ops.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from bev360.data.lidar import POINT_FIELDS, PackedPoints, pack_points
from bev360.geometry import BEVGrid
from bev360.models.heads import DenseHeads
from bev360.models.net import _upsample_factor, upsample_outputs
from bev360.models.norms import InstanceNorm2d
from bev360.models.samplers.dense import BEVUNet

#: Fields whose values span orders of magnitude (counts, millimetres): the encoder reads log(1 + v).
_LOG_FIELDS = frozenset({"intensity", "reflectivity", "ambient", "range"})


class PillarEncoder(nn.Module):
    """Points → per-point MLP → max over each BEV cell's points: a (B, C, R, C') map, 0 where a cell has no point.

    Each point's input is its ``point_fields`` (x, y scaled by the grid's half-extent, z by the height band,
    intensity-like fields as log(1 + v)) plus its offset from its cell's centre in cells, so a point knows where in
    its pillar it lies. The MLP ends in a ReLU, so every feature is >= 0: an empty cell's 0 is the least value a
    feature can take, and an occupied cell never reads lower than an empty one.

    Args:
        grid: the BEV lattice the points are scattered into.
        out_channels: features per cell.
        point_fields: stored LiDAR columns read per point (``bev360.data.layout.LIDAR_FIELDS`` names).
        z_range: (low, high) metres, z up (LiDAR frame); points outside are dropped.
        hidden_channels: width of the MLP's hidden layer; None → ``out_channels``.
    """

    def __init__(
        self,
        grid: BEVGrid,
        out_channels: int = 64,
        point_fields: Sequence[str] = ("x", "y", "z", "intensity"),
        z_range: Sequence[float] = (-5.0, 5.0),
        hidden_channels: int | None = None,
    ) -> None:
        super().__init__()
        fields = tuple(str(f) for f in point_fields)
        unknown = [f for f in fields if f not in POINT_FIELDS]
        if unknown or not fields:
            raise ValueError(
                f"model.lidar_net.point_fields={list(fields)}: each must be one of {list(POINT_FIELDS)} (the stored "
                "LiDAR columns); give a non-empty list of them, e.g. [x, y, z, intensity]"
            )
        if len(z_range) != 2 or not float(z_range[0]) < float(z_range[1]):
            raise ValueError(
                f"model.lidar_net.z_range={list(z_range)}: must be [low, high] metres (z up) with low < high"
            )
        if int(out_channels) < 1:
            raise ValueError(f"model.lidar_net.pillar_channels must be >= 1, got {out_channels}")
        self.grid = grid
        self.point_fields = fields
        self.z_range = (float(z_range[0]), float(z_range[1]))
        self.out_channels = int(out_channels)
        hidden = self.out_channels if hidden_channels is None else int(hidden_channels)
        in_features = len(fields) + 2  # + the offset (rows, cols) from the cell centre
        self.mlp = nn.Sequential(
            nn.Linear(in_features, hidden, bias=False),
            nn.LayerNorm(hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, self.out_channels),
            nn.ReLU(inplace=True),
        )

    def point_inputs(self, packed: PackedPoints) -> Tensor:
        """(M, len(point_fields) + 2) MLP input of each packed point (scaled fields, offset from its cell centre)."""
        g = self.grid
        hx, hy = g.extent_m
        z_mid = (self.z_range[0] + self.z_range[1]) / 2
        z_half = (self.z_range[1] - self.z_range[0]) / 2
        columns = []
        for k, name in enumerate(self.point_fields):
            v = packed.features[:, k]
            if name == "x":
                v = v / hx
            elif name == "y":
                v = v / hy
            elif name == "z":
                v = (v - z_mid) / z_half
            elif name in _LOG_FIELDS:
                v = torch.log1p(v.clamp_min(0))
            columns.append(v)
        x, y = packed.xyz[:, 0], packed.xyz[:, 1]
        row = g.rows / 2 - x / g.resolution
        col = g.cols / 2 - y / g.resolution
        rows, cols = torch.div(packed.cell, g.cols, rounding_mode="floor"), packed.cell % g.cols
        columns += [row - rows - 0.5, col - cols - 0.5]  # in [-0.5, 0.5): where in its cell the point lies
        return torch.stack(columns, dim=1)

    def forward(self, points: Sequence[Tensor] | Tensor | PackedPoints) -> Tensor:
        """A batch's sweeps (list of (N_i, 9), or packed) → (B, out_channels, R, C') cell features."""
        packed = (
            points
            if isinstance(points, PackedPoints)
            else pack_points(points, self.grid, fields=self.point_fields, z_range=self.z_range)
        )
        g = self.grid
        feats = self.mlp(self.point_inputs(packed))  # (M, C)
        cells = packed.batch_size * g.rows * g.cols
        index = packed.flat_index.unsqueeze(1).expand(-1, self.out_channels)
        # include_self=False: a cell's value is the max over its own points only; a cell with none keeps its 0
        bev = feats.new_zeros(cells, self.out_channels).scatter_reduce(
            0, index, feats, reduce="amax", include_self=False
        )
        return bev.view(packed.batch_size, g.rows, g.cols, self.out_channels).permute(0, 3, 1, 2)


class LidarBEVNet(nn.Module):
    """LiDAR points → dict(seg, center, offset, mask, features) on the BEV grid: the teacher network.

    Pillar encoder → 3×3 conv-InstanceNorm-GELU to ``bev_channels`` → the dense camera model's BEV U-Net
    (``BEVUNet``) → its heads (``DenseHeads``). ``features`` is the U-Net output the heads read, (B, bev_channels,
    R, C') on the lattice ``grid``: the BEV features a student distils. Other outputs are upsampled to
    ``out_grid`` as a camera model's (``upsample_outputs``).

    Args:
        grid: the lattice the points are scattered into (``grid`` coarsened by ``model.lattice_stride``).
        out_grid: the grid of targets and IoUs; None → ``grid``.
        pillar_channels: features per cell out of the pillar encoder.
        bev_channels: width of the BEV U-Net (and of ``features``).
        head_channels: hidden width of each head; None → ``bev_channels``.
        point_fields, z_range: see ``PillarEncoder``.
    """

    def __init__(
        self,
        grid: BEVGrid,
        out_grid: BEVGrid | None = None,
        pillar_channels: int = 64,
        bev_channels: int = 64,
        head_channels: int | None = None,
        point_fields: Sequence[str] = ("x", "y", "z", "intensity"),
        z_range: Sequence[float] = (-5.0, 5.0),
    ) -> None:
        super().__init__()
        self.grid = grid
        self.out_grid = out_grid if out_grid is not None else grid
        self.upsample = _upsample_factor(self.grid, self.out_grid)
        self.bev_channels = int(bev_channels)
        self.encoder = PillarEncoder(grid, pillar_channels, point_fields=point_fields, z_range=z_range)
        self.compressor = nn.Sequential(
            nn.Conv2d(self.encoder.out_channels, self.bev_channels, 3, padding=1, bias=False),
            InstanceNorm2d(self.bev_channels),
            nn.GELU(),
        )
        self.decoder = BEVUNet(self.bev_channels)
        self.heads = DenseHeads(self.bev_channels, head_channels)

    @property
    def sampler(self) -> PillarEncoder:
        """The lifting step, as a camera model's sampler is named in run records (not a second submodule)."""
        return self.encoder

    @property
    def feature_channels(self) -> int:
        """Channels of the ``features`` output (what a student's feature adapter maps to)."""
        return self.bev_channels

    def forward(self, points: Sequence[Tensor] | Tensor | PackedPoints) -> dict[str, Tensor]:
        """A batch's sweeps → dict(seg, center, offset, mask) on ``out_grid`` and ``features`` on ``grid``."""
        x = self.decoder(self.compressor(self.encoder(points)))
        out = self.heads(x)
        out["mask"] = torch.ones_like(out["seg"], dtype=torch.bool)
        if self.upsample != 1:
            out = upsample_outputs(out, self.upsample)
        out["features"] = x
        return out


def build_lidar_net(model_cfg: Mapping[str, Any], grid: BEVGrid) -> LidarBEVNet:
    """The teacher network of a stored ``model`` config node (``model.lidar_net`` partial, ``lattice_*``).

    Only the ``lidar_net`` node is instantiated (the caller has checked its ``_target_`` against the registry).
    """
    from hydra.utils import instantiate

    node = model_cfg.get("lidar_net")
    if not isinstance(node, Mapping):
        raise KeyError("the model config has no `model.lidar_net` node: it is not a LiDAR teacher's config")
    stride = model_cfg.get("lattice_stride")
    lattice = grid.coarsened(1 if stride is None else int(stride), model_cfg.get("lattice_heights"))
    factory = instantiate(dict(node))
    if isinstance(factory, nn.Module) or not callable(factory):
        raise TypeError(
            "model.lidar_net must be a `_partial_: true` LidarBEVNet node (completed with the grids)"
        )
    net = factory(grid=lattice, out_grid=grid)
    if not isinstance(net, LidarBEVNet):
        raise TypeError(f"model.lidar_net builds a {type(net).__name__}, not a LidarBEVNet")
    return net
