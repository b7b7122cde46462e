"""DualFisheyeCamera: reference pixels, round trips, symmetry, extrinsics, polynomial lenses."""

import math

import pytest
import torch

from bev360.geometry import DualFisheyeCamera

# docs/reference.md#projection-worked-examples: LiDAR point (x fwd, y left, z up) → pixel (p_x, p_y).
# (f, s, d) = (x, −y, −z); height d = 4.125 m below the camera.
WORKED = [
    ((49.75, -0.25, -4.125), (0.5014, 0.0467), (960.4, 334.4)),
    ((-49.75, -0.25, -4.125), (-0.5014, 0.0467), (318.6, 334.4)),
    ((-0.25, 49.75, -4.125), (-0.0596, 0.0730), (601.4, 342.9)),
    ((-0.25, -49.75, -4.125), (-0.9404, 0.0730), (37.6, 342.9)),
]


@pytest.mark.parametrize(("xyz", "grid", "pixel"), WORKED)
def test_reference_worked_examples(xyz, grid, pixel):
    cam = DualFisheyeCamera()
    p = torch.tensor(xyz, dtype=torch.float64)
    uv = cam.project(p)
    assert uv.tolist() == pytest.approx(grid, abs=1e-4)
    assert cam.to_pixels(uv).tolist() == pytest.approx(pixel, abs=0.05)


def test_lens_centres_and_radius():
    cam = DualFisheyeCamera()
    ahead = cam.project_pixels(torch.tensor([10.0, 0.0, 0.0], dtype=torch.float64))
    behind = cam.project_pixels(torch.tensor([-10.0, 0.0, 0.0], dtype=torch.float64))
    assert ahead.tolist() == pytest.approx([959.5, 319.5])
    assert behind.tolist() == pytest.approx([319.5, 319.5])
    # Equidistant: a ray φ from the front axis lands 320·φ/101.5° px from the front-lens centre.
    for deg in (10.0, 45.0, 80.0, 89.0):
        phi = math.radians(deg)
        ray = torch.tensor(
            [math.cos(phi), 0.0, -math.sin(phi)], dtype=torch.float64
        )  # straight below the axis
        px = cam.project_pixels(ray)
        assert px.tolist() == pytest.approx([959.5, 319.5 + 320.0 * deg / 101.5], abs=1e-6)


def test_front_lens_is_right_half_and_up_is_up():
    cam = DualFisheyeCamera()
    pts = torch.tensor([[5.0, 1.0, 2.0], [5.0, -1.0, -2.0], [-5.0, 1.0, 2.0]], dtype=torch.float64)
    uv = cam.project(pts)
    assert uv[0, 0] > 0 and uv[1, 0] > 0 and uv[2, 0] < 0
    assert uv[0, 1] < 0  # above the camera → upper half of the frame
    assert uv[1, 1] > 0
    # Front lens: a point to the left (y > 0) appears left of the lens centre (u < 0).
    assert uv[0, 0] < 0.5
    # Rear lens looks backwards: a point to the left appears right of the rear-lens centre.
    assert uv[2, 0] > -0.5


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_unproject_project_is_direction(dtype):
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(2000, 3, generator=g, dtype=torch.float64) - 0.5) * 120
    pts = pts[pts.norm(dim=-1) > 1.0].to(dtype)
    cam = DualFisheyeCamera()
    rays = cam.unproject(cam.project(pts))
    expected = pts / pts.norm(dim=-1, keepdim=True)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    assert rays.dtype == dtype
    assert torch.allclose(rays, expected, atol=tol)


def test_project_unproject_inside_lenses():
    cam = DualFisheyeCamera()
    g = torch.Generator().manual_seed(1)
    # Lens-local points with r below the 90° radius, both lenses.
    r = torch.rand(1000, generator=g, dtype=torch.float64) * 0.88
    t = torch.rand(1000, generator=g, dtype=torch.float64) * 2 * math.pi
    u, v = r * torch.cos(t), r * torch.sin(t)
    front = torch.stack(((u + 1) / 2, v), -1)
    rear = torch.stack(((u - 1) / 2, v), -1)
    for uv in (front, rear):
        assert torch.allclose(cam.project(cam.unproject(uv)), uv, atol=1e-10)
        assert cam.in_lens(uv).all()


