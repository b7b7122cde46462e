"""Dual-fisheye camera model of the Dur360BEV rig (Ricoh Theta S, upright re-arranged frame).

Facts: docs/reference.md#camera-model and #projection. The default camera reproduces the reference exactly:
equidistant r(φ) = 2φ / FOV with FOV = 203°, the camera at the LiDAR origin with the LiDAR axes, front lens =
right half of the upright 640 × 1280 frame, lens chosen by the sign of the forward axis.

Coordinates
-----------
* World / LiDAR frame: x forward, y left, z up (metres).
* Camera frame (f, s, d) = (forward, right, down) = (x, −y, −z) after the optional LiDAR→camera extrinsics.
* Image: normalised ``grid_sample`` coordinates (x_g, y_g) ∈ [−1, 1]², ``align_corners=False``.
  Lens-local (u, v) ∈ [−1, 1]² with r = √(u² + v²) = 1 at the lens-circle edge; front lens x_g = (u + 1) / 2,
  rear lens x_g = (u − 1) / 2, y_g = v.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

#: Field of view of each Ricoh Theta S lens used by the reference (docs/reference.md#camera-model).
REFERENCE_FOV_DEG = 203.0
#: Upright re-arranged frame size (H, W) (docs/reference.md#image-files).
REFERENCE_IMAGE_SIZE = (640, 1280)


def _equidistant(fov_deg: float) -> tuple[float, ...]:
    return (0.0, 2.0 / math.radians(fov_deg), 0.0, 0.0, 0.0)


class DualFisheyeCamera:
    """Two back-to-back fisheye lenses sharing one centre, imaged side by side in one upright frame.

    Args:
        fov_deg: field of view of each lens; only used to build the default equidistant polynomial.
        poly_front, poly_rear: coefficients (a0, …, a4) of r(φ) = Σ a_k φ^k, φ in radians from the lens axis,
            r = 1 at the edge of the lens circle. Must be increasing on [0, max_angle].
        center_front, center_rear: principal-point offsets of each lens in lens-local normalised units (u, v).
        rotation: optional (3, 3) LiDAR→camera rotation, applied as R @ p + t before the axis change.
        translation: optional (3,) LiDAR→camera translation in metres.
        image_size: (H, W) of the upright frame (only used by the pixel helpers).
        max_angle_deg: largest angle from a lens axis that ``unproject`` inverts for (the lens-circle edge).
    """

    def __init__(
        self,
        fov_deg: float = REFERENCE_FOV_DEG,
        poly_front: Sequence[float] | None = None,
        poly_rear: Sequence[float] | None = None,
        center_front: Sequence[float] = (0.0, 0.0),
        center_rear: Sequence[float] = (0.0, 0.0),
        rotation: Sequence[Sequence[float]] | Tensor | None = None,
        translation: Sequence[float] | Tensor | None = None,
        image_size: Sequence[int] = REFERENCE_IMAGE_SIZE,
        max_angle_deg: float | None = None,
    ) -> None:
        if fov_deg <= 0 or fov_deg >= 360:
            raise ValueError(f"fov_deg must lie in (0, 360), got {fov_deg}")
        self.fov_deg = float(fov_deg)
        self.poly_front = tuple(float(a) for a in (poly_front or _equidistant(fov_deg)))
        self.poly_rear = tuple(float(a) for a in (poly_rear or _equidistant(fov_deg)))
        for name, poly in (("poly_front", self.poly_front), ("poly_rear", self.poly_rear)):
            if len(poly) != 5:
                raise ValueError(f"{name} needs 5 coefficients (a0..a4), got {len(poly)}")
        self.center_front = tuple(float(c) for c in center_front)
        self.center_rear = tuple(float(c) for c in center_rear)
        self.max_angle = math.radians(max_angle_deg if max_angle_deg is not None else fov_deg / 2.0)
        self.rotation = None if rotation is None else torch.as_tensor(rotation, dtype=torch.float64)
        self.translation = None if translation is None else torch.as_tensor(translation, dtype=torch.float64)
        if self.rotation is not None and self.rotation.shape != (3, 3):
            raise ValueError(f"rotation must be (3, 3), got {tuple(self.rotation.shape)}")
        if self.translation is not None and self.translation.shape != (3,):
            raise ValueError(f"translation must be (3,), got {tuple(self.translation.shape)}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        for name, poly in (("poly_front", self.poly_front), ("poly_rear", self.poly_rear)):
            phis = torch.linspace(0.0, self.max_angle, 512, dtype=torch.float64)
            r = _polyval(poly, phis)
            if not bool((r[1:] > r[:-1]).all()):
                raise ValueError(
                    f"{name} = {poly} is not increasing on [0, {math.degrees(self.max_angle):.1f}°]"
                )

    # ------------------------------------------------------------------ helpers
    @property
    def is_reference(self) -> bool:
        """True when the camera is exactly the reference equidistant 203° model without extrinsics."""
        return (
            self.poly_front == _equidistant(REFERENCE_FOV_DEG)
            and self.poly_rear == _equidistant(REFERENCE_FOV_DEG)
            and self.center_front == (0.0, 0.0)
            and self.center_rear == (0.0, 0.0)
            and self.rotation is None
            and self.translation is None
        )

    def _to_camera(self, xyz: Tensor) -> Tensor:
        if self.rotation is not None:
            xyz = xyz @ self.rotation.to(xyz).transpose(0, 1)
        if self.translation is not None:
            xyz = xyz + self.translation.to(xyz)
        return xyz

    def _from_camera(self, rays: Tensor) -> Tensor:
        # Directions only: the translation does not change a ray's direction.
        if self.rotation is not None:
            rays = rays @ self.rotation.to(rays)
        return rays

    # ------------------------------------------------------------------ projection
    def project(self, xyz: Tensor) -> Tensor:
        """LiDAR-frame points (..., 3) → normalised upright-frame coordinates (..., 2), grid_sample convention."""
        if xyz.shape[-1] != 3:
            raise ValueError(f"project expects (..., 3) points, got shape {tuple(xyz.shape)}")
        if not xyz.is_floating_point():
            xyz = xyz.float()
        p = self._to_camera(xyz)
        f, s, d = p[..., 0], -p[..., 1], -p[..., 2]
        front = f > 0
        rho = torch.sqrt(s * s + d * d)
        # Angle from the axis of the lens that sees the point, in [0, π/2].
        phi = torch.atan(rho / f.abs().clamp_min(torch.finfo(p.dtype).tiny))
        theta = torch.atan2(d, s)
        r_front = _polyval(self.poly_front, phi)
        r_rear = _polyval(self.poly_rear, phi)
        r = torch.where(front, r_front, r_rear)
        cos_t, sin_t = torch.cos(theta), torch.sin(theta)
        u = torch.where(front, r * cos_t + self.center_front[0], -r * cos_t + self.center_rear[0])
        v = r * sin_t + torch.where(front, self.center_front[1], self.center_rear[1])
        x_g = torch.where(front, (u + 1.0) / 2.0, (u - 1.0) / 2.0)
        return torch.stack((x_g, v), dim=-1)

    def unproject(self, uv: Tensor) -> Tensor:
        """Normalised upright-frame coordinates (..., 2) → unit rays (..., 3) in the LiDAR frame.

        The lens is chosen by the image half (x_g > 0: front). Points outside a lens circle give rays at
        angles beyond ``max_angle_deg``; use :meth:`in_lens` to mask them.
        """
        if uv.shape[-1] != 2:
            raise ValueError(f"unproject expects (..., 2) coordinates, got shape {tuple(uv.shape)}")
        if not uv.is_floating_point():
            uv = uv.float()
        x_g, y_g = uv[..., 0], uv[..., 1]
        front = x_g > 0
        u = torch.where(front, 2.0 * x_g - 1.0 - self.center_front[0], 2.0 * x_g + 1.0 - self.center_rear[0])
        v = y_g - torch.where(front, self.center_front[1], self.center_rear[1])
        u = torch.where(front, u, -u)  # rear lens looks backwards: its u axis is mirrored
        r = torch.sqrt(u * u + v * v)
        theta = torch.atan2(v, u)
        phi = torch.where(front, self._inverse(self.poly_front, r), self._inverse(self.poly_rear, r))
        sin_p, cos_p = torch.sin(phi), torch.cos(phi)
        f = torch.where(front, cos_p, -cos_p)
        s = sin_p * torch.cos(theta)
        d = sin_p * torch.sin(theta)
        rays = torch.stack((f, -s, -d), dim=-1)  # back to x fwd, y left, z up
        return self._from_camera(rays)

    def in_lens(self, uv: Tensor) -> Tensor:
        """Boolean mask (...) of coordinates inside either lens circle (r ≤ 1)."""
        x_g, y_g = uv[..., 0], uv[..., 1]
        front = x_g > 0
        u = torch.where(front, 2.0 * x_g - 1.0 - self.center_front[0], 2.0 * x_g + 1.0 - self.center_rear[0])
        v = y_g - torch.where(front, self.center_front[1], self.center_rear[1])
        return (u * u + v * v) <= 1.0

    def _inverse(self, poly: tuple[float, ...], r: Tensor) -> Tensor:
        """φ with poly(φ) = r: closed form for a linear polynomial, else Newton's method from the linear guess."""
        a0, a1, a2, a3, a4 = poly
        if a2 == a3 == a4 == 0.0:
            return (r - a0) / a1
        r_edge = _polyval(poly, torch.tensor(self.max_angle, dtype=torch.float64)).item()
        phi = (r - a0).clamp_min(0.0) * (self.max_angle / max(r_edge - a0, 1e-12))
        for _ in range(30):
            val = _polyval(poly, phi) - r
            der = a1 + 2 * a2 * phi + 3 * a3 * phi**2 + 4 * a4 * phi**3
            phi = phi - val / der.clamp_min(1e-9)
        return phi

    # ------------------------------------------------------------------ pixels
    def to_pixels(self, uv: Tensor) -> Tensor:
        """Normalised (..., 2) → pixel coordinates (..., 2) as (p_x, p_y), align_corners=False."""
        h, w = self.image_size
        px = ((uv[..., 0] + 1.0) * w - 1.0) / 2.0
        py = ((uv[..., 1] + 1.0) * h - 1.0) / 2.0
        return torch.stack((px, py), dim=-1)

    def from_pixels(self, pix: Tensor) -> Tensor:
        """Pixel coordinates (..., 2) as (p_x, p_y) → normalised (..., 2), align_corners=False."""
        h, w = self.image_size
        x_g = (2.0 * pix[..., 0] + 1.0) / w - 1.0
        y_g = (2.0 * pix[..., 1] + 1.0) / h - 1.0
        return torch.stack((x_g, y_g), dim=-1)

    def project_pixels(self, xyz: Tensor) -> Tensor:
        """LiDAR-frame points (..., 3) → pixel coordinates (..., 2) of the upright frame."""
        return self.to_pixels(self.project(xyz))

    def __repr__(self) -> str:
        if self.is_reference:
            return "DualFisheyeCamera(reference equidistant 203°)"
        return (
            f"DualFisheyeCamera(poly_front={self.poly_front}, poly_rear={self.poly_rear}, "
            f"center_front={self.center_front}, center_rear={self.center_rear}, "
            f"rotation={'set' if self.rotation is not None else None}, "
            f"translation={'set' if self.translation is not None else None})"
        )


def _polyval(poly: Sequence[float], x: Tensor) -> Tensor:
    out = torch.zeros_like(x) + poly[-1]
    for a in reversed(poly[:-1]):
        out = out * x + a
    return out
