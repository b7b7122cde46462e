"""Visualisation: boxes land where the camera projects them, BEV overlays use the documented colours, and the
renderer's pictures have a fixed size and put each BEV cell where their metre axes say."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from matplotlib import colormaps

from bev360 import viz
from bev360.data.images import raw_to_upright
from bev360.geometry.camera import DualFisheyeCamera
from bev360.geometry.grid import BEVGrid
from bev360.predict import PredictionWriter


def test_box_corners_axis_aligned_and_rotated():
    c = viz.box_corners([[10.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0]])[0]
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c[:, 0].min(), 8.0) and np.testing.assert_allclose(c[:, 0].max(), 12.0)
    np.testing.assert_allclose(sorted(set(c[:, 2])), [-1.75, -0.25])
    r = viz.box_corners([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2]])[0]
    np.testing.assert_allclose(np.abs(r[:, 0]).max(), 1.0, atol=1e-9)  # length now along y
    np.testing.assert_allclose(np.abs(r[:, 1]).max(), 2.0, atol=1e-9)


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.any(a != b, axis=-1)


@pytest.mark.parametrize("x, half", [(10.0, "front"), (-10.0, "rear")])
def test_draw_boxes_lands_on_the_projected_box(x: float, half: str):
    img = np.zeros((640, 1280, 3), np.uint8)
    box = np.array([[x, 1.0, -1.2, 4.5, 1.9, 1.6, 0.2]])
    out = viz.draw_boxes_fisheye(img, box, classes=["Bus"])
    drawn = _changed(out, img)
    assert drawn.sum() > 200
    cols = np.nonzero(drawn)[1]
    assert (cols >= 640).all() if half == "front" else (cols < 640).all()
    # The drawing stays around the projected corners.
    pix = DualFisheyeCamera().project_pixels(torch.from_numpy(viz.box_corners(box)[0])).numpy()
    ys, xs = np.nonzero(drawn)
    assert xs.min() >= pix[:, 0].min() - 4 and xs.max() <= pix[:, 0].max() + 4
    assert ys.min() >= pix[:, 1].min() - 4 and ys.max() <= pix[:, 1].max() + 4
    assert (out[drawn] == viz.CLASS_COLOURS["Bus"]).all(axis=1).any()
    assert np.array_equal(img, np.zeros_like(img))  # input untouched


def test_draw_boxes_accepts_tensors_and_empty_lists():
    frame = torch.rand(3, 64, 128)
    out = viz.draw_boxes_fisheye(frame, np.zeros((0, 7)))
    assert out.shape == (64, 128, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, viz.to_rgb8(frame))
    with pytest.raises(ValueError, match="class names"):
        viz.draw_boxes_fisheye(out, np.zeros((2, 7)), classes=["Car"])


def test_bev_overlay_colours():
    pred = np.zeros((200, 200), bool)
    gt = np.zeros((200, 200), bool)
    pred[10, 10] = gt[10, 10] = True
    pred[20, 20] = True
    gt[30, 30] = True
    img = viz.bev_overlay(torch.from_numpy(pred)[None].float(), gt)
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    assert tuple(img[10, 10]) == viz.TP_COLOUR
    assert tuple(img[20, 20]) == viz.FP_COLOUR
    assert tuple(img[30, 30]) == viz.FN_COLOUR
    assert tuple(img[0, 199]) == viz.BEV_BACKGROUND
    with pytest.raises(ValueError, match="differ in shape"):
        viz.bev_overlay(pred, gt[:100])


def test_bev_overlay_ego_mark_can_be_left_out():
    empty = np.zeros((40, 40), bool)
    assert tuple(viz.bev_overlay(empty, empty)[20, 20]) == (255, 255, 255)
    assert tuple(viz.bev_overlay(empty, empty, mark_ego=False)[20, 20]) == viz.BEV_BACKGROUND


# ---------------------------------------------------------------------------------------------- the renderer
#: The tiny grid of the tests: 40 × 40 cells of 2.5 m, the same 100 m square as the reference grid.
GRID = BEVGrid(rows=40, cols=40, resolution=2.5)
#: A 4 × 4-cell block centred 35 m ahead and 20 m to the right (continuous cell (6, 28)), clear of every
#: range square (sides at ±10, ±25, ±50 m), the ego marker and the scale bar.
BLOCK = (slice(4, 8), slice(26, 30))
BLOCK_X, BLOCK_Y = 35.0, -20.0


def _viridis(value: float) -> np.ndarray:
    return np.array(colormaps[viz.PROB_CMAP](value)[:3]) * 255


def _at(pic: viz.Picture, panel: str, x_m: float, y_m: float) -> np.ndarray:
    """The output pixel under the LiDAR point (x_m forward, y_m left) of a BEV panel."""
    row, col = pic.pixel_of(panel, x_m, y_m)
    return pic.image[int(row), int(col)].astype(float)


def _close(rgb: np.ndarray, colour: np.ndarray | tuple[int, int, int], tol: float = 3.0) -> bool:
    return bool(np.abs(rgb - np.asarray(colour, dtype=float)).max() <= tol)


def _block_prob(value: float = 1.0) -> np.ndarray:
    prob = np.zeros(GRID.shape, np.float32)
    prob[BLOCK] = value
    return prob


def test_block_centre_is_where_the_grid_says():
    # The test's own premise, from BEVGrid: rows 4–8 and columns 26–30 centre on 35 m ahead, 20 m right.
    assert GRID.pixel_to_metric(6.0, 28.0) == (BLOCK_X, BLOCK_Y)


@pytest.mark.parametrize(
    "image",
    [np.zeros((64, 128, 3), np.uint8), torch.rand(3, 640, 1280), np.full((300, 500, 3), 0.5, np.float32)],
    ids=["hwc-uint8-64x128", "chw-tensor-640x1280", "hwc-float-300x500"],
)
@pytest.mark.parametrize("grid", [GRID, BEVGrid()], ids=["40x40", "200x200"])
def test_prediction_picture_size_is_fixed(image, grid: BEVGrid):
    pic = viz.prediction_picture(image, np.zeros(grid.shape, np.float32), grid)
    assert pic.dtype == np.uint8 and pic.shape == (416, 1318, 3)  # the size its docstring states
    assert pic.shape[0] % 2 == 0 and pic.shape[1] % 2 == 0  # what an H.264 encoder takes


def test_probability_block_lands_where_the_axes_say():
    pic = viz.render_prediction(np.zeros((64, 128, 3), np.uint8), _block_prob(), GRID, threshold=0.5)
    for dx, dy in [(0, 0), (4, 4), (-4, -4), (4, -4), (-4, 4)]:  # the block's centre and four inner points
        assert _close(_at(pic, "prob", BLOCK_X + dx, BLOCK_Y + dy), _viridis(1.0))
        assert _close(_at(pic, "mask", BLOCK_X + dx, BLOCK_Y + dy), viz.MASK_COLOUR)
    # Elsewhere the map is 0: the colour map's bottom, and the background on the thresholded panel.
    assert _close(_at(pic, "prob", -35.0, 35.0), _viridis(0.0))
    assert _close(_at(pic, "mask", -35.0, 35.0), viz.BEV_BACKGROUND)
    assert _close(_at(pic, "prob", BLOCK_X, -BLOCK_Y), _viridis(0.0))  # its mirror image is empty
    # Forward is up and left is to the left: the block (ahead, right) is above and right of the ego.
    row, col = pic.pixel_of("prob", BLOCK_X, BLOCK_Y)
    row0, col0 = pic.pixel_of("prob", 0.0, 0.0)
    assert row < row0 and col > col0
    assert _close(_at(pic, "prob", 0.0, 0.0), viz.EGO_COLOUR)  # the ego marker
    assert pic.titles["prob"] == "P(vehicle)" and pic.titles["input"] == "input (128×64 px)"
    assert pic.titles["mask"] == "vehicle: P > 0.5 (16 cells)"
    assert pic.legend == ("vehicle (P > 0.5)", "ego vehicle (forward up)", "range squares 100/50/20 m")


def _near(pic: viz.Picture, panel: str, x_m: float, y_m: float, colour: tuple[int, int, int]) -> bool:
    """Whether a pixel within 1 px of the point is ``colour`` (a line of < 1 px snaps to one pixel row)."""
    row, col = (int(v) for v in pic.pixel_of(panel, x_m, y_m))
    window = pic.image[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3).astype(float)
    return bool((np.abs(window - colour).max(axis=1) <= 10).any())


def test_range_squares_follow_the_crops():
    pic = viz.render_prediction(np.zeros((64, 128, 3), np.uint8), np.zeros(GRID.shape), GRID)
    grey = (201, 201, 201)  # the squares' colour, #c9c9c9
    for side in (50.0, 20.0):
        rows, cols = GRID.crop(side)
        top, left = GRID.pixel_to_metric(rows.start, cols.start)  # the square's forward and left edges
        assert top == left == side / 2
        # Along the forward edge (dashed) many pixels are the square's grey; 2 m inside it none are (on
        # the right half: the square's label sits in its top-left corner).
        ys = np.linspace(-0.8 * top, 0.8 * top, 41)
        assert sum(_near(pic, "prob", top, y, grey) for y in ys) >= 15
        assert not any(_near(pic, "prob", top - 2.0, y, grey) for y in ys[ys < 0])
        assert sum(_near(pic, "mask", x, left, grey) for x in ys) >= 15  # the left edge, on the other panel


def test_thresholded_panel_follows_threshold():
    prob = np.zeros(GRID.shape, np.float32)
    prob[BLOCK] = 0.3
    image = np.zeros((64, 128, 3), np.uint8)
    high = viz.render_prediction(image, prob, GRID, threshold=0.5)
    low = viz.render_prediction(image, prob, GRID, threshold=0.2)
    assert _close(_at(high, "mask", BLOCK_X, BLOCK_Y), viz.BEV_BACKGROUND)
    assert _close(_at(low, "mask", BLOCK_X, BLOCK_Y), viz.MASK_COLOUR)
    assert low.titles["mask"] == "vehicle: P > 0.2 (16 cells)" and "P > 0.2" in low.legend[0]
    # The probability panel does not depend on the threshold.
    assert np.array_equal(_at(high, "prob", BLOCK_X, BLOCK_Y), _at(low, "prob", BLOCK_X, BLOCK_Y))


def test_title_is_drawn():
    image, prob = np.zeros((64, 128, 3), np.uint8), np.zeros(GRID.shape)
    plain = viz.prediction_picture(image, prob, GRID)
    titled = viz.prediction_picture(image, prob, GRID, title="frame 7")
    assert plain.shape == titled.shape
    band = slice(0, 30)  # the figure title's band
    assert (plain[band] == 255).all() and not (titled[band] == 255).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"prob": np.zeros((1, 40, 40))}, r"prob must be one \(R, C\) BEV map, got shape \(1, 40, 40\)"),
        ({"prob": np.zeros((30, 40))}, r"prob has shape \(30, 40\) but the grid is 40×40"),
        ({"image": np.zeros((64, 128))}, r"image must be an RGB frame.*got shape \(64, 128\)"),
        ({"image": torch.zeros(4, 64, 128)}, r"image must be an RGB frame.*got shape \(4, 64, 128\)"),
        ({"threshold": 1.5}, r"threshold must be a probability in \[0, 1\], got 1.5"),
        ({"ranges_m": (200,)}, r"ranges_m=\(200,\): range 200 m does not fit the 40×40 grid"),
    ],
    ids=["prob-3d", "prob-vs-grid", "image-2d", "image-4-channels", "threshold", "ranges"],
)
def test_prediction_picture_rejects_bad_input(kwargs, message):
    args = {"image": np.zeros((64, 128, 3), np.uint8), "prob": np.zeros((40, 40)), "grid": GRID, **kwargs}
    with pytest.raises(ValueError, match=message) as err:
        viz.prediction_picture(**args)
    assert str(err.value).startswith("prediction_picture: ")


def test_validation_picture_panels_and_colours():
    target = torch.zeros(GRID.shape)
    logits = torch.full(GRID.shape, -6.0)
    target[BLOCK] = 1  # TP block
    logits[BLOCK] = 6.0
    logits[30:34, 4:8] = 6.0  # FP block: continuous centre (32, 6) → 30 m behind, 35 m left
    target[4:8, 4:8] = 1  # FN block: 35 m ahead, 35 m left
    image = torch.rand(3, 64, 128)
    pic = viz.render_validation(image, target, logits, GRID, title="0000000003 (step 2)")
    assert pic.image.shape == (416, 1638, 3)
    assert viz.validation_picture(torch.rand(3, 320, 640), target, logits, GRID).shape == pic.image.shape
    fp, fn = GRID.pixel_to_metric(32.0, 6.0), GRID.pixel_to_metric(6.0, 6.0)
    assert _close(_at(pic, "overlay", BLOCK_X, BLOCK_Y), viz.TP_COLOUR)
    assert _close(_at(pic, "overlay", *fp), viz.FP_COLOUR)
    assert _close(_at(pic, "overlay", *fn), viz.FN_COLOUR)
    assert _close(_at(pic, "overlay", -35.0, -35.0), viz.BEV_BACKGROUND)
    assert _close(_at(pic, "truth", *fn), viz.MASK_COLOUR)
    assert _close(_at(pic, "truth", *fp), viz.BEV_BACKGROUND)
    assert _close(_at(pic, "prob", *fp), _viridis(1 / (1 + np.exp(-6.0))))
    assert pic.titles["overlay"] == "logit > 0 vs truth: IoU 0.33"  # 16 / (16 + 16 + 16)
    assert pic.titles["truth"] == "ground truth (32 cells)"
    assert pic.legend[:4] == ("true positive", "false positive", "false negative", "ground truth")
    assert "range squares 100/50/20 m" in pic.legend
    with pytest.raises(ValueError, match=r"validation_picture: logits has shape \(20, 40\)"):
        viz.validation_picture(image, target, logits[:20], GRID)
    with pytest.raises(ValueError, match=r"validation_picture: target must be one \(R, C\) BEV map"):
        viz.validation_picture(image, target[None], logits, GRID)


def _item(size: tuple[int, int]) -> dict:
    seg = torch.zeros(1, *GRID.shape)
    seg[0][BLOCK] = 1
    center = torch.zeros(1, *GRID.shape)
    center[0, 6, 28] = 1.0
    return {
        "image": torch.rand(3, *size),
        "bev_seg": seg,
        "center": center,
        "offset": torch.zeros(2, *GRID.shape),
        "boxes": torch.tensor([[BLOCK_X, BLOCK_Y, -1.3, 4.5, 1.8, 1.5, 0.0]]),
        "stem": "0000000042",
    }


def test_show_sample_panels_and_save_png(tmp_path: Path):
    pic = viz.render_sample(_item((64, 128)), grid=GRID)
    assert pic.image.shape == (1010, 1148, 3)
    assert viz.show_sample(_item((640, 1280)), grid=GRID).shape == pic.image.shape
    assert _close(_at(pic, "seg", BLOCK_X + 3, BLOCK_Y + 3), viz.MASK_COLOUR)
    assert _close(_at(pic, "seg", -35.0, 35.0), viz.BEV_BACKGROUND)
    assert _close(_at(pic, "center", BLOCK_X, BLOCK_Y), _viridis(1.0), tol=40)
    assert _close(_at(pic, "offset", BLOCK_X, BLOCK_Y), _viridis(0.0))
    assert pic.titles["frame"] == "upright frame (128×64 px) with 1 3D boxes"
    assert pic.titles["seg"] == "bev_seg (16 vehicle cells)"
    assert pic.legend[:2] == ("vehicle target (bev_seg)", "vehicle box footprint")
    path = viz.save_png(tmp_path / "sub" / "pic.png", pic.image)
    np.testing.assert_array_equal(cv2.imread(str(path))[..., ::-1], pic.image)
    with pytest.raises(ValueError, match="PNG"):
        viz.save_png(tmp_path / "pic.jpg", pic.image)


def test_show_sample_rejects_maps_off_the_grid():
    item = _item((64, 128))
    with pytest.raises(
        ValueError, match=r"show_sample: bev_seg has shape \(40, 40\) but the grid is 200×200"
    ):
        viz.show_sample(item)  # the default grid is the reference 200 × 200
    item["offset"] = torch.zeros(1, *GRID.shape)
    with pytest.raises(
        ValueError, match=r"show_sample: offset has shape \(1, 40, 40\), expected \(2, 40, 40\)"
    ):
        viz.show_sample(item, grid=GRID)


def test_the_input_panel_names_the_size_of_the_frame_as_read():
    grid = BEVGrid(rows=40, cols=40, resolution=2.5)
    small = np.zeros((64, 128, 3), np.uint8)  # e.g. predict's reduced display copy of a 2048 × 1024 frame
    prob = np.zeros((40, 40), np.float32)
    assert viz.render_prediction(small, prob, grid).titles["input"] == "input (128×64 px)"
    named = viz.render_prediction(small, prob, grid, input_size=(2048, 1024))
    assert named.titles["input"] == "input (2048×1024 px)"


# ---------------------------------------------------------------------------------------------- readability
#: The marks drawn over a BEV map (the range squares' labels, the scale bar and its label) and how many pixels
#: around a mark's own extent its outline reaches: text's halo lies between its glyphs, inside its box.
MARKS = {"range 100 m": 0, "range 50 m": 0, "range 20 m": 0, "scale bar": 2, "scale label": 0}


def _dark_and_light(pic: viz.Picture, panel: str, mark: str) -> tuple[bool, bool]:
    """Whether the mark's box (widened by ``MARKS[mark]`` px each side) holds a very dark pixel (every channel
    < 60) and a light one (every channel > 150): over viridis yellow (blue 37) the light pixel is the mark's own,
    over the near-white mask the dark one is its outline's."""
    r0, r1, c0, c1 = pic.marks[panel][mark]
    pad = MARKS[mark]
    box = pic.image[r0 - pad : r1 + pad, c0 - pad : c1 + pad].reshape(-1, 3).astype(int)
    assert r1 > r0 and c1 > c0, f"{panel}/{mark}: empty box {pic.marks[panel][mark]}"
    return bool((box.max(axis=1) < 60).any()), bool((box.min(axis=1) > 150).any())