def test_mirror_symmetry():
    """Mirroring a point left↔right mirrors its image position about the lens centre."""
    cam = DualFisheyeCamera()
    g = torch.Generator().manual_seed(2)
    pts = (torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * 80
    pts = pts[pts[:, 0].abs() > 0.1]
    mirrored = pts * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)
    a, b = cam.project(pts), cam.project(mirrored)
    centre = torch.where(pts[:, 0] > 0, 0.5, -0.5).to(torch.float64)
    assert torch.allclose(a[:, 0] - centre, -(b[:, 0] - centre), atol=1e-12)
    assert torch.allclose(a[:, 1], b[:, 1], atol=1e-12)
    # Up/down mirror flips v.
    flipped = cam.project(pts * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.allclose(flipped[:, 1], -a[:, 1], atol=1e-12)


def test_project_is_differentiable_and_batched():
    cam = DualFisheyeCamera()
    pts = torch.randn(4, 5, 6, 3, dtype=torch.float64) * 10
    pts.requires_grad_(True)
    uv = cam.project(pts)
    assert uv.shape == (4, 5, 6, 2)
    uv.sum().backward()
    assert pts.grad is not None and torch.isfinite(pts.grad).all()
    assert torch.autograd.gradcheck(
        lambda p: cam.project(p), (pts[0, 0, :2].detach().clone().requires_grad_(),)
    )


def test_extrinsics_rotate_the_view():
    yaw = math.radians(90)
    rot = [[math.cos(yaw), math.sin(yaw), 0.0], [-math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    cam = DualFisheyeCamera(rotation=rot, translation=[0.0, 0.0, -1.5])
    # With this rotation the camera's forward axis is the LiDAR +y (left) axis.
    left = torch.tensor([0.0, 10.0, 1.5], dtype=torch.float64)
    assert cam.project_pixels(left).tolist() == pytest.approx([959.5, 319.5], abs=1e-6)
    g = torch.Generator().manual_seed(3)
    pts = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * 60
    cam_pts = pts @ torch.tensor(rot, dtype=torch.float64).T + torch.tensor(
        [0.0, 0.0, -1.5], dtype=torch.float64
    )
    rays = cam.unproject(cam.project(pts))
    # Rays are directions in the LiDAR frame from the camera centre.
    expected = cam_pts @ torch.tensor(rot, dtype=torch.float64)
    expected = expected / expected.norm(dim=-1, keepdim=True)
    assert torch.allclose(rays, expected, atol=1e-9)


def test_polynomial_lens_round_trip_and_principal_point():
    # An equisolid-like polynomial (monotone on [0, 101.5°]) scaled to r(101.5°) = 1.
    phi_max = math.radians(101.5)
    raw = [0.0, 1.0, 0.0, -0.06, 0.0]
    scale = 1.0 / sum(a * phi_max**k for k, a in enumerate(raw))
    poly = [a * scale for a in raw]
    cam = DualFisheyeCamera(
        poly_front=poly, poly_rear=poly, center_front=(0.01, -0.02), center_rear=(-0.015, 0.01)
    )
    g = torch.Generator().manual_seed(4)
    pts = (torch.rand(1000, 3, generator=g, dtype=torch.float64) - 0.5) * 50
    pts = pts[pts.norm(dim=-1) > 1.0]
    rays = cam.unproject(cam.project(pts))
    assert torch.allclose(rays, pts / pts.norm(dim=-1, keepdim=True), atol=1e-8)
    ahead = cam.project(torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64))
    assert ahead.tolist() == pytest.approx([(1 + 0.01 + 1) / 2 - 0.5, -0.02])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"poly_front": [0.0, 1.0]}, "5 coefficients"),
        ({"poly_rear": [0.0, -1.0, 0.0, 0.0, 0.0]}, "not increasing"),
        ({"rotation": [[1.0, 0.0], [0.0, 1.0]]}, "rotation"),
        ({"fov_deg": 0}, "fov_deg"),
    ],
)
def test_bad_parameters_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DualFisheyeCamera(**kwargs)


def test_bad_shapes_are_refused():
    cam = DualFisheyeCamera()
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        cam.project(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        cam.unproject(torch.zeros(4, 3))


def test_pixel_conversions_are_inverse():
    cam = DualFisheyeCamera()
    uv = torch.rand(100, 2, dtype=torch.float64) * 2 - 1
    assert torch.allclose(cam.from_pixels(cam.to_pixels(uv)), uv)
    corner = cam.to_pixels(torch.tensor([-1.0, -1.0], dtype=torch.float64))
    assert corner.tolist() == pytest.approx([-0.5, -0.5])
