"""BEV prediction heads: segmentation logits, centerness and offsets
(docs/reference.md#bev-u-net-and-dense-heads, #sparse-heads).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev360.models.norms import InstanceNorm2d

#: Output channels of each head, in the order the losses consume them.
HEAD_CHANNELS = {"seg": 1, "center": 1, "offset": 2}


class DenseHeads(nn.Module):
    """Dense heads (3×3 conv, InstanceNorm2d, ReLU, 1×1 conv): seg logits, sigmoid centerness, offsets.

    The reference's ``feat`` head is left out: it feeds no loss and never receives a gradient
    (docs/reference.md#quirk-dead-feat-head). ``mid_channels`` defaults to ``in_channels``, as in the
    reference (128 → 128).
    """

    def __init__(self, in_channels: int = 128, mid_channels: int | None = None) -> None:
        super().__init__()
        self.in_channels = in_channels
        mid_channels = in_channels if mid_channels is None else int(mid_channels)
        self.mid_channels = mid_channels
        self.heads = nn.ModuleDict(
            {
                name: nn.Sequential(
                    nn.Conv2d(in_channels, mid_channels, 3, padding=1, bias=False),
                    InstanceNorm2d(mid_channels),
                    nn.ReLU(inplace=True),
                    nn.Conv2d(mid_channels, out, 1, bias=True),
                )
                for name, out in HEAD_CHANNELS.items()
            }
        )

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """(B, C, R, C') BEV features → dict(seg logits, center in [0, 1], offset in pixels)."""
        out = {name: head(x) for name, head in self.heads.items()}
        out["center"] = torch.sigmoid(out["center"])
        return out


class _SparseHead(nn.Module):
    """One masked-dense head: SubM 3×3 (no bias) → per-site LayerNorm → ReLU → SubM 1×1 (bias)."""

    def __init__(self, in_channels: int, mid_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, mid_channels, 3, padding=1, bias=False)
        self.proj = nn.Conv2d(mid_channels, out_channels, 1, bias=True)
        self.eps = 1e-5

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        m = mask.to(x.dtype)
        # A submanifold conv reads zeros at inactive sites and writes only active ones.
        y = self.conv(x * m) * m
        # The reference's InstanceNorm1d on an (N_sites, C) list normalises each site over its channels.
        y = F.layer_norm(y.movedim(1, -1), (y.shape[1],), eps=self.eps).movedim(-1, 1)
        y = F.relu(y) * m
        return self.proj(y) * m


class SparseHeads(nn.Module):
    """Heads of the coarse/fine sampler as masked-dense submanifold convs; inactive cells output 0
    (docs/reference.md#sparse-heads).
    """

    def __init__(self, in_channels: int = 128, mid_channels: int = 128) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.heads = nn.ModuleDict(
            {name: _SparseHead(in_channels, mid_channels, out) for name, out in HEAD_CHANNELS.items()}
        )

    def forward(self, x: Tensor, mask: Tensor) -> dict[str, Tensor]:
        """(B, C, R, C') features and (B, 1, R, C') bool active mask → dict(seg, center, offset), 0 off-mask."""
        if (
            mask.dim() != 4
            or mask.shape[1] != 1
            or mask.shape[0] != x.shape[0]
            or mask.shape[2:] != x.shape[2:]
        ):
            raise ValueError(
                f"SparseHeads mask must be (B, 1, R, C) matching features {tuple(x.shape)}, got {tuple(mask.shape)}"
            )
        out = {name: head(x, mask) for name, head in self.heads.items()}
        # Non-sampled cells stay 0 after the sigmoid too, as the reference densifies sparse outputs with zeros.
        out["center"] = torch.sigmoid(out["center"]) * mask.to(out["center"].dtype)
        return out