@pytest.mark.parametrize("grid", [GRID, BEVGrid()], ids=["40x40", "200x200"])
def test_marks_stay_readable_over_a_map_predicted_everywhere(grid: BEVGrid):
    # P = 1 everywhere: the probability panel is viridis yellow, the thresholded one MASK_COLOUR (near white).
    pic = viz.render_prediction(np.zeros((64, 128, 3), np.uint8), np.ones(grid.shape, np.float32), grid)
    for panel in ("prob", "mask"):
        assert set(MARKS) | {"ego"} <= set(pic.marks[panel])
        for mark in MARKS:
            # Light text or bar with a dark halo: both extremes, neither of which the cells below take.
            assert _dark_and_light(pic, panel, mark) == (True, True), (panel, mark)


def test_without_the_halo_the_marks_vanish_over_predicted_cells(monkeypatch):
    # The fault the halo fixes, injected: light marks over the near-white thresholded map hold nothing dark.
    monkeypatch.setattr(viz, "HALO", ())
    pic = viz.render_prediction(np.zeros((64, 128, 3), np.uint8), np.ones(GRID.shape, np.float32), GRID)
    for mark in MARKS:
        assert not _dark_and_light(pic, "mask", mark)[0], mark


def _distance(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float)).max())


def test_the_ego_marker_takes_a_colour_no_prediction_takes():
    cmap = colormaps[viz.PROB_CMAP]
    map_colours = [np.array(cmap(v)[:3]) * 255 for v in np.linspace(0.0, 1.0, 256)]
    map_colours += [viz.MASK_COLOUR, viz.BEV_BACKGROUND, viz.TP_COLOUR, viz.FP_COLOUR, viz.FN_COLOUR]
    assert min(_distance(viz.EGO_COLOUR, c) for c in map_colours) > 100
    pic = viz.render_prediction(np.zeros((64, 128, 3), np.uint8), np.ones(GRID.shape, np.float32), GRID)
    for panel in ("prob", "mask"):
        assert _close(_at(pic, panel, 0.0, 0.0), viz.EGO_COLOUR)  # its fill, over a predicted cell
        r0, r1, c0, c1 = pic.marks[panel]["ego"]
        box = pic.image[r0:r1, c0:c1].reshape(-1, 3).astype(int)
        assert (box.max(axis=1) < 60).any()  # its black outline
    assert pic.legend[1] == "ego vehicle (forward up)"


