"""Dense sampler (Simple-BEV style): every lattice point bilinearly sampled, heights folded into channels.

Facts: docs/reference.md (#dense-lifting: lifting, 4D sampling straight into the (C·Y, Z, X) layout, constant
projection table; #height-compressor; #bev-u-net-and-dense-heads; #random-flips).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models import resnet18

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.models.heads import DenseHeads
from bev360.models.necks import UpsampleConcatNeck
from bev360.models.norms import InstanceNorm2d


def dense_sampling_grid(grid: BEVGrid, camera: DualFisheyeCamera) -> Tensor:
    """(Y·R, C, 2) grid_sample coordinates of every lattice point, height-major (row y·R + r holds height y)."""
    lattice = grid.lattice(torch.float64)  # (R, C, Y, 3)
    uv = camera.project(lattice.permute(2, 0, 1, 3))  # (Y, R, C, 2)
    return uv.reshape(grid.num_heights * grid.rows, grid.cols, 2).to(torch.float32).contiguous()


class UpsamplingAdd(nn.Module):
    """Bilinear ×2 → 1×1 conv (no bias) → InstanceNorm2d → add the skip; no activation
    (docs/reference.md#bev-u-net-and-dense-heads).
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.norm = InstanceNorm2d(out_channels)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        """(B, in, h, w) and skip (B, out, ≈2h, ≈2w) → (B, out, skip size)."""
        # Upsampling to the skip's size equals ×2 on even grids and also serves odd ones (e.g. 25 → 50 → 100).
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.norm(self.conv(x)) + skip


class BEVUNet(nn.Module):
    """ResNet-18-style BEV U-Net of the dense model (docs/reference.md#bev-u-net-and-dense-heads): 128 ch in,
    128 ch out, same spatial size.
    """

    def __init__(self, in_channels: int = 128) -> None:
        super().__init__()
        trunk = resnet18(weights=None, zero_init_residual=True)
        self.first_conv = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = trunk.bn1
        self.relu = trunk.relu
        self.layer1 = trunk.layer1
        self.layer2 = trunk.layer2
        self.layer3 = trunk.layer3
        self.up3 = UpsamplingAdd(256, 128)
        self.up2 = UpsamplingAdd(128, 64)
        self.up1 = UpsamplingAdd(64, in_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(B, 128, R, C) → (B, 128, R, C)."""
        skip1 = x
        x = self.relu(self.bn1(self.first_conv(x)))  # (B, 64, R/2, C/2), no max-pool
        x = self.layer1(x)
        skip2 = x
        x = self.layer2(x)  # (B, 128, R/4, C/4)
        skip3 = x
        x = self.layer3(x)  # (B, 256, R/8, C/8)
        x = self.up3(x, skip3)
        x = self.up2(x, skip2)
        return self.up1(x, skip1)


class DenseSampler(nn.Module):
    """Lift stride-8 features onto the whole BEV lattice, compress heights, decode with a BEV U-Net.

    Args:
        in_channels: channels of the neck output (128 in both reference models).
        grid: BEV lattice (rows × cols pillars × heights).
        camera: projection of lattice points into the upright frame.
        bev_flips: the reference's random BEV flips around the decoder (and, through ``BEVNet``, its image
            flip), active in train and eval as the reference (docs/reference.md#quirk-flips-active-at-eval).
        bev_channels: width of the compressed BEV map and of the U-Net input/output (128 as the reference).
        head_channels: hidden width of each head; None → ``bev_channels`` (the reference: 128).
    """

    sampling_grid: Tensor

    def __init__(
        self,
        in_channels: int,
        grid: BEVGrid,
        camera: DualFisheyeCamera,
        bev_flips: bool = False,
        bev_channels: int = 128,
        head_channels: int | None = None,
    ) -> None:
        super().__init__()
        self.in_channels = int(in_channels)
        self.grid = grid
        self.camera = camera
        self.bev_flips = bool(bev_flips)
        # The lattice → image table is constant: project once, move with the module, never save it.
        self.register_buffer("sampling_grid", dense_sampling_grid(grid, camera), persistent=False)
        self.compressor = nn.Sequential(
            nn.Conv2d(self.in_channels * grid.num_heights, bev_channels, 3, padding=1, bias=False),
            InstanceNorm2d(bev_channels),
            nn.GELU(),
        )
        self.decoder = BEVUNet(bev_channels)
        self.heads = DenseHeads(bev_channels, head_channels)

    @classmethod
    def default_neck(cls, in_channels: tuple[int, int]) -> nn.Module:
        """The neck the reference pairs with this sampler: upsample-concat to 128 channels."""
        return UpsampleConcatNeck(in_channels)

    def lift(self, feats: Tensor) -> Tensor:
        """(B, C, h, w) stride-8 features → (B, C·Y, R, C') BEV volume, channel index c·Y + y
        (docs/reference.md#height-compressor).
        """
        if feats.dim() != 4 or feats.shape[1] != self.in_channels:
            raise ValueError(
                f"DenseSampler built for {self.in_channels}-channel (B, C, h, w) features, got {tuple(feats.shape)}"
            )
        b, c = feats.shape[:2]
        g = self.grid
        # Sample in fp32 even under autocast: bf16 coordinates would be off by up to half a feature cell.
        table = self.sampling_grid.to(dtype=torch.float32)
        with torch.autocast(device_type=feats.device.type, enabled=False):
            vol = F.grid_sample(
                feats.float(),
                table.unsqueeze(0).expand(b, -1, -1, -1),
                mode="bilinear",
                padding_mode="zeros",
                align_corners=False,
            )  # (B, C, Y·R, C'): height-major rows, so the reshape below is free
        return vol.reshape(b, c * g.num_heights, g.rows, g.cols).to(feats.dtype)

    def forward(self, feats: Tensor) -> dict[str, Tensor]:
        """(B, C, h, w) stride-8 features → dict(seg, center, offset, mask) on the (R, C') BEV grid."""
        vol = self.lift(feats)
        flips = self._draw_flips(vol.shape[0], vol.device) if self.bev_flips else None
        if flips is not None:
            vol = _flip_bev(vol, *flips)
        x = self.compressor(vol)  # (B, 128, R, C')
        x = self.decoder(x)
        if flips is not None:
            x = _flip_bev(x, *flips)  # undo before the heads, so outputs match the unflipped targets
        out = self.heads(x)
        out["mask"] = torch.ones_like(out["seg"], dtype=torch.bool)
        return out

    @staticmethod
    def _draw_flips(batch: int, device: torch.device) -> tuple[Tensor, Tensor]:
        # Per sample, two independent fair coins: lateral (X, columns) and forward/back (Z, rows),
        # docs/reference.md#random-flips.
        coins = torch.rand(2, batch, device=device) < 0.5
        return coins[0], coins[1]


def _flip_bev(x: Tensor, flip_cols: Tensor, flip_rows: Tensor) -> Tensor:
    """Reverse columns of the samples in ``flip_cols`` and rows of those in ``flip_rows`` (an involution)."""
    c = flip_cols.view(-1, 1, 1, 1)
    r = flip_rows.view(-1, 1, 1, 1)
    x = torch.where(c, x.flip(-1), x)
    return torch.where(r, x.flip(-2), x)
