"""Necks fusing the stride-8 and stride-16 backbone maps into one 128-channel stride-8 map.

Facts: docs/reference.md#dense-image-encoder-and-neck (upsample-concat, dense) and #agp-neck (AGP,
coarse/fine).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev360.models.norms import InstanceNorm2d


def _conv_in_relu(in_channels: int, out_channels: int) -> list[nn.Module]:
    return [
        nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
        InstanceNorm2d(out_channels),
        nn.ReLU(inplace=True),
    ]


def _fuse(feats: Sequence[Tensor], in_channels: tuple[int, int]) -> Tensor:
    """Concatenate [f8, bilinear-upsampled f16] after checking the pair matches the declared widths."""
    if len(feats) != 2:
        raise ValueError(f"neck expects [stride-8, stride-16] maps, got {len(feats)} tensors")
    f8, f16 = feats
    got = (f8.shape[1], f16.shape[1])
    if got != tuple(in_channels):
        raise ValueError(f"neck built for in_channels={tuple(in_channels)} received maps with channels {got}")
    up = F.interpolate(f16, size=f8.shape[-2:], mode="bilinear", align_corners=False)
    return torch.cat((f8, up), dim=1)


class UpsampleConcatNeck(nn.Module):
    """Dense-model neck: concat [f8, up(f16)] → two 3×3 conv-IN-ReLU at ``mid_channels`` → 1×1 to 128."""

    def __init__(self, in_channels: Sequence[int], mid_channels: int = 512, out_channels: int = 128) -> None:
        super().__init__()
        self.in_channels = (int(in_channels[0]), int(in_channels[1]))
        self.out_channels = out_channels
        self.convs = nn.Sequential(
            *_conv_in_relu(sum(self.in_channels), mid_channels),
            *_conv_in_relu(mid_channels, mid_channels),
        )
        self.depth_layer = nn.Conv2d(mid_channels, out_channels, 1, bias=True)

    def forward(self, feats: Sequence[Tensor]) -> Tensor:
        """[f8 (B, C8, h, w), f16 (B, C16, h/2, w/2)] → (B, out_channels, h, w)."""
        return self.depth_layer(self.convs(_fuse(feats, self.in_channels)))


class AGPNeck(nn.Module):
    """Coarse/fine neck: concat [f8, up(f16)] → two 3×3 conv-IN-ReLU at ``mid_channels`` → 1×1 to ``out_channels``
    with bias (the reference: 128 → 128 → 128).

    ``mid_channels`` and ``out_channels`` mean what they mean for ``UpsampleConcatNeck``, so an experiment that sets
    the neck's widths works with either neck; None for ``mid_channels`` → ``out_channels`` (the reference).
    """

    def __init__(
        self, in_channels: Sequence[int], mid_channels: int | None = None, out_channels: int = 128
    ) -> None:
        super().__init__()
        mid = out_channels if mid_channels is None else int(mid_channels)
        self.in_channels = (int(in_channels[0]), int(in_channels[1]))
        self.out_channels = out_channels
        self.convs = nn.Sequential(
            *_conv_in_relu(sum(self.in_channels), mid),
            *_conv_in_relu(mid, mid),
        )
        self.tail = nn.Conv2d(mid, out_channels, 1, bias=True)

    def forward(self, feats: Sequence[Tensor]) -> Tensor:
        """[f8 (B, C8, h, w), f16 (B, C16, h/2, w/2)] → (B, out_channels, h, w)."""
        return self.tail(self.convs(_fuse(feats, self.in_channels)))
