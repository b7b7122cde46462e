"""Visualisation: boxes land where the camera projects them, BEV overlays use the documented colours."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bev360 import viz
from bev360.geometry.camera import DualFisheyeCamera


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


def test_bev_panel_layout_and_content():
    seg = np.zeros((1, 200, 200), np.float32)
    seg[0, 40:50, 60:64] = 1
    center = np.zeros((1, 200, 200), np.float32)
    center[0, 45, 62] = 1.0
    offset = np.zeros((2, 200, 200), np.float32)
    panel = viz.bev_panel(seg, center, offset, scale=2)
    assert panel.shape == (26 + 400, 3 * 400 + 2 * 8, 3)
    tile = panel[26:, :400]
    assert (tile[2 * 40 : 2 * 50, 2 * 60 : 2 * 64] == 235).all()  # the footprint, enlarged 2×
    assert (tile[2 * 10 : 2 * 20, 2 * 10 : 2 * 20] == viz.BEV_BACKGROUND).all()
    heat = panel[26:, 408:808]
    assert heat[2 * 45, 2 * 62].sum() > heat[0, 0].sum()
    with pytest.raises(ValueError, match="shapes disagree"):
        viz.bev_panel(seg, center[:, :100], offset)


def test_show_sample_and_save_png(tmp_path: Path):
    item = {
        "image": torch.rand(3, 640, 1280),
        "bev_seg": torch.zeros(1, 200, 200),
        "center": torch.zeros(1, 200, 200),
        "offset": torch.zeros(2, 200, 200),
        "boxes": torch.tensor([[8.0, -3.0, -1.3, 4.5, 1.8, 1.5, 0.0]]),
        "stem": "0000000042",
    }
    pic = viz.show_sample(item)
    assert pic.shape == (640 + 6 + 26 + 400, 1280, 3)
    path = viz.save_png(tmp_path / "sub" / "pic.png", pic)
    np.testing.assert_array_equal(cv2.imread(str(path))[..., ::-1], pic)
    with pytest.raises(ValueError, match="PNG"):
        viz.save_png(tmp_path / "pic.jpg", pic)
