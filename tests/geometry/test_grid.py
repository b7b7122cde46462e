"""BEVGrid: reference orientation, conversions, lattice and centred crops."""

import numpy as np
import pytest
import torch

from bev360.geometry import REFERENCE_HEIGHTS, BEVGrid


def test_defaults_match_reference():
    g = BEVGrid()
    assert g.shape == (200, 200)
    assert g.resolution == 0.5
    assert g.heights == REFERENCE_HEIGHTS
    assert g.heights[0] == -3.375 and g.heights[-1] == 5.375
    assert g.extent_m == (50.0, 50.0)


def test_orientation_row0_ahead_col0_left():
    g = BEVGrid()
    assert g.cell_center(0, 0) == (49.75, 49.75)
    assert g.cell_center(199, 199) == (-49.75, -49.75)
    centres = g.cell_centers()
    assert centres.shape == (200, 200, 2)
    assert centres[0, 5, 0] > centres[1, 5, 0]  # rows go backwards
    assert centres[5, 0, 1] > centres[5, 1, 1]  # columns go right


def test_metric_pixel_round_trip_and_reference_formula():
    g = BEVGrid()
    x = np.array([10.0, -5.0, 49.75, 0.0])
    y = np.array([-5.0, 3.0, 49.75, 0.0])
    row, col = g.metric_to_pixel(x, y)
    assert np.allclose(row, 100 - 2 * x) and np.allclose(col, 100 - 2 * y)
    xb, yb = g.pixel_to_metric(row, col)
    assert np.allclose(xb, x) and np.allclose(yb, y)
    r, c = g.cell_of(np.array([49.9, 0.01, -0.01]), np.array([49.9, 0.01, -0.01]))
    assert r.tolist() == [0, 99, 100] and c.tolist() == [0, 99, 100]


def test_lattice_heights_are_down_positive():
    g = BEVGrid()
    lat = g.lattice(torch.float64)
    assert lat.shape == (200, 200, 8, 3)
    assert lat[0, 0, 0].tolist() == [49.75, 49.75, 3.375]  # 3.375 m ABOVE the camera → z = +3.375
    assert lat[199, 199, 7].tolist() == [-49.75, -49.75, -5.375]
    norm = g.normalized_coords(torch.float64)
    assert norm.abs().max() <= 1.0 + 1e-12
    assert norm[..., 2].min() == pytest.approx(-1.0) and norm[..., 2].max() == pytest.approx(1.0)


@pytest.mark.parametrize(("range_m", "expected"), [(100, (0, 200)), (50, (50, 150)), (20, (80, 120))])
def test_reference_crops(range_m, expected):
    rows, cols = BEVGrid().crop(range_m)
    assert (rows.start, rows.stop) == expected and (cols.start, cols.stop) == expected


def test_small_grid_crops_and_errors():
    g = BEVGrid(rows=40, cols=40, resolution=2.5)
    assert g.crop(100) == (slice(0, 40), slice(0, 40))
    assert g.crop(50) == (slice(10, 30), slice(10, 30))
    assert g.crop(20) == (slice(16, 24), slice(16, 24))
    with pytest.raises(ValueError, match="does not fit"):
        g.crop(120)
    with pytest.raises(ValueError, match="whole number"):
        g.crop(21)
    with pytest.raises(ValueError, match="resolution"):
        BEVGrid(resolution=0)


def test_coarsened_grid_covers_the_same_square():
    g = BEVGrid()
    lat = g.coarsened(2, heights=(-0.875, 0.375))
    assert (lat.rows, lat.cols, lat.resolution, lat.heights) == (100, 100, 1.0, (-0.875, 0.375))
    assert lat.extent_m == g.extent_m
    # a coarse cell's centre is the mean of the 2 × 2 fine cells it covers
    fine = g.cell_centers(torch.float64).reshape(100, 2, 100, 2, 2).mean(dim=(1, 3))
    assert torch.allclose(lat.cell_centers(torch.float64), fine)
    assert g.coarsened(1) == g and g.coarsened(4).heights == g.heights


@pytest.mark.parametrize(("stride", "message"), [(3, "does not divide"), (0, ">= 1"), (1.5, "whole number")])
def test_coarsened_refuses_a_stride_that_does_not_tile_the_grid(stride, message):
    with pytest.raises(ValueError, match=message):
        BEVGrid().coarsened(stride)
