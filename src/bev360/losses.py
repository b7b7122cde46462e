"""BEV training losses: focal/BCE segmentation, balanced-MSE centerness, masked-L1 offsets, and their weighting.

Facts: docs/reference.md#losses (terms and weighting) and #coarse-fine-loss-masking (coarse/fine masking).
Every term is computed in float32, so the losses behave the same under mixed precision.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import overload

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Denominator guard of the reference's masked means (docs/reference.md#centerness-loss, #offset-loss).
MASKED_MEAN_EPS = 1e-6
_REDUCTIONS = ("mean", "sum", "none")


def _check_same_shape(name: str, a: Tensor, b: Tensor, a_name: str, b_name: str) -> None:
    if a.shape != b.shape:
        raise ValueError(
            f"{name}: {a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} must have the same shape"
        )


@overload
def _mask_weights(name: str, mask: Tensor, like: Tensor) -> Tensor: ...
@overload
def _mask_weights(name: str, mask: Tensor | None, like: Tensor) -> Tensor | None: ...
def _mask_weights(name: str, mask: Tensor | None, like: Tensor) -> Tensor | None:
    """Float 0/1 weights broadcast to ``like``'s shape, or None when there is no mask."""
    if mask is None:
        return None
    try:
        shape = torch.broadcast_shapes(mask.shape, like.shape)
    except RuntimeError as err:
        raise ValueError(
            f"{name}: mask {tuple(mask.shape)} does not broadcast to the prediction {tuple(like.shape)}; "
            "pass a (B, 1, R, C) mask"
        ) from err
    if shape != like.shape:
        raise ValueError(
            f"{name}: mask {tuple(mask.shape)} would enlarge the prediction {tuple(like.shape)}; "
            "pass a (B, 1, R, C) mask"
        )
    return mask.to(device=like.device, dtype=like.dtype).expand(like.shape)


def _reduce(values: Tensor, weights: Tensor | None, reduction: str) -> Tensor:
    if reduction == "none":
        return values if weights is None else values * weights
    if reduction == "sum":
        return values.sum() if weights is None else (values * weights).sum()
    if weights is None:
        return values.mean()
    # An empty mask gives 0 rather than NaN: a batch with no sampled cell carries no signal.
    return (values * weights).sum() / weights.sum().clamp_min(1.0)


def _check_gamma_alpha(gamma: float, alpha: float) -> None:
    if not (math.isfinite(float(gamma)) and gamma >= 0):
        raise ValueError(f"focal loss gamma must be a finite number >= 0, got {gamma}")
    if not (math.isfinite(float(alpha)) and alpha > 0):
        raise ValueError(f"focal loss alpha must be a finite number > 0, got {alpha}")


def focal_loss(
    logits: Tensor,
    target: Tensor,
    gamma: float = 2.0,
    alpha: float = 1.0,
    mask: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    """Binary focal loss α·(1 − p_t)^γ·BCE on logits; exactly BCE-with-logits (× α) at γ = 0.

    ``mask`` (broadcastable to ``logits``) restricts the mean to its cells; an empty mask gives 0.
    """
    _check_gamma_alpha(gamma, alpha)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"focal_loss: reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    _check_same_shape("focal_loss", logits, target, "logits", "target")
    logits, target = logits.float(), target.float()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    if gamma == 0:
        # Skip the modulating factor altogether: 0**0 has an undefined gradient and γ = 0 must equal BCE.
        fl = ce if alpha == 1 else alpha * ce
    else:
        # 1 − p_t = 1 − exp(−ℓ) via expm1 keeps precision for confident cells; the floor keeps pow's
        # gradient finite when ℓ underflows to 0 (true gradient there is 0 anyway).
        one_minus_pt = (-torch.expm1(-ce)).clamp_min(torch.finfo(ce.dtype).tiny)
        fl = alpha * one_minus_pt.pow(gamma) * ce
    return _reduce(fl, _mask_weights("focal_loss", mask, fl), reduction)


def bce_loss(
    logits: Tensor,
    target: Tensor,
    pos_weight: float | Tensor | None = None,
    mask: Tensor | None = None,
) -> Tensor:
    """Mean BCE-with-logits with optional ``pos_weight``, over ``mask`` cells when given (0 if empty)."""
    _check_same_shape("bce_loss", logits, target, "logits", "target")
    logits, target = logits.float(), target.float()
    if pos_weight is not None:
        pos_weight = torch.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
        if bool((pos_weight <= 0).any()):
            raise ValueError(f"bce_loss: pos_weight must be > 0, got {pos_weight.tolist()}")
    ce = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight, reduction="none")
    return _reduce(ce, _mask_weights("bce_loss", mask, ce), "mean")


