"""The LiDAR teacher network: points packed into their BEV cells, the pillar encoder's scatter-max, the network."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from bev360.data.layout import LIDAR_FIELDS
from bev360.data.lidar import pack_points
from bev360.geometry import BEVGrid
from bev360.models.lidar import LidarBEVNet, PillarEncoder

#: 4 × 4 cells of 1 m: rows/cols 0..3 cover x (and y) from +2 m down to −2 m.
GRID = BEVGrid(rows=4, cols=4, resolution=1.0)


def _points(*rows: tuple[float, float, float, float]) -> torch.Tensor:
    """(N, 9) stored records from (x, y, z, intensity); range is that of the point (mm), 0 for a miss."""
    out = torch.zeros(len(rows), len(LIDAR_FIELDS))
    for k, (x, y, z, intensity) in enumerate(rows):
        out[k, 0:4] = torch.tensor([x, y, z, intensity])
        out[k, LIDAR_FIELDS.index("range")] = 1000.0 * math.sqrt(x * x + y * y + z * z)
    return out


def test_points_land_in_their_cells_and_misses_and_outsiders_are_dropped() -> None:
    frame0 = _points(
        (1.5, 1.5, 0.0, 10.0),  # ahead-left: row ⌊2 − 1.5⌋ = 0, col 0
        (-1.5, -0.5, 0.0, 10.0),  # behind, right of centre: row 3, col 2
        (0.2, 1.9, 0.0, 10.0),  # row 1, col 0
        (3.0, 0.0, 0.0, 10.0),  # beyond the grid ahead: dropped
        (0.5, 0.5, 9.0, 10.0),  # above the height band: dropped
    )
    miss = torch.zeros(1, len(LIDAR_FIELDS))  # a miss: range 0 at the origin, would land in cell (2, 2)
    frame1 = torch.cat([_points((-0.1, 0.1, 0.0, 10.0)), miss])  # row 2, col 1
    packed = pack_points([frame0, frame1], GRID, z_range=(-5.0, 5.0))
    cells = [(int(b), int(c) // 4, int(c) % 4) for b, c in zip(packed.batch, packed.cell)]
    assert cells == [(0, 0, 0), (0, 3, 2), (0, 1, 0), (1, 2, 1)]
    assert packed.batch_size == 2 and packed.features.shape == (4, 4)
    assert packed.flat_index.tolist() == [0, 14, 4, 16 + 9]


def test_pillar_encoder_keeps_each_cells_channelwise_maximum_and_zero_elsewhere() -> None:
    encoder = PillarEncoder(GRID, out_channels=6)  # 4 fields + 2 in-cell offsets = 6 MLP inputs
    encoder.mlp = nn.Identity()  # the per-point features are then the MLP inputs themselves
    frame0 = _points((1.5, 1.5, 0.0, 10.0), (1.2, 1.7, -1.0, 100.0), (-1.5, -0.5, 0.0, 5.0))
    frame1 = _points((-0.1, 0.1, 2.0, 1.0))
    bev = encoder([frame0, frame1])
    assert bev.shape == (2, 6, 4, 4)
    inputs = encoder.point_inputs(pack_points([frame0, frame1], GRID))
    # cell (0, 0) of frame 0 holds two points: the maximum of each channel over both
    assert torch.equal(bev[0, :, 0, 0], torch.maximum(inputs[0], inputs[1]))
    assert bev[0, 3, 0, 0] == pytest.approx(math.log1p(100.0))  # the intensity channel: log(1 + max)
    assert torch.equal(bev[0, :, 3, 2], inputs[2])
    assert torch.equal(bev[1, :, 2, 1], inputs[3])
    occupied = torch.zeros(2, 4, 4, dtype=torch.bool)
    occupied[0, 0, 0] = occupied[0, 3, 2] = occupied[1, 2, 1] = True
    assert (bev.abs().sum(dim=1)[~occupied] == 0).all()  # every other cell stays empty, also in frame 1
    # the in-cell offsets: (1.5, 1.5) sits at the centre of cell (0, 0)
    assert inputs[0, 4:].tolist() == [0.0, 0.0]


def test_encoder_gradients_reach_the_point_mlp_through_the_scatter() -> None:
    torch.manual_seed(0)
    encoder = PillarEncoder(GRID, out_channels=8)
    bev = encoder([_points((1.5, 1.5, 0.0, 10.0), (-1.5, -0.5, 0.0, 5.0))])
    bev.sum().backward()
    grads = [p.grad for p in encoder.mlp.parameters()]
    assert all(g is not None for g in grads) and any(bool(g.abs().sum() > 0) for g in grads if g is not None)


def test_lidar_net_predicts_the_camera_models_outputs_on_the_output_grid() -> None:
    torch.manual_seed(0)
    lattice = BEVGrid(rows=16, cols=16, resolution=2.0)
    out_grid = BEVGrid(rows=32, cols=32, resolution=1.0)
    net = LidarBEVNet(lattice, out_grid, pillar_channels=8, bev_channels=16)
    sweeps = [_points((10.0, -3.0, 0.0, 10.0), (-20.0, 5.0, -1.0, 50.0)), _points((0.5, 0.5, 0.0, 1.0))]
    out = net(sweeps)
    assert out["seg"].shape == out["center"].shape == (2, 1, 32, 32) and out["offset"].shape == (2, 2, 32, 32)
    assert out["mask"].dtype == torch.bool and bool(out["mask"].all())
    assert out["features"].shape == (2, 16, 16, 16) and net.feature_channels == 16
    assert net.sampler is net.encoder  # how run records name the lifting step


def test_a_frame_without_any_return_gives_an_empty_bev_map() -> None:
    encoder = PillarEncoder(GRID, out_channels=4)
    bev = encoder([torch.zeros(3, len(LIDAR_FIELDS)), _points((1.5, 1.5, 0.0, 10.0))])
    assert bev.shape == (2, 4, 4, 4) and bool((bev[0] == 0).all())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"point_fields": ["x", "colour"]}, "model.lidar_net.point_fields"),
        ({"point_fields": []}, "model.lidar_net.point_fields"),
        ({"z_range": [3.0, -3.0]}, "model.lidar_net.z_range"),
        ({"out_channels": 0}, "model.lidar_net.pillar_channels"),
    ],
)
def test_bad_encoder_settings_name_their_key(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PillarEncoder(GRID, **kwargs)


def test_points_of_the_wrong_shape_are_refused_with_the_fix() -> None:
    with pytest.raises(ValueError, match=r"frame 1 .* data.load_lidar=true"):
        pack_points([_points((0.0, 0.0, 0.0, 1.0)), torch.zeros(4, 3)], GRID)
    with pytest.raises(ValueError, match="no sweep"):
        pack_points([], GRID)


def test_packing_refuses_unknown_fields_and_an_empty_height_band() -> None:
    sweep = [_points((0.0, 0.0, 0.0, 1.0))]
    with pytest.raises(ValueError, match="model.lidar_net.point_fields"):
        pack_points(sweep, GRID, fields=("x", "colour"))
    with pytest.raises(ValueError, match="low < high"):
        pack_points(sweep, GRID, z_range=(1.0, 1.0))
