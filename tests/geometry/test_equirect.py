"""Equirectangular panoramas: the convention, the remap through the camera model, the ±180° seam, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from bev360.geometry import (
    DualFisheyeCamera,
    check_equirect_shape,
    directions_to_equirect,
    equirect_directions,
    equirect_remap,
    equirect_to_upright,
)
from bev360.geometry import equirect as E

OUT = (128, 256)  # upright frame of the disc tests
PANO = (256, 512)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _yaw(deg: float) -> list[list[float]]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def _disc_pano(direction: np.ndarray, radius_deg: float = 4.0, size=PANO) -> np.ndarray:
    """Black uint8 panorama with one white disc of angular radius ``radius_deg`` around ``direction``."""
    cos = equirect_directions(size) @ _unit(direction)
    return np.where(cos >= math.cos(math.radians(radius_deg)), 255, 0).astype(np.uint8)


def _centroid(img: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(img > 127)
    w = img[ys, xs].astype(np.float64)
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


def _bilinear_wrapped(pano: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Independent oracle: bilinear sampling with columns taken modulo W and rows clamped."""
    h, w = pano.shape
    x0 = np.floor(map_x).astype(np.int64)
    y0 = np.floor(map_y).astype(np.int64)
    fx, fy = map_x - x0, map_y - y0
    out = np.zeros(map_x.shape, dtype=np.float64)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            out += wy * wx * pano[np.clip(y0 + dy, 0, h - 1), np.mod(x0 + dx, w)]
    return out