def _raw_with_corner_marks() -> np.ndarray:
    """A raw 64 × 128 dual-fisheye frame: red at the top left of the left square, green at the top left of the
    right square (the sideways layout the camera records)."""
    raw = np.zeros((64, 128, 3), np.uint8)
    raw[:12, :12] = (255, 0, 0)
    raw[:12, 64:76] = (0, 255, 0)
    return raw


def _centroid(image: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    rows, cols = np.nonzero(np.all(np.abs(image.astype(int) - colour) <= 30, axis=-1))
    assert rows.size, f"no {colour} pixel in the picture"
    return np.array([rows.mean(), cols.mean()])


def test_the_input_panel_shows_a_raw_frame_upright():
    raw, prob = _raw_with_corner_marks(), np.zeros(GRID.shape, np.float32)
    shown = viz.prediction_picture(raw, prob, GRID, input_format="dual_fisheye")
    # The same picture as of the frame raw_to_upright makes (what the dataset and the network see) ...
    np.testing.assert_array_equal(shown, viz.prediction_picture(raw_to_upright(raw), prob, GRID))
    # ... which is not the raw frame as it is: the left square turned clockwise, the right one counter-clockwise.
    sideways = viz.prediction_picture(raw, prob, GRID)
    assert not np.array_equal(shown, sideways)
    red, green = _centroid(shown, (255, 0, 0)), _centroid(shown, (0, 255, 0))
    assert red[0] < green[0] - 100  # red at the top, green at the bottom of the panel
    assert 0 < green[1] - red[1] < 60  # both beside the seam between the lenses
    red_raw, green_raw = _centroid(sideways, (255, 0, 0)), _centroid(sideways, (0, 255, 0))
    assert abs(red_raw[0] - green_raw[0]) < 1 and green_raw[1] - red_raw[1] > 200  # the sideways layout
    assert viz.render_prediction(raw, prob, GRID, input_format="dual_fisheye").titles["input"] == (
        "input (128×64 px)"
    )


def test_upright_frames_and_panoramas_are_shown_as_they_are():
    frame, prob = _raw_with_corner_marks(), np.zeros(GRID.shape, np.float32)
    plain = viz.prediction_picture(frame, prob, GRID)
    np.testing.assert_array_equal(viz.prediction_picture(frame, prob, GRID, input_format="upright"), plain)
    np.testing.assert_array_equal(viz.prediction_picture(frame, prob, GRID, input_format="equirect"), plain)
    with pytest.raises(
        ValueError, match=r"prediction_picture: input_format='fisheye': expected one of upright"
    ):
        viz.prediction_picture(frame, prob, GRID, input_format="fisheye")


def test_predict_draws_its_raw_frames_upright(tmp_path: Path):
    # What python -m bev360.predict does with a frame it read (input_format=dual_fisheye, its default).
    raw, prob = _raw_with_corner_marks(), np.zeros(GRID.shape, np.float32)
    writer = PredictionWriter(tmp_path, GRID, input_format="dual_fisheye")
    expected = viz.prediction_picture(raw_to_upright(raw), prob, GRID, title="frame", input_size=(1280, 640))
    np.testing.assert_array_equal(writer.picture(raw, prob, "frame", (1280, 640)), expected)
    panorama = PredictionWriter(tmp_path, GRID, input_format="equirect").picture(raw, prob, "frame")
    np.testing.assert_array_equal(panorama, viz.prediction_picture(raw, prob, GRID, title="frame"))
