import numpy as np
import pytest

from bev360.data.layout import LabelObject
from bev360.data.targets import CENTER_SIGMA_PX, rasterize, rasterize_labels
from bev360.geometry.grid import BEVGrid

CAR = [10.0, -5.0, -0.5, 4.5, 1.8, 1.5]  # docs/reference.md#rasterisation-worked-example


def _extent(mask):
    rows, cols = np.nonzero(mask)
    return rows.min(), rows.max(), cols.min(), cols.max()


def _random_cars(rng, n):
    return np.stack(
        [
            rng.uniform(-40, 40, n),
            rng.uniform(-40, 40, n),
            np.zeros(n),
            rng.uniform(3.8, 5.2, n),
            rng.uniform(1.6, 2.1, n),
            np.full(n, 1.5),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )


def test_output_shapes_dtypes_and_empty():
    for mode in ("legacy", "exact"):
        out = rasterize(np.zeros((0, 7)), mode=mode)
        assert {k: v.shape for k, v in out.items()} == {
            "bev_seg": (1, 200, 200),
            "center": (1, 200, 200),
            "offset": (2, 200, 200),
        }
        assert all(v.dtype == np.float32 and not v.any() for v in out.values())
    assert rasterize([], grid=BEVGrid(rows=40, cols=60))["offset"].shape == (2, 40, 60)


def test_worked_example_yaw_zero():
    out = rasterize([CAR + [0.0]])
    seg = out["bev_seg"][0]
    assert _extent(seg) == (75, 84, 108, 111)
    assert seg.sum() == 40
    assert np.unravel_index(out["center"][0].argmax(), seg.shape) == (80, 110)
    assert out["center"][0, 80, 110] == pytest.approx(1.0)


def test_worked_example_yaw_half_pi_long_axis_horizontal():
    seg = rasterize([CAR + [np.pi / 2]])["bev_seg"][0]
    assert _extent(seg) == (78, 81, 105, 114)
    assert seg.sum() == 40


def test_worked_example_yaw_quarter_pi_diagonal():
    seg = rasterize([CAR + [np.pi / 4]])["bev_seg"][0]
    # Forward-left heading: the long axis runs from top-left to bottom-right.
    assert seg[75, 108] == 1 and seg[84, 111] == 1
    assert seg[75, 111] == 0 and seg[84, 108] == 0


def test_yaw_sign_convention_heading_direction():
    # Heading (−sin yaw, −cos yaw) in (col, row): a long thin box's footprint extends along that direction.
    for yaw in np.linspace(-np.pi, np.pi, 9):
        for mode in ("legacy", "exact"):
            seg = rasterize([[0.0, 0.0, 0.0, 16.0, 1.0, 1.0, yaw]], mode=mode)["bev_seg"][0]
            rows, cols = np.nonzero(seg)
            vec = np.stack((cols - cols.mean(), rows - rows.mean()))
            _, _, vt = np.linalg.svd(vec.T, full_matrices=False)
            axis = vt[0]
            heading = np.array([-np.sin(yaw), -np.cos(yaw)])
            assert abs(axis @ heading) > 0.98, (yaw, mode, axis)


def test_truncation_toward_zero_for_negative_pixels():
    # A box centred beyond the grid edge: int() truncates −3.5 to −3 (floor would give −4), and its 12 px
    # length spans rows −3 − 6 … −3 + 6, so rows 0…3 are filled (floor would stop at row 2).
    x = 51.75  # continuous row = 100 − 103.5 = −3.5
    seg = rasterize([[x, 0.0, 0.0, 6.0, 2.0, 1.0, 0.0]])["bev_seg"][0]
    assert _extent(seg)[:2] == (0, 3)


def test_gaussian_uses_rounded_centre_half_to_even_and_floor():
    # Continuous centre row 80.5 rounds to 80 (half to even), col 110.5 rounds to 110.
    out = rasterize([[9.75, -5.25, 0.0, 4.5, 1.8, 1.5, 0.0]])
    heat = out["center"][0]
    assert np.unravel_index(heat.argmax(), heat.shape) == (80, 110)
    assert heat[80, 110] == 1.0
    assert heat[80, 113] == pytest.approx(np.exp(-9 / (2 * CENTER_SIGMA_PX**2)), rel=1e-6)
    assert heat.min() == 0.0 and heat[heat > 0].min() >= 1e-3
    assert heat[80, 110 + 12] == 0.0  # exp(-144/18) < 0.001


def test_offsets_point_to_rounded_centre_inside_footprint_only():
    out = rasterize([CAR + [0.3]])
    seg, off = out["bev_seg"][0], out["offset"]
    rows, cols = np.nonzero(seg)
    np.testing.assert_array_equal(off[0][rows, cols], 80 - rows)
    np.testing.assert_array_equal(off[1][rows, cols], 110 - cols)
    assert not off[:, seg == 0].any()


def test_overlapping_offsets_sum_in_legacy_not_in_exact():
    a = CAR + [0.0]
    b = [10.5, -5.0, -0.5, 4.5, 1.8, 1.5, 0.0]  # 1 px further forward, overlapping a
    legacy = rasterize([a, b])
    la, lb = rasterize([a]), rasterize([b])
    both = (la["bev_seg"][0] > 0) & (lb["bev_seg"][0] > 0)
    assert both.sum() > 10
    np.testing.assert_array_equal(legacy["offset"], la["offset"] + lb["offset"])
    exact = rasterize([a, b], mode="exact")
    ea, eb = rasterize([a], mode="exact"), rasterize([b], mode="exact")
    overlap = (ea["bev_seg"][0] > 0) & (eb["bev_seg"][0] > 0)
    assert overlap.sum() > 10
    # Each overlapped cell takes exactly one object's offset: the one whose centre is nearer.
    da = np.hypot(ea["offset"][0], ea["offset"][1])
    db = np.hypot(eb["offset"][0], eb["offset"][1])
    pick_a = overlap & (da <= db)
    pick_b = overlap & (da > db)
    assert pick_a.any() and pick_b.any()
    np.testing.assert_array_equal(exact["offset"][:, pick_a], ea["offset"][:, pick_a])
    np.testing.assert_array_equal(exact["offset"][:, pick_b], eb["offset"][:, pick_b])
    assert np.abs(exact["offset"]).max() < np.abs(legacy["offset"]).max()


def test_exact_mode_uses_continuous_centre_and_true_area():
    out = rasterize([CAR + [0.0]], mode="exact")
    seg = out["bev_seg"][0]
    assert _extent(seg) == (
        76,
        84,
        108,
        111,
    )  # cell centres r + 0.5 in (75.5, 84.5], c + 0.5 in [108.2, 111.8]
    heat = out["center"][0]
    # The exact centre (80, 110) is a cell corner: the four cells around it share the peak.
    assert heat[79, 109] == pytest.approx(heat[80, 110]) == pytest.approx(np.exp(-0.5 / (2 * 9.0)), rel=1e-6)
    assert out["offset"][0, 80, 110] == pytest.approx(-0.5) and out["offset"][1, 80, 110] == pytest.approx(
        -0.5
    )


def test_legacy_area_and_centroid_bias_against_exact():
    # docs/reference.md#footprint-bias: legacy ≈ 1.39× the exact area, centroid ≈ 0.5 px toward lower indices.
    rng = np.random.default_rng(0)
    grid = BEVGrid()
    boxes = _random_cars(rng, 150)
    area_l = area_e = 0.0
    shift_l, shift_e = [], []
    for b in boxes:
        seg_l = rasterize([b])["bev_seg"][0]
        seg_e = rasterize([b], mode="exact")["bev_seg"][0]
        area_l += seg_l.sum()
        area_e += seg_e.sum()
        p = np.array(grid.metric_to_pixel(b[0], b[1]))
        shift_l.append(np.array([m.mean() for m in np.nonzero(seg_l)]) + 0.5 - p)
        shift_e.append(np.array([m.mean() for m in np.nonzero(seg_e)]) + 0.5 - p)
    true_area = np.sum(boxes[:, 3] * boxes[:, 4]) / grid.resolution**2
    assert 1.33 < area_l / area_e < 1.45
    assert area_e / true_area == pytest.approx(1.0, abs=0.03)
    np.testing.assert_allclose(np.mean(shift_l, axis=0), [-0.5, -0.5], atol=0.1)
    np.testing.assert_allclose(np.mean(shift_e, axis=0), [0.0, 0.0], atol=0.1)


def test_class_channels():
    boxes = [CAR + [0.0], [-10.0, 5.0, 0.0, 0.6, 0.6, 1.7, 0.0]]
    out = rasterize(boxes, classes=[0, 1])
    assert out["bev_seg"].shape == (2, 200, 200)
    assert out["bev_seg"][0, 80, 110] == 1 and out["bev_seg"][0, 120, 90] == 0
    assert out["bev_seg"][1, 120, 90] == 1 and out["bev_seg"][1, 80, 110] == 0
    assert out["center"][0, 120, 90] == 0  # centre only from channel 0
    assert rasterize(boxes, classes=[0, 0], num_channels=3)["bev_seg"][1:].sum() == 0
    with pytest.raises(ValueError, match=r"classes must give one channel per box \(2\), got shape \(1,\)"):
        rasterize(boxes, classes=[0])


def test_rasterize_labels_groups_and_ignores_other_classes():
    objs = [
        LabelObject("Car", CAR + [0.0]),
        LabelObject("Bus", [-20.0, 0.0, 0.0, 12.0, 2.5, 3.0, 0.0]),
        LabelObject("Truck", [0.0, 20.0, 0.0, 8.0, 2.5, 3.0, 0.0]),
        LabelObject("Pedestrian", [-10.0, 5.0, 0.0, 0.6, 0.6, 1.7, 0.0]),
        LabelObject("Cyclist", [-10.0, -10.0, 0.0, 1.8, 0.6, 1.7, 0.0]),
    ]
    vehicles = [o.box for o in objs[:3]]
    out = rasterize_labels(objs)
    ref = rasterize(vehicles)
    for key in ("bev_seg", "center", "offset"):
        np.testing.assert_array_equal(out[key], ref[key])
    two = rasterize_labels(objs, mode="exact", classes=("vehicle", "pedestrian"))
    assert two["bev_seg"].shape == (2, 200, 200)
    np.testing.assert_array_equal(two["bev_seg"][1], rasterize([objs[3].box], mode="exact")["bev_seg"][0])
    np.testing.assert_array_equal(two["center"], rasterize(vehicles, mode="exact")["center"])
    assert two["bev_seg"][:, 120, 120].sum() == 0  # cyclist ignored
    empty = rasterize_labels([objs[4]])
    assert not any(v.any() for v in empty.values())
    with pytest.raises(ValueError, match="classes must be a non-empty list of distinct groups"):
        rasterize_labels(objs, classes=("vehicle", "vehicle"))


def test_bad_input_rejected():
    with pytest.raises(ValueError, match="N, 7"):
        rasterize(np.zeros((2, 9)))
    with pytest.raises(ValueError, match="NaN"):
        rasterize([[np.nan] * 7])
    with pytest.raises(ValueError, match="mode"):
        rasterize([CAR + [0.0]], mode="fancy")
