"""Normalisation layers shared by the dense modules (necks, dense sampler, dense heads)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class InstanceNorm2d(nn.InstanceNorm2d):
    """``nn.InstanceNorm2d`` that can keep a channels_last CPU input channels_last.

    ``F.instance_norm`` returns NCHW whatever its input, so with ``channels_last`` every norm → conv pair converts
    the layout twice. With ``channels_last_fast_path`` set (``model.fast_instance_norm=true``, which
    ``BEVLitModule`` applies to every such layer), a channels_last CPU input goes through ``F.group_norm`` with one
    group per channel, the same normalisation, whose CPU kernel keeps the layout: measured 0.73–0.78× the time of
    the InstanceNorm version over the necks, dense U-Net and dense heads (forward and backward, fp32, 2 cores).

    It is off by default: the two kernels agree to about 2e-5, not bit for bit, and over the quickstart's 972 bf16
    steps that moves IoU_20 by about 0.02 (README, "Reproducibility of `make train`"), so the default keeps the
    numbers of the plain kernel. Other devices and NCHW inputs always use ``F.instance_norm``. Same arguments and
    state dict as ``nn.InstanceNorm2d``.
    """

    #: Use ``F.group_norm`` for channels_last CPU input (see the class docstring). Not part of the state dict.
    channels_last_fast_path: bool = False

    def forward(self, input: Tensor) -> Tensor:
        """(B, C, H, W) → normalised per sample and channel over H, W; with the fast path, channels_last stays."""
        if (
            self.channels_last_fast_path
            and input.dim() == 4
            and input.device.type == "cpu"
            and not self.track_running_stats
            and input.is_contiguous(memory_format=torch.channels_last)
            and not input.is_contiguous()
        ):
            return F.group_norm(input, input.shape[1], self.weight, self.bias, self.eps)
        return super().forward(input)