# ------------------------------------------------------------------------------------------ convention
def test_directions_follow_the_stated_convention():
    h, w = 8, 16
    d = equirect_directions((h, w))
    assert d.shape == (h, w, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    # Column 0 starts at λ = −180° (behind); the centre of the image looks forward (+x); right turns to −y.
    mid = h // 2
    between = (d[mid - 1, w // 2 - 1] + d[mid - 1, w // 2] + d[mid, w // 2 - 1] + d[mid, w // 2]) / 4
    np.testing.assert_allclose(_unit(between), [1.0, 0.0, 0.0], atol=1e-12)
    assert d[mid, 0, 0] < -0.9 and d[mid, w - 1, 0] < -0.9  # both ends look behind
    assert d[mid, 3 * w // 4, 1] < -0.9  # three quarters across: right (−y)
    assert d[mid, w // 4, 1] > 0.9  # one quarter across: left (+y)
    assert (d[0, :, 2] > 0.9).all() and (d[-1, :, 2] < -0.9).all()  # row 0 up, last row down
    # Pixel centres at half-integers: the first column is half a pixel from λ = −180°.
    lon0 = math.atan2(-d[mid, 0, 1], d[mid, 0, 0])
    assert lon0 == pytest.approx(-math.pi + math.pi / w)


def test_directions_to_equirect_inverts_the_pixel_rays():
    h, w = 16, 32
    pix = directions_to_equirect(equirect_directions((h, w)), (h, w))
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    np.testing.assert_allclose(pix[..., 0], xs, atol=1e-9)
    np.testing.assert_allclose(pix[..., 1], ys, atol=1e-9)


def test_remap_tables_agree_with_camera_project_pixels():
    """For random LiDAR-frame points: the table at ``camera.project_pixels(p)`` is p's panorama pixel."""
    out, pano = (256, 512), (256, 512)
    camera = DualFisheyeCamera(image_size=out)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3)) * np.array([20.0, 20.0, 3.0])
    uv = camera.project(torch.from_numpy(pts))
    pix = camera.project_pixels(torch.from_numpy(pts)).numpy()
    expect = directions_to_equirect(pts, pano)
    # Away from the lens edge (the tables jump between lenses there) and from the seam (checked apart).
    lon = np.degrees(np.arctan2(-pts[:, 1], pts[:, 0]))
    u = np.where(uv[:, 0].numpy() > 0, 2 * uv[:, 0].numpy() - 1, 2 * uv[:, 0].numpy() + 1)
    keep = (np.hypot(u, uv[:, 1].numpy()) < 0.95) & (np.abs(lon) < 170.0)
    assert keep.sum() > 200
    map_x, map_y, inside = equirect_remap(camera, out, pano)
    got_x = cv2.remap(map_x, pix[keep, None, 0].astype(np.float32), pix[keep, None, 1].astype(np.float32),
                      cv2.INTER_LINEAR)[:, 0]  # fmt: skip
    got_y = cv2.remap(map_y, pix[keep, None, 0].astype(np.float32), pix[keep, None, 1].astype(np.float32),
                      cv2.INTER_LINEAR)[:, 0]  # fmt: skip
    np.testing.assert_allclose(got_x, expect[keep, 0], atol=0.5)
    np.testing.assert_allclose(got_y, expect[keep, 1], atol=0.5)
    assert map_x.dtype == map_y.dtype == np.float32 and inside.dtype == bool
    assert inside.shape == map_x.shape == out


@pytest.mark.parametrize(
    ("direction", "rotation"),
    [
        ((10.0, 0.0, -1.0), None),  # ahead, front lens centre
        ((6.0, -5.0, -1.5), None),  # front right, below the horizon
        ((1.0, 8.0, 0.5), None),  # left, near the lens border
        ((-7.0, 3.0, -2.0), None),  # rear lens
        ((0.3, 0.2, 4.0), None),  # nearly straight up
        ((5.0, 5.0, -1.0), _yaw(30.0)),  # a camera yawed 30° on the LiDAR
    ],
)
def test_bright_disc_lands_where_the_camera_projects_its_direction(direction, rotation):
    camera = DualFisheyeCamera(image_size=OUT, rotation=rotation)
    pano = _disc_pano(np.array(direction))
    up = equirect_to_upright(pano, camera, OUT)
    assert up.shape == OUT and up.dtype == np.uint8
    expect = camera.project_pixels(torch.tensor(direction, dtype=torch.float64)).numpy()
    # The lenses overlap (203° each): a direction near 90° off-axis shows in both; compare in its own lens.
    half = up[:, OUT[1] // 2 :] if expect[0] >= OUT[1] / 2 else up[:, : OUT[1] // 2]
    offset = np.array([OUT[1] // 2 if expect[0] >= OUT[1] / 2 else 0, 0])
    np.testing.assert_allclose(_centroid(half) + offset, expect, atol=1.5)


# ------------------------------------------------------------------------------------------ the seam
def test_disc_straight_behind_is_one_blob_at_the_rear_lens_centre():
    """A disc across λ = ±180° (half of it at each end of the panorama) stays whole after the remap."""
    camera = DualFisheyeCamera(image_size=OUT)
    pano = _disc_pano(np.array([-1.0, 0.0, 0.0]), radius_deg=8.0)
    assert pano[:, 0].any() and pano[:, -1].any()  # it straddles the seam
    up = equirect_to_upright(pano, camera, OUT)
    n_labels, _ = cv2.connectedComponents((up > 127).astype(np.uint8))
    assert n_labels == 2  # background + one blob
    expect = camera.project_pixels(torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(_centroid(up), expect, atol=0.5)
    # Continuous: the brightness profile across the blob has no dip at the rear-lens centre column.
    row = up[int(round(expect[1]))].astype(int)
    blob = row[int(expect[0]) - 3 : int(expect[0]) + 5]
    assert (blob == 255).all(), blob


def test_samples_across_the_seam_wrap_around():
    """Bilinear samples between the last and the first column blend both (not a clamp, not a black border)."""
    pano_size, out = (32, 64), (256, 512)  # coarse panorama: many frame pixels fall in the seam's half pixel
    camera = DualFisheyeCamera(image_size=out)
    lon = (np.arange(pano_size[1]) + 0.5) / pano_size[1] * 2 * math.pi - math.pi
    lat = math.pi / 2 - (np.arange(pano_size[0]) + 0.5) / pano_size[0] * math.pi
    pano = (128 + 100 * np.sin(3 * lon)[None, :] * np.cos(lat)[:, None]).astype(np.float32)
    got = equirect_to_upright(pano, camera, out)
    map_x, map_y, inside = equirect_remap(camera, out, pano_size)
    seam = inside & ((map_x < 0) | (map_x > pano_size[1] - 1))
    assert seam.sum() > 50  # the check below really covers the seam
    ref = _bilinear_wrapped(pano.astype(np.float64), map_x.astype(np.float64), map_y.astype(np.float64))
    np.testing.assert_allclose(got[inside], ref[inside], atol=1e-3)


# ------------------------------------------------------------------------------------------ output
def test_outside_the_lens_circles_is_black_and_inside_keeps_the_panorama():
    camera = DualFisheyeCamera(image_size=(64, 128))
    pano = np.full((100, 200, 3), 200, np.uint8)
    up = equirect_to_upright(pano, camera, (64, 128))
    _, _, inside = equirect_remap(camera, (64, 128), (100, 200))
    assert up.shape == (64, 128, 3)
    assert (up[~inside] == 0).all() and (up[inside] == 200).all()
    assert 0 < inside.mean() < 1


def test_channels_and_dtypes_are_kept():
    camera = DualFisheyeCamera()
    rng = np.random.default_rng(1)
    pano6 = rng.random((32, 64, 6)).astype(np.float32)
    out6 = equirect_to_upright(pano6, camera, (32, 64))
    assert out6.shape == (32, 64, 6) and out6.dtype == np.float32
    for c in range(6):  # more channels than cv2.remap takes at once: remapped in chunks, channel order kept
        # (cv2.remap's 1-channel and 4-channel paths round the sample position differently: 1/32 px)
        one = equirect_to_upright(pano6[..., c], camera, (32, 64))
        np.testing.assert_allclose(out6[..., c], one, atol=0.02)
        assert np.abs(out6[..., (c + 1) % 6] - one).max() > 0.2  # a swapped channel would not pass
    assert equirect_to_upright(pano6[..., :1], camera, (32, 64)).shape == (32, 64, 1)
    assert equirect_to_upright(pano6[..., 0], camera, (32, 64)).shape == (32, 64)
    assert equirect_to_upright((pano6 * 999).astype(np.uint16), camera, (32, 64)).dtype == np.uint16


def test_remap_tables_are_cached_read_only_and_keyed_by_geometry():
    E._REMAP_CACHE.clear()
    a = equirect_remap(DualFisheyeCamera(image_size=(64, 128)), (32, 64), (50, 100))
    b = equirect_remap(DualFisheyeCamera(image_size=(640, 1280)), (32, 64), (50, 100))
    assert all(x is y for x, y in zip(a, b))  # camera.image_size plays no part
    with pytest.raises(ValueError, match="read-only"):
        a[0][0, 0] = 1.0
    rotated = equirect_remap(DualFisheyeCamera(rotation=_yaw(10.0)), (32, 64), (50, 100))
    assert not np.array_equal(rotated[0], a[0])
    assert not np.array_equal(equirect_remap(DualFisheyeCamera(), (32, 64), (60, 120))[0], a[0])
    for k in range(12):
        equirect_remap(DualFisheyeCamera(), (16, 32 + k), (50, 100))
    assert len(E._REMAP_CACHE) == E._CACHE_SIZE


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("shape", "fragment"),
    [
        (
            (100, 150, 3),
            r"\(100, 150, 3\) \(H=100, W=150\) is not a 2:1 equirectangular panorama: expected W = 2H",
        ),
        ((100, 203), r"\(100, 203\).*expected W = 2H \(±1 px\)"),
        ((200, 100, 3), r"\(200, 100, 3\).*not a 2:1"),
        ((1, 2), r"\(1, 2\).*not a 2:1"),
        (
            (10, 20, 3, 1),
            r"\(H, W\) or \(H, W, C\) image in the 2:1 equirectangular layout.*\(10, 20, 3, 1\)",
        ),
        ((20,), r"got array shape \(20,\)"),
        ((10, 20, 0), r"got array shape \(10, 20, 0\)"),
    ],
)
def test_wrong_shapes_are_refused_naming_the_shape_and_the_layout(shape, fragment):
    with pytest.raises(ValueError, match=fragment):
        equirect_to_upright(np.zeros(shape, np.uint8), DualFisheyeCamera(), (32, 64))
    with pytest.raises(ValueError, match=fragment):
        check_equirect_shape(shape)


@pytest.mark.parametrize("width", [199, 200, 201])
def test_one_pixel_off_2_to_1_is_accepted(width):
    assert check_equirect_shape((100, width, 3)) == (100, width)
    assert equirect_to_upright(np.zeros((100, width, 3), np.uint8), DualFisheyeCamera(), (32, 64)).shape == (
        32,
        64,
        3,
    )


def test_unsupported_dtype_and_type_are_refused():
    with pytest.raises(
        ValueError, match="panorama dtype bool cannot be resampled; convert it to one of: uint8"
    ):
        equirect_to_upright(np.zeros((10, 20), bool), DualFisheyeCamera(), (32, 64))
    with pytest.raises(TypeError, match="pano must be a numpy .* got Tensor"):
        equirect_to_upright(torch.zeros(10, 20), DualFisheyeCamera(), (32, 64))  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [(0, 64), (32,), (32, -1)])
def test_bad_sizes_are_refused(bad):
    with pytest.raises(ValueError, match=r"out_size must be \(H, W\) with H, W >= 1"):
        equirect_remap(DualFisheyeCamera(), bad, (50, 100))
    with pytest.raises(ValueError, match=r"size must be \(H, W\) with H, W >= 1"):
        equirect_directions(bad)
