"""Re-arrangement of the raw dual-fisheye frame into the upright frame the camera model expects.

Fact (docs/reference.md#image-re-arrangement): the raw 640 × 1280 frame holds two 640 × 640 squares; rotating
the left square 90° clockwise and the right square 90° counter-clockwise makes both circles upright, with the
right half the front lens and the left half the rear lens (forget this and the geometry breaks).
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

ImageT = TypeVar("ImageT", np.ndarray, torch.Tensor)


def _spatial_axes(img: np.ndarray | torch.Tensor) -> tuple[int, int]:
    # numpy frames are HWC (or HW); tensors are CHW / BCHW (or HW): rows and columns are the last two axes.
    if isinstance(img, np.ndarray):
        if img.ndim not in (2, 3):
            raise ValueError(f"numpy frames must be (H, W) or (H, W, C), got shape {img.shape}")
        return 0, 1
    if isinstance(img, torch.Tensor):
        if img.ndim < 2:
            raise ValueError(f"tensor frames must be (..., H, W), got shape {tuple(img.shape)}")
        return img.ndim - 2, img.ndim - 1
    raise TypeError(f"expected a numpy array or torch tensor, got {type(img).__name__}")


def _rearrange(img: ImageT, k_left: int, k_right: int) -> ImageT:
    ax_h, ax_w = _spatial_axes(img)
    h, w = img.shape[ax_h], img.shape[ax_w]
    if w != 2 * h:
        raise ValueError(
            f"dual-fisheye frame must be twice as wide as tall (e.g. 640×1280), got H={h}, W={w}"
        )
    if isinstance(img, np.ndarray):
        left = np.rot90(img[:, :h], k_left, axes=(ax_h, ax_w))
        right = np.rot90(img[:, h:], k_right, axes=(ax_h, ax_w))
        return np.ascontiguousarray(np.concatenate((left, right), axis=ax_w))
    left = torch.rot90(img.narrow(ax_w, 0, h), k_left, dims=(ax_h, ax_w))
    right = torch.rot90(img.narrow(ax_w, h, h), k_right, dims=(ax_h, ax_w))
    return torch.cat((left, right), dim=ax_w)


def raw_to_upright(img: ImageT) -> ImageT:
    """Raw frame → upright frame: left square 90° clockwise, right square 90° counter-clockwise."""
    # rot90 with k > 0 turns counter-clockwise (numpy and torch agree), so k = -1 is clockwise.
    return _rearrange(img, -1, 1)


def upright_to_raw(img: ImageT) -> ImageT:
    """Exact inverse of ``raw_to_upright`` (used by the renderer to store frames as the camera does)."""
    return _rearrange(img, 1, -1)