def balanced_mse(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """½·(mean squared error over positives gt > 0.5 + over negatives gt < 0.5); gt = 0.5 is ignored."""
    _check_same_shape("balanced_mse", pred, target, "pred", "target")
    pred, target = pred.float(), target.float()
    sq = (pred - target).square()
    valid = _mask_weights("balanced_mse", mask, sq)
    pos = (target > 0.5).to(sq.dtype)
    neg = (target < 0.5).to(sq.dtype)
    if valid is not None:
        pos, neg = pos * valid, neg * valid
    mean_pos = (sq * pos).sum() / (pos.sum() + MASKED_MEAN_EPS)
    mean_neg = (sq * neg).sum() / (neg.sum() + MASKED_MEAN_EPS)
    return 0.5 * (mean_pos + mean_neg)


def masked_l1(pred: Tensor, target: Tensor, weight_mask: Tensor, mask: Tensor | None = None) -> Tensor:
    """|Δ| summed over the offset channels, averaged over cells of ``weight_mask`` (the GT car mask) × ``mask``."""
    _check_same_shape("masked_l1", pred, target, "pred", "target")
    if pred.ndim != 4 or weight_mask.ndim != 4 or weight_mask.shape[1] != 1:
        raise ValueError(
            f"masked_l1: expects pred/target (B, 2, R, C) and weight_mask (B, 1, R, C), got "
            f"{tuple(pred.shape)} and {tuple(weight_mask.shape)}"
        )
    err = (pred.float() - target.float()).abs().sum(dim=1, keepdim=True)  # (B, 1, R, C)
    weights = _mask_weights("masked_l1", weight_mask, err)
    valid = _mask_weights("masked_l1", mask, err)
    if valid is not None:
        weights = weights * valid
    return (err * weights).sum() / (weights.sum() + MASKED_MEAN_EPS)


def _focal_seg(
    logits: Tensor, target: Tensor, mask: Tensor | None, *, gamma: float, alpha: float, pos_weight
) -> Tensor:
    return focal_loss(logits, target, gamma=gamma, alpha=alpha, mask=mask)


def _bce_seg(
    logits: Tensor, target: Tensor, mask: Tensor | None, *, gamma: float, alpha: float, pos_weight
) -> Tensor:
    return bce_loss(logits, target, pos_weight=pos_weight, mask=mask)


#: Segmentation losses by config name. "focal" with γ = 0 is plain BCE (legal, e.g. as one point of a γ sweep);
#: "bce" additionally honours ``pos_weight`` and ignores γ and α.
SEG_LOSSES: dict[str, Callable[..., Tensor]] = {"focal": _focal_seg, "bce": _bce_seg}

#: Batch entries the loss reads, with their expected shapes (docs/reference.md#target-rasterisation).
_BATCH_KEYS = {"bev_seg": "(B, 1, R, C)", "center": "(B, 1, R, C)", "offset": "(B, 2, R, C)"}
_OUTPUT_KEYS = {"seg": "bev_seg", "center": "center", "offset": "offset"}


class BEVLoss(nn.Module):
    """Segmentation + centerness + offset loss with learned uncertainty weights
    (docs/reference.md#loss-weighting).

    With ``learned_weights=True``:
    ``L = seg_scale·e^(−w_s)·SEG + ½w_s + ½e^(−w_c)·L_ctr + ½w_c + ½e^(−w_o)·L_off + ½w_o``, with the scalar
    parameters ``w_s, w_c, w_o`` initialised to 0 (they belong in the optimiser). With ``learned_weights=False``
    the weights are fixed: ``L = seg_scale·SEG + L_ctr + L_off`` and the module has no parameters.

    ``mask_loss_to_sampled_cells=True`` restricts every term to the cells where ``outputs["mask"]`` is True
    (coarse/fine training predicts only sampled pillars); False ignores that mask, as the reference did on its
    densified outputs (docs/reference.md#quirk-unmasked-coarse-fine-loss). An explicit ``mask`` argument to
    ``forward`` (e.g. a visibility mask) applies either way.
    """

    # Registered in __init__ as parameters (learned_weights) or buffers; Parameter is a Tensor.
    w_s: Tensor
    w_c: Tensor
    w_o: Tensor

    def __init__(
        self,
        seg: str = "focal",
        gamma: float = 2.0,
        alpha: float = 1.0,
        learned_weights: bool = True,
        seg_scale: float = 10.0,
        mask_loss_to_sampled_cells: bool = True,
        pos_weight: float | None = None,
    ) -> None:
        super().__init__()
        if seg not in SEG_LOSSES:
            raise ValueError(f"BEVLoss: unknown seg loss {seg!r}; valid choices are {sorted(SEG_LOSSES)}")
        _check_gamma_alpha(gamma, alpha)
        if not (math.isfinite(float(seg_scale)) and seg_scale > 0):
            raise ValueError(f"BEVLoss: seg_scale must be a finite number > 0, got {seg_scale}")
        self.seg = seg
        self.gamma = float(gamma)
        self.alpha = float(alpha)
        self.learned_weights = bool(learned_weights)
        self.seg_scale = float(seg_scale)
        self.mask_loss_to_sampled_cells = bool(mask_loss_to_sampled_cells)
        self.pos_weight = pos_weight
        self._seg_fn = SEG_LOSSES[seg]
        for name in ("w_s", "w_c", "w_o"):
            if self.learned_weights:
                self.register_parameter(name, nn.Parameter(torch.zeros(())))
            else:
                # A buffer keeps the logged values and state-dict keys without adding trainable parameters.
                self.register_buffer(name, torch.zeros(()), persistent=False)

    def extra_repr(self) -> str:
        return (
            f"seg={self.seg!r}, gamma={self.gamma}, alpha={self.alpha}, learned_weights={self.learned_weights}, "
            f"seg_scale={self.seg_scale}, mask_loss_to_sampled_cells={self.mask_loss_to_sampled_cells}"
        )

    def _loss_mask(self, outputs: Mapping[str, Tensor], mask: Tensor | None) -> Tensor | None:
        """Cells every term is restricted to, or None for all cells."""
        pred_mask = outputs.get("mask") if self.mask_loss_to_sampled_cells else None
        if pred_mask is None:
            return mask
        if mask is None:
            return pred_mask
        return pred_mask.bool() & mask.bool()

    def forward(
        self, outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor], mask: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Total loss and its terms: dict(loss, loss_seg, loss_center, loss_offset, w_s, w_c, w_o)."""
        for key, shape in _BATCH_KEYS.items():
            if key not in batch:
                raise KeyError(f"BEVLoss: batch has no {key!r} {shape}; the data module must provide it")
        for key, target_key in _OUTPUT_KEYS.items():
            if key not in outputs:
                raise KeyError(f"BEVLoss: model outputs have no {key!r}; the sampler must return it")
            _check_same_shape(
                "BEVLoss", outputs[key], batch[target_key], f"outputs[{key!r}]", f"batch[{target_key!r}]"
            )
        if "mask" in outputs and outputs["mask"].shape != batch["bev_seg"].shape:
            raise ValueError(
                f"BEVLoss: outputs['mask'] {tuple(outputs['mask'].shape)} must match "
                f"batch['bev_seg'] {tuple(batch['bev_seg'].shape)}"
            )
        cells = self._loss_mask(outputs, mask)
        seg_target = batch["bev_seg"]
        loss_seg = self._seg_fn(
            outputs["seg"], seg_target, cells, gamma=self.gamma, alpha=self.alpha, pos_weight=self.pos_weight
        )
        loss_center = balanced_mse(outputs["center"], batch["center"], mask=cells)
        loss_offset = masked_l1(outputs["offset"], batch["offset"], seg_target, mask=cells)
        if self.learned_weights:
            w_s, w_c, w_o = self.w_s, self.w_c, self.w_o
            loss = (
                self.seg_scale * torch.exp(-w_s) * loss_seg
                + 0.5 * w_s
                + 0.5 * torch.exp(-w_c) * loss_center
                + 0.5 * w_c
                + 0.5 * torch.exp(-w_o) * loss_offset
                + 0.5 * w_o
            )
        else:
            loss = self.seg_scale * loss_seg + loss_center + loss_offset
        return {
            "loss": loss,
            "loss_seg": loss_seg,
            "loss_center": loss_center,
            "loss_offset": loss_offset,
            "w_s": self.w_s.detach(),
            "w_c": self.w_c.detach(),
            "w_o": self.w_o.detach(),
        }


# ---------------------------------------------------------------------------------------------- distillation
def binary_kd(
    student_logits: Tensor, teacher_logits: Tensor, temperature: float = 1.0, mask: Tensor | None = None
) -> Tensor:
    """T² · KL(Bernoulli(σ(t/T)) ‖ Bernoulli(σ(s/T))), the mean over cells (or over ``mask``'s cells).

    The binary form of Hinton's soft-target loss, per cell: 0 where the student's tempered probability equals the
    teacher's, whatever that probability, and T² keeps its gradient's scale independent of T. In float32.
    """
    _check_same_shape("binary_kd", student_logits, teacher_logits, "student logits", "teacher logits")
    s = student_logits.float() / temperature
    t = teacher_logits.detach().float() / temperature
    p = torch.sigmoid(t)
    # KL = BCE(s; p) − H(p): the teacher's own entropy is subtracted so that agreement costs nothing
    kl = F.binary_cross_entropy_with_logits(s, p, reduction="none") - F.binary_cross_entropy_with_logits(
        t, p, reduction="none"
    )
    return _reduce(kl, _mask_weights("binary_kd", mask, kl), "mean") * temperature**2


def feature_mse(student: Tensor, teacher: Tensor) -> Tensor:
    """Mean squared difference of two (B, C, R, C') BEV feature maps; the student's is resized to the teacher's
    cells (bilinear) when the two lattices differ. In float32; the teacher side carries no gradient."""
    if student.dim() != 4 or teacher.dim() != 4 or student.shape[:2] != teacher.shape[:2]:
        raise ValueError(
            f"feature_mse: student features {tuple(student.shape)} and teacher features {tuple(teacher.shape)} must "
            "be (B, C, R, C') with the same batch and channels; set model.distill.teacher_channels to the teacher's "
            "bev_channels"
        )
    s = student.float()
    if s.shape[-2:] != teacher.shape[-2:]:
        s = F.interpolate(s, size=teacher.shape[-2:], mode="bilinear", align_corners=False)
    return F.mse_loss(s, teacher.detach().float())


class DistillLoss(nn.Module):
    """What a camera student learns from a frozen teacher, on top of its ``BEVLoss`` (docs/distillation.md).

    ``loss_distill = feature_weight · feature_mse(adapted student features, teacher features)
    + logit_weight · binary_kd(student seg logits, teacher seg logits, temperature)``. A weight of 0 leaves its term
    out (and, for the features, the student's adapter unbuilt). ``teacher_channels`` is the width of the teacher's
    BEV features (its ``model.lidar_net.bev_channels``): the student's 1×1 adapter maps to it, and the module is
    built before the teacher is read (an evaluation of the student needs no teacher), so it is given here and
    checked against the teacher when training starts. Holds no parameters.
    """

    def __init__(
        self,
        feature_weight: float = 1.0,
        logit_weight: float = 1.0,
        temperature: float = 2.0,
        teacher_channels: int = 64,
    ) -> None:
        super().__init__()
        for key, value in (("feature_weight", feature_weight), ("logit_weight", logit_weight)):
            if not (math.isfinite(float(value)) and value >= 0):
                raise ValueError(
                    f"model.distill.{key} must be a finite number >= 0 (0 drops the term), got {value}"
                )
        if not (math.isfinite(float(temperature)) and temperature > 0):
            raise ValueError(f"model.distill.temperature must be a finite number > 0, got {temperature}")
        if isinstance(teacher_channels, bool) or int(teacher_channels) < 1:
            raise ValueError(
                f"model.distill.teacher_channels must be an integer >= 1 (the teacher's bev_channels), got "
                f"{teacher_channels!r}"
            )
        if feature_weight == 0 and logit_weight == 0:
            raise ValueError(
                "model.distill.feature_weight and model.distill.logit_weight are both 0, so nothing is distilled: "
                "set one of them > 0, or train without experiment=distill"
            )
        self.feature_weight = float(feature_weight)
        self.logit_weight = float(logit_weight)
        self.temperature = float(temperature)
        self.teacher_channels = int(teacher_channels)

    def extra_repr(self) -> str:
        return (
            f"feature_weight={self.feature_weight}, logit_weight={self.logit_weight}, "
            f"temperature={self.temperature}, teacher_channels={self.teacher_channels}"
        )

    def forward(
        self,
        student: Mapping[str, Tensor],
        teacher: Mapping[str, Tensor],
        student_features: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """dict(loss_distill, loss_kd_feature, loss_kd_logit) from the student's outputs (``seg``, optional
        ``mask``: coarse/fine training predicts only sampled cells) and adapted ``student_features``, and the
        teacher's outputs (``seg``, ``features``)."""
        zero = student["seg"].new_zeros((), dtype=torch.float32)
        feature, logit = zero, zero
        if self.logit_weight > 0:
            logit = binary_kd(student["seg"], teacher["seg"], self.temperature, mask=student.get("mask"))
        if self.feature_weight > 0:
            if student_features is None or "features" not in teacher:
                raise ValueError(
                    "DistillLoss: model.distill.feature_weight > 0 needs the student's adapted BEV features and the "
                    "teacher's `features` output; set model.distill.feature_weight=0 to distil the logits only"
                )
            feature = feature_mse(student_features, teacher["features"])
        return {
            "loss_distill": self.feature_weight * feature + self.logit_weight * logit,
            "loss_kd_feature": feature.detach(),
            "loss_kd_logit": logit.detach(),
        }
