"""The synthetic equirect camera: panoramas of the same scenes, which remap to the dual-fisheye frames."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from bev360.data import layout
from bev360.data import synthetic as S
from bev360.data.synthetic import render
from bev360.geometry import DualFisheyeCamera, equirect_remap, equirect_to_upright

FRAME = (64, 128)
PANO = (256, 512)


def _clean(scene: S.Scene) -> S.Scene:
    """The scene without the lens-only effect (vignetting) and without sensor noise."""
    return dataclasses.replace(scene, vignetting=0.0, noise_sigma=0.0)


def _mad(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64))[mask].mean())


def test_panorama_shape_dtype_and_determinism():
    scene = S.frame_scene(0, 1)
    rgb, inst = S.render_equirect(scene, PANO)
    assert rgb.shape == (*PANO, 3) and rgb.dtype == np.uint8
    assert inst.shape == PANO and inst.dtype == np.int32
    assert set(np.unique(inst)) <= set(range(len(scene.objects) + 1))
    again, _ = S.render_equirect(scene, PANO)
    np.testing.assert_array_equal(rgb, again)
    np.testing.assert_array_equal(S.equirect_frame(0, 1, PANO), rgb)
    assert rgb.min(axis=2).max() > 0 and (rgb.max(axis=2) > 0).all()  # no black lens mask, no empty rows
    # Sky above, ground below: the top rows are bluer than the bottom rows' asphalt and verge.
    assert rgb[:8, :, 2].mean() > rgb[-8:, :, 2].mean()


@pytest.mark.parametrize("index", [0, 1, 2])
def test_remapped_panorama_matches_the_dual_fisheye_frame(index: int):
    camera = DualFisheyeCamera(image_size=FRAME)
    scene = _clean(S.frame_scene(0, index))
    pano, pano_inst = S.render_equirect(scene, PANO)
    up = equirect_to_upright(pano, camera, FRAME)
    frame, frame_inst = S.render_frame(scene, camera, FRAME)
    other, _ = S.render_frame(_clean(S.frame_scene(0, index + 3)), camera, FRAME)
    map_x, map_y, inside = equirect_remap(camera, FRAME, PANO)
    same, different = _mad(up, frame, inside), _mad(up, other, inside)
    assert same < 8.0, same
    assert same < different / 3, (same, different)
    # Instance ids sampled at the remap positions (nearest panorama pixel) agree with the frame's.
    cols = np.mod(np.rint(map_x), PANO[1]).astype(np.int64)
    rows = np.clip(np.rint(map_y), 0, PANO[0] - 1).astype(np.int64)
    agree = pano_inst[rows, cols] == frame_inst
    assert agree[inside].mean() > 0.97
    vehicles = inside & (frame_inst > 0)
    assert vehicles.sum() > 50 and agree[vehicles].mean() > 0.85


def test_remapped_panorama_of_the_real_scene_is_close_despite_vignetting_and_noise():
    """The frame's vignetting and noise are the only differences left on the scenes a set is made of."""
    camera = DualFisheyeCamera(image_size=FRAME)
    frame, _ = S.render_frame(S.frame_scene(3, 0), camera, FRAME)
    up = equirect_to_upright(S.equirect_frame(3, 0, PANO), camera, FRAME)
    other = equirect_to_upright(S.equirect_frame(3, 1, PANO), camera, FRAME)
    _, _, inside = equirect_remap(camera, FRAME, PANO)
    assert _mad(up, frame, inside) < _mad(other, frame, inside) / 2


