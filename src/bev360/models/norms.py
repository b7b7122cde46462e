"""Normalisation layers shared by the dense modules (necks, dense sampler, dense heads)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class InstanceNorm2d(nn.InstanceNorm2d):
    """``nn.InstanceNorm2d`` that keeps a channels_last CPU input channels_last.

    ``F.instance_norm`` returns NCHW whatever its input, so with ``channels_last`` every norm → conv pair converted
    the layout twice. On CPU, a channels_last input goes through ``F.group_norm`` with one group per channel, the
    same normalisation, whose CPU kernel keeps the layout: measured 0.73–0.78× the time of the InstanceNorm version
    over the necks, dense U-Net and dense heads (forward and backward, fp32, 2 cores). Other devices and NCHW
    inputs keep ``F.instance_norm`` (not measured there). Same arguments and state dict as ``nn.InstanceNorm2d``.
    """

    def forward(self, input: Tensor) -> Tensor:
        """(B, C, H, W) → normalised per sample and channel over H, W; channels_last CPU input stays so."""
        if (
            input.dim() == 4
            and input.device.type == "cpu"
            and not self.track_running_stats
            and input.is_contiguous(memory_format=torch.channels_last)
            and not input.is_contiguous()
        ):
            return F.group_norm(input, input.shape[1], self.weight, self.bias, self.eps)
        return super().forward(input)
