"""Range-cropped BEV IoU, the efficiency score and parameter counting.

Facts: docs/reference.md#evaluation-protocol (binarisation, crops, dataset-level aggregation, the
double-counted last batch) and #efficiency-score.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torchmetrics import Metric

from bev360.geometry import REFERENCE_RANGES_M, BEVGrid


class RangeIoU(Metric):
    """Dataset-level vehicle IoU ΣI/ΣU on centred square crops of the BEV map, one value per range.

    Ranges are the full side of the square in metres (100 → whole 200×200 map, 50 → [50:150], 20 → [80:120] on
    the default grid); the reference code names the last two by half-width ("IoU_25", "IoU_10"). A cell is
    predicted positive when its logit is > ``threshold_logit`` (0 reproduces the reference's round(sigmoid):
    a logit of exactly 0 is negative); the target is positive when > 0.5.

    ``compute()`` returns ``{"iou_100": …, "iou_50": …, "iou_20": …}`` over everything seen since the last
    reset: ΣI / (eps + ΣU), and 0 when nothing was predicted or labelled in a crop (ΣU = 0); alongside them
    ``precision_<range>`` and ``recall_<range>`` (see ``rates()``), so that under DDP all of them come from the
    states torchmetrics has summed over processes. ``eps=1e-4`` reproduces the reference's denominator.
    ``double_count_last=True`` reproduces the reference bug of adding the final batch's I/U a second time
    (docs/reference.md#quirk-last-batch-counted-twice);
    under DDP each process's last batch is then counted twice.
    """

    is_differentiable = False
    higher_is_better = True
    # The last-batch states are replaced, not summed, on each update, so forward() must not merge batch
    # states into the running ones by summation; a full update per forward() keeps them right.
    full_state_update = True
    # States registered by add_state in __init__ (declared so type checkers see tensors, not Tensor | Module).
    intersection: Tensor
    union: Tensor
    last_intersection: Tensor
    last_union: Tensor
    predicted: Tensor
    labelled: Tensor

    def __init__(
        self,
        ranges_m: Sequence[float] = REFERENCE_RANGES_M,
        grid: BEVGrid | None = None,
        double_count_last: bool = False,
        threshold_logit: float = 0.0,
        eps: float = 0.0,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.grid = grid if grid is not None else BEVGrid()
        if not isinstance(self.grid, BEVGrid):
            raise TypeError(
                f"RangeIoU: grid must be a bev360.geometry.BEVGrid, got {type(self.grid).__name__}"
            )
        if isinstance(ranges_m, (int, float)):
            ranges_m = (ranges_m,)
        self.ranges_m = tuple(float(r) for r in ranges_m)
        if not self.ranges_m:
            raise ValueError("RangeIoU: ranges_m must list at least one range in metres, e.g. (100, 50, 20)")
        self.names = tuple(f"iou_{int(r)}" for r in self.ranges_m)
        if len(set(self.names)) != len(self.names):
            raise ValueError(
                f"RangeIoU: ranges_m {self.ranges_m} give duplicate keys {self.names}; use distinct whole metres"
            )
        try:
            self.crops = tuple(self.grid.crop(r) for r in self.ranges_m)
        except ValueError as err:
            raise ValueError(f"RangeIoU: bad ranges_m {self.ranges_m} for {self.grid}: {err}") from err
        if not (math.isfinite(float(eps)) and eps >= 0):
            raise ValueError(f"RangeIoU: eps must be a finite number >= 0, got {eps}")
        self.double_count_last = bool(double_count_last)
        self.threshold_logit = float(threshold_logit)
        self.eps = float(eps)
        n = len(self.ranges_m)
        # int64 sums: 1,640 frames × 40,000 cells would already overflow float32's exact-integer range.
        for name in ("intersection", "union", "last_intersection", "last_union", "predicted", "labelled"):
            self.add_state(name, default=torch.zeros(n, dtype=torch.long), dist_reduce_fx="sum")

    def _check_inputs(self, logits: Tensor, target: Tensor) -> None:
        expected = f"(B, 1, {self.grid.rows}, {self.grid.cols})"
        for name, t in (("logits", logits), ("target", target)):
            if not isinstance(t, Tensor):
                raise TypeError(
                    f"RangeIoU.update: {name} must be a tensor of shape {expected}, got {type(t)}"
                )
            if t.ndim != 4 or t.shape[1] != 1 or tuple(t.shape[2:]) != self.grid.shape:
                raise ValueError(
                    f"RangeIoU.update: {name} must have shape {expected} (the configured BEVGrid), "
                    f"got {tuple(t.shape)}"
                )
        if logits.shape != target.shape:
            raise ValueError(
                f"RangeIoU.update: logits {tuple(logits.shape)} and target {tuple(target.shape)} differ; "
                f"both must be {expected}"
            )

    def update(self, logits: Tensor, target: Tensor) -> None:
        """Add one batch: ``logits`` (B, 1, R, C) segmentation logits, ``target`` (B, 1, R, C) in {0, 1}."""
        self._check_inputs(logits, target)
        pred = logits.detach() > self.threshold_logit
        gt = target.detach() > 0.5
        inter = torch.stack([(pred[..., rs, cs] & gt[..., rs, cs]).sum() for rs, cs in self.crops])
        union = torch.stack([(pred[..., rs, cs] | gt[..., rs, cs]).sum() for rs, cs in self.crops])
        inter, union = inter.to(self.intersection), union.to(self.union)
        self.intersection += inter
        self.union += union
        self.predicted += torch.stack([pred[..., rs, cs].sum() for rs, cs in self.crops]).to(self.predicted)
        self.labelled += torch.stack([gt[..., rs, cs].sum() for rs, cs in self.crops]).to(self.labelled)
        self.last_intersection = inter
        self.last_union = union

    def compute(self) -> dict[str, Tensor]:
        """{"iou_<range>": ΣI / (eps + ΣU), "precision_<range>", "recall_<range>"}: float32 scalars, 0 if ΣU = 0."""
        # torchmetrics syncs the states across processes around this call only, so the rates are computed here
        # too: computed from the states afterwards, they would be the local process's.
        inter, union = self.intersection, self.union
        if self.double_count_last:
            inter, union = inter + self.last_intersection, union + self.last_union
        inter, union = inter.double(), union.double()
        iou = torch.where(union > 0, inter / (self.eps + union), torch.zeros_like(inter)).float()
        out = {name: iou[i] for i, name in enumerate(self.names)}
        out.update(self._rates())
        return out

    def rates(self) -> dict[str, Tensor]:
        """{"precision_<range>": ΣI / Σpredicted, "recall_<range>": ΣI / Σlabelled}: which side of the IoU a
        range loses on (0 where nothing was predicted / labelled). Each frame counts once, in every compat mode.
        These are the rate entries of ``compute()``, so synced across processes like the IoUs.
        """
        return {k: v for k, v in self.compute().items() if k.startswith(("precision_", "recall_"))}

    def _rates(self) -> dict[str, Tensor]:
        inter = self.intersection.double()
        out = {}
        for key, denom in (("precision", self.predicted), ("recall", self.labelled)):
            denom = denom.double()
            value = torch.where(denom > 0, inter / denom.clamp_min(1), torch.zeros_like(inter)).float()
            out.update({f"{key}_{int(r)}": value[i] for i, r in enumerate(self.ranges_m)})
        return out


# The efficiency score belongs to the run record (metrics.json) schema, which must stay torch-free for the report;
# one implementation, re-exported here for the model code.
from bev360.record import eff_score as eff_score  # noqa: E402


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements of ``module`` (shared tensors once); only ``requires_grad`` ones if asked."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