def test_lens_vignetting_darkens_the_panorama_as_the_frame_lens_does():
    """``lens_vignetting``: each direction loses ``vignetting · r^2.5`` of its light, r the lens radius of the frame
    pixel that sees it, so the remapped panorama matches the vignetted frame; without it, the frame's dark lens
    rims are missing from the panorama."""
    camera = DualFisheyeCamera(image_size=FRAME)
    scene = dataclasses.replace(S.frame_scene(0, 1), vignetting=0.35, noise_sigma=0.0)
    flat, _ = S.render_equirect(scene, PANO)
    dark, _ = S.render_equirect(scene, PANO, lens_vignetting=True)
    np.testing.assert_array_equal(S.render_equirect(_clean(scene), PANO, lens_vignetting=True)[0], flat)
    # Straight ahead (r = 0) nothing changes; sideways (90° off both lens axes, r near 1) up to 35 % goes.
    h, w = PANO
    ratio = dark.astype(np.float64).sum(axis=2) / np.maximum(flat.astype(np.float64).sum(axis=2), 1.0)
    ahead = ratio[h // 2 - 4 : h // 2 + 4, w // 2 - 4 : w // 2 + 4]
    assert abs(ahead.mean() - 1.0) < 0.02, ahead.mean()
    side = ratio[h // 2 - 4 : h // 2 + 4, w // 4 - 4 : w // 4 + 4]  # 90° left of forward, on the lens rims
    x_g, y_g = camera.project(torch.tensor([0.0, 1.0, 0.0])).tolist()
    r = math.hypot(2 * x_g - 1 if x_g > 0 else 2 * x_g + 1, y_g)
    assert 0.8 < r < 1.0 and abs(side.mean() - (1 - 0.35 * r**2.5)) < 0.02, (side.mean(), r)
    frame, _ = S.render_frame(scene, camera, FRAME)
    _, _, inside = equirect_remap(camera, FRAME, PANO)
    with_vig = _mad(equirect_to_upright(dark, camera, FRAME), frame, inside)
    without = _mad(equirect_to_upright(flat, camera, FRAME), frame, inside)
    assert with_vig < 0.6 * without, (with_vig, without)


def test_equirect_frame_shows_the_frame_a_generated_set_stores(tiny_dataset: Path):
    """``equirect_frame(seed, i)`` is frame i of the set ``generate(seed=seed)`` wrote (tiny set: seed 0)."""
    camera = DualFisheyeCamera(image_size=FRAME)
    _, _, inside = equirect_remap(camera, FRAME, PANO)
    stored = [S.read_back_upright(tiny_dataset, i) for i in range(3)]
    for i in range(3):
        up = equirect_to_upright(S.equirect_frame(0, i, PANO), camera, FRAME)
        dists = [_mad(up, s, inside) for s in stored]
        assert int(np.argmin(dists)) == i, dists


def test_panoramas_do_not_evict_the_camera_rays():
    camera = DualFisheyeCamera()
    scene = S.frame_scene(0, 0)
    S.render_frame(scene, camera, FRAME)
    bundle = render._camera_bundle(camera, FRAME)[0]
    S.render_equirect(scene, (32, 64))
    S.render_equirect(scene, (48, 96))
    assert render._camera_bundle(camera, FRAME)[0] is bundle


def test_blur_wraps_around_the_seam(monkeypatch: pytest.MonkeyPatch):
    """The first and last columns are neighbours on the sphere, so the blur mixes them like any two columns.

    The shading is replaced by white on the left half of the sphere (y > 0) and black on the right: the steps at
    λ = 0 (centre) and at λ = ±180° (the seam) are mirror images and must blur alike.
    """
    monkeypatch.setattr(render, "shade", lambda scene, bundle, hits: np.repeat((bundle.dirs[:, 1:2] > 0), 3, 1)
                        .astype(np.float32))  # fmt: skip
    scene = dataclasses.replace(S.frame_scene(0, 4), noise_sigma=0.0, blur_sigma=1.5, exposure=1.0,
                                white_balance=(1.0, 1.0, 1.0))  # fmt: skip
    rgb, _ = S.render_equirect(scene, PANO)
    w = PANO[1]
    np.testing.assert_array_equal(rgb[:, 0], rgb[:, w // 2 - 1])  # white side of each step
    np.testing.assert_array_equal(rgb[:, -1], rgb[:, w // 2])  # black side of each step
    assert 100 < rgb[:, 0].mean() < 230 and 20 < rgb[:, -1].mean() < 150  # both blurred across the step


@pytest.mark.parametrize("size", [(256, 256), (8, 16), (100, 201)])
def test_bad_panorama_sizes_are_refused(size):
    with pytest.raises(
        ValueError, match=r"image_size must be \(H, 2H\) with H >= 16, like \(512, 1024\); got"
    ):
        S.render_equirect(S.frame_scene(0, 0), size)


@pytest.mark.parametrize(("seed", "index"), [(-1, 0), (0, -3)])
def test_negative_seed_or_index_is_refused(seed, index):
    with pytest.raises(ValueError, match=f"seed and index must be >= 0.*seed={seed}, index={index}"):
        S.equirect_frame(seed, index, (32, 64))


def test_the_equirect_command_writes_resumes_and_checks_the_seed(
    tiny_dataset: Path, tmp_path: Path, capsys
) -> None:
    from bev360.data.__main__ import main

    out = tmp_path / "pano"
    assert (
        main(["equirect", str(tiny_dataset), "--height", "32", "--out", str(out), "--frames", "3", "--quiet"])
        == 0
    )
    files = sorted(out.glob("*.png"))
    assert [f.name for f in files] == ["0000000000.png", "0000000001.png", "0000000002.png"]
    pano = layout.read_image(files[1])
    assert pano.shape == (32, 64, 3)
    np.testing.assert_array_equal(pano, S.equirect_frame(0, 1, (32, 64)))
    # resume: only the missing panorama is rendered again
    files[0].unlink()
    before = files[2].stat().st_mtime_ns
    assert (
        main(["equirect", str(tiny_dataset), "--height", "32", "--out", str(out), "--frames", "3", "--quiet"])
        == 0
    )
    assert files[0].is_file() and files[2].stat().st_mtime_ns == before
    # a set of another seed is refused, naming the label file and the fix
    assert main(["equirect", str(tiny_dataset), "--seed", "7", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert not (tmp_path / "x").exists()
    err = capsys.readouterr().err
    assert "0000000000.txt is not the label file seed 7 gives" in err and "another seed" in err
