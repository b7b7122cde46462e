"""Tests for bev360.losses: each term against independent formulas, weighting, masking and its switch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hydra.utils import instantiate

from bev360.losses import BEVLoss, balanced_mse, bce_loss, focal_loss, masked_l1


def _focal_numpy(logits: np.ndarray, target: np.ndarray, gamma: float, alpha: float) -> np.ndarray:
    """Per-cell focal loss written from the probability form −α(1 − p_t)^γ log p_t, in float64."""
    p = 1.0 / (1.0 + np.exp(-logits))
    p_t = np.where(target > 0.5, p, 1.0 - p)
    return -alpha * (1.0 - p_t) ** gamma * np.log(p_t)


def _batch(b: int = 2, r: int = 12, c: int = 12, seed: int = 0) -> tuple[dict, dict]:
    g = torch.Generator().manual_seed(seed)
    seg = (torch.rand(b, 1, r, c, generator=g) > 0.7).float()
    center = torch.rand(b, 1, r, c, generator=g) * seg
    center[0, 0, 3, 3] = 1.0  # guarantee positives for the balanced MSE
    offset = torch.randn(b, 2, r, c, generator=g) * seg
    batch = {"bev_seg": seg, "center": center, "offset": offset}
    outputs = {
        "seg": torch.randn(b, 1, r, c, generator=g) * 3,
        "center": torch.rand(b, 1, r, c, generator=g),
        "offset": torch.randn(b, 2, r, c, generator=g),
        "mask": torch.ones(b, 1, r, c, dtype=torch.bool),
    }
    return outputs, batch


# ---------------------------------------------------------------------------- focal / bce


def test_focal_gamma_zero_is_exactly_bce() -> None:
    logits = torch.randn(3, 1, 8, 8) * 4
    target = (torch.rand(3, 1, 8, 8) > 0.5).float()
    expected = F.binary_cross_entropy_with_logits(logits, target)
    assert torch.equal(focal_loss(logits, target, gamma=0.0), expected)


@pytest.mark.parametrize("gamma,alpha", [(1.0, 1.0), (2.0, 1.0), (0.5, 0.25), (3.0, 2.0)])
def test_focal_matches_probability_form(gamma: float, alpha: float) -> None:
    rng = np.random.default_rng(1)
    logits = rng.normal(0, 3, size=(2, 1, 6, 6))
    target = (rng.random((2, 1, 6, 6)) > 0.6).astype(np.float64)
    expected = _focal_numpy(logits, target, gamma, alpha)
    got = focal_loss(
        torch.from_numpy(logits), torch.from_numpy(target), gamma=gamma, alpha=alpha, reduction="none"
    )
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5, atol=1e-7)
    mean = focal_loss(torch.from_numpy(logits), torch.from_numpy(target), gamma=gamma, alpha=alpha)
    assert mean.item() == pytest.approx(expected.mean(), rel=1e-5)


def test_focal_downweights_easy_cells() -> None:
    logits = torch.tensor([4.0, -4.0, 0.2])
    target = torch.tensor([1.0, 0.0, 1.0])
    fl = focal_loss(logits, target, gamma=2.0, reduction="none")
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    ratio = fl / ce
    # Confident correct cells are damped far more than the uncertain one.
    assert ratio[0] < 1e-3 and ratio[1] < 1e-3 and ratio[2] > 0.1


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0, 2.0])
@pytest.mark.parametrize("magnitude", [50.0, 200.0])
def test_focal_finite_for_large_logits(gamma: float, magnitude: float) -> None:
    logits = torch.tensor([magnitude, -magnitude, magnitude, -magnitude], requires_grad=True)
    target = torch.tensor([1.0, 0.0, 0.0, 1.0])  # two confident-correct, two confident-wrong
    loss = focal_loss(logits, target, gamma=gamma)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(logits.grad).all()
    # Wrong cells dominate: their loss is ≈ |logit| each, so the mean is ≈ magnitude / 2.
    assert loss.item() == pytest.approx(magnitude / 2, rel=1e-3)
    # Gradient pushes the wrong logits towards their target.
    assert logits.grad[2] > 0 and logits.grad[3] < 0


@pytest.mark.parametrize("gamma", [-0.1, float("nan"), float("inf")])
def test_focal_rejects_bad_gamma(gamma: float) -> None:
    with pytest.raises(ValueError, match="gamma"):
        focal_loss(torch.zeros(2), torch.zeros(2), gamma=gamma)


def test_focal_rejects_bad_reduction_and_shape() -> None:
    with pytest.raises(ValueError, match="reduction"):
        focal_loss(torch.zeros(2), torch.zeros(2), reduction="avg")
    with pytest.raises(ValueError, match="same shape"):
        focal_loss(torch.zeros(2, 1, 4, 4), torch.zeros(2, 4, 4))


def test_focal_masked_mean_uses_only_mask_cells() -> None:
    logits = torch.randn(2, 1, 5, 5)
    target = (torch.rand(2, 1, 5, 5) > 0.5).float()
    mask = torch.rand(2, 1, 5, 5) > 0.6
    per_cell = focal_loss(logits, target, reduction="none")
    expected = per_cell[mask].mean()
    assert focal_loss(logits, target, mask=mask).item() == pytest.approx(expected.item(), rel=1e-6)
    assert focal_loss(logits, target, mask=mask, reduction="sum").item() == pytest.approx(
        per_cell[mask].sum().item(), rel=1e-6
    )
    # No sampled cell → 0, not NaN.
    empty = focal_loss(logits, target, mask=torch.zeros_like(mask))
    assert empty.item() == 0.0


def test_focal_mask_must_not_enlarge() -> None:
    with pytest.raises(ValueError, match="mask"):
        focal_loss(
            torch.zeros(2, 1, 4, 4), torch.zeros(2, 1, 4, 4), mask=torch.ones(2, 3, 4, 4, dtype=torch.bool)
        )


def test_bce_loss_pos_weight_and_mask() -> None:
    logits = torch.randn(2, 1, 6, 6)
    target = (torch.rand(2, 1, 6, 6) > 0.5).float()
    pw = torch.tensor(3.0)
    expected = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pw)
    assert bce_loss(logits, target, pos_weight=3.0).item() == pytest.approx(expected.item(), rel=1e-6)
    mask = torch.zeros(2, 1, 6, 6, dtype=torch.bool)
    mask[:, :, :3] = True
    expected_masked = F.binary_cross_entropy_with_logits(logits[mask], target[mask])
    assert bce_loss(logits, target, mask=mask).item() == pytest.approx(expected_masked.item(), rel=1e-6)
    with pytest.raises(ValueError, match="pos_weight"):
        bce_loss(logits, target, pos_weight=-1.0)


# ---------------------------------------------------------------------------- centre / offset


def test_balanced_mse_hand_example() -> None:
    target = torch.tensor([1.0, 0.0, 0.5, 0.0, 0.8])
    pred = torch.tensor([0.5, 0.2, 0.9, 0.4, 0.8])
    # positives {1.0, 0.8}: errors 0.25, 0 → 0.125; negatives {0, 0}: 0.04, 0.16 → 0.1; 0.5 excluded.
    assert balanced_mse(pred, target).item() == pytest.approx(0.5 * (0.125 + 0.1), rel=1e-4)
    moved = pred.clone()
    moved[2] = -7.0
    assert balanced_mse(moved, target).item() == pytest.approx(balanced_mse(pred, target).item(), rel=1e-7)


def test_balanced_mse_without_positives_is_half_negative_mean() -> None:
    target = torch.zeros(1, 1, 3, 3)
    pred = torch.full((1, 1, 3, 3), 0.3)
    assert balanced_mse(pred, target).item() == pytest.approx(0.5 * 0.09, rel=1e-4)


def test_balanced_mse_mask() -> None:
    target = torch.tensor([1.0, 1.0, 0.0, 0.0])
    pred = torch.tensor([0.0, 1.0, 1.0, 0.0])
    mask = torch.tensor([False, True, False, True])
    assert balanced_mse(pred, target, mask=mask).item() == pytest.approx(0.0, abs=1e-6)
    assert balanced_mse(pred, target).item() == pytest.approx(0.5 * (0.5 + 0.5), rel=1e-4)


def test_masked_l1_hand_example() -> None:
    pred = torch.zeros(1, 2, 2, 2)
    target = torch.zeros(1, 2, 2, 2)
    target[0, 0, 0, 0], target[0, 1, 0, 0] = 1.0, -2.0  # |Δ| sum 3 at a car cell
    target[0, 0, 1, 1] = 4.0  # car cell, |Δ| 4
    target[0, 1, 0, 1] = 9.0  # not a car cell: ignored
    cars = torch.zeros(1, 1, 2, 2)
    cars[0, 0, 0, 0] = cars[0, 0, 1, 1] = 1.0
    assert masked_l1(pred, target, cars).item() == pytest.approx(3.5, rel=1e-5)
    valid = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    valid[0, 0, 1, 1] = False
    assert masked_l1(pred, target, cars, mask=valid).item() == pytest.approx(3.0, rel=1e-5)
    assert masked_l1(pred, target, torch.zeros_like(cars)).item() == 0.0


def test_masked_l1_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(B, 2, R, C\)"):
        masked_l1(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 4))


# ---------------------------------------------------------------------------- BEVLoss


def test_bevloss_learned_weights_formula_and_gradients() -> None:
    outputs, batch = _batch()
    loss_fn = BEVLoss(seg="focal", gamma=2.0)
    params = dict(loss_fn.named_parameters())
    assert sorted(params) == ["w_c", "w_o", "w_s"]
    assert all(p.item() == 0.0 and p.shape == () for p in params.values())
    with torch.no_grad():
        loss_fn.w_s.fill_(0.3)
        loss_fn.w_c.fill_(-0.2)
        loss_fn.w_o.fill_(0.7)
    out = loss_fn(outputs, batch)
    seg = focal_loss(outputs["seg"], batch["bev_seg"], gamma=2.0)
    ctr = balanced_mse(outputs["center"], batch["center"])
    off = masked_l1(outputs["offset"], batch["offset"], batch["bev_seg"])
    expected = (
        10 * math.exp(-0.3) * seg + 0.15 + 0.5 * math.exp(0.2) * ctr - 0.1 + 0.5 * math.exp(-0.7) * off + 0.35
    )
    assert out["loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    for key, ref in (("loss_seg", seg), ("loss_center", ctr), ("loss_offset", off)):
        assert out[key].item() == pytest.approx(ref.item(), rel=1e-6)
    assert out["w_s"].item() == pytest.approx(0.3) and not out["w_s"].requires_grad
    out["loss"].backward()
    # dL/dw_s = −10 e^(−w_s) SEG + ½
    assert loss_fn.w_s.grad.item() == pytest.approx((-10 * math.exp(-0.3) * seg + 0.5).item(), rel=1e-4)


def test_bevloss_fixed_weights() -> None:
    outputs, batch = _batch(seed=3)
    loss_fn = BEVLoss(learned_weights=False, seg_scale=5.0)
    assert list(loss_fn.parameters()) == []
    out = loss_fn(outputs, batch)
    expected = 5.0 * out["loss_seg"] + out["loss_center"] + out["loss_offset"]
    assert out["loss"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert out["w_s"].item() == 0.0


def test_bevloss_focal_gamma_zero_equals_bce() -> None:
    outputs, batch = _batch(seed=4)
    focal0 = BEVLoss(seg="focal", gamma=0)(outputs, batch)
    bce = BEVLoss(seg="bce")(outputs, batch)
    assert focal0["loss_seg"].item() == pytest.approx(bce["loss_seg"].item(), rel=1e-6)
    assert focal0["loss"].item() == pytest.approx(bce["loss"].item(), rel=1e-6)


def test_bevloss_dense_mask_masked_equals_unmasked() -> None:
    outputs, batch = _batch(seed=5)
    masked = BEVLoss(mask_loss_to_sampled_cells=True)(outputs, batch)
    unmasked = BEVLoss(mask_loss_to_sampled_cells=False)(outputs, batch)
    for key in ("loss", "loss_seg", "loss_center", "loss_offset"):
        assert masked[key].item() == pytest.approx(unmasked[key].item(), rel=1e-5)


def test_bevloss_partial_mask_ignores_unsampled_cells() -> None:
    outputs, batch = _batch(seed=6)
    mask = torch.zeros_like(outputs["mask"])
    mask[:, :, :6] = True  # only the front half was sampled
    outputs["mask"] = mask
    changed = {k: v.clone() for k, v in outputs.items()}
    unsampled = ~mask
    changed["seg"][unsampled] = 25.0
    changed["center"][unsampled] = 0.9
    changed["offset"][unsampled.expand_as(changed["offset"])] = -30.0

    clean = BEVLoss(mask_loss_to_sampled_cells=True)
    paper = BEVLoss(mask_loss_to_sampled_cells=False)
    a, b = clean(outputs, batch), clean(changed, batch)
    for key in ("loss", "loss_seg", "loss_center", "loss_offset"):
        assert a[key].item() == pytest.approx(b[key].item(), rel=1e-6)
    pa, pb = paper(outputs, batch), paper(changed, batch)
    for key in ("loss_seg", "loss_center", "loss_offset"):
        assert abs(pa[key].item() - pb[key].item()) > 1e-3
    # Clean equals the component losses restricted to the sampled cells.
    expected_seg = focal_loss(outputs["seg"], batch["bev_seg"], mask=mask)
    assert a["loss_seg"].item() == pytest.approx(expected_seg.item(), rel=1e-6)
    # Unsampled cells receive no gradient under clean.
    seg = outputs["seg"].clone().requires_grad_(True)
    clean({**outputs, "seg": seg}, batch)["loss"].backward()
    assert torch.all(seg.grad[unsampled] == 0) and torch.any(seg.grad[mask] != 0)


def test_bevloss_explicit_mask_applies_without_sampled_cell_masking() -> None:
    outputs, batch = _batch(seed=7)
    valid = torch.zeros_like(outputs["mask"])
    valid[..., :4] = True
    out = BEVLoss(mask_loss_to_sampled_cells=False)(outputs, batch, mask=valid)
    expected = focal_loss(outputs["seg"], batch["bev_seg"], mask=valid)
    assert out["loss_seg"].item() == pytest.approx(expected.item(), rel=1e-6)


def test_bevloss_without_mask_output_is_dense() -> None:
    outputs, batch = _batch(seed=8)
    with_mask = BEVLoss()(outputs, batch)
    del outputs["mask"]
    without = BEVLoss()(outputs, batch)
    assert with_mask["loss"].item() == pytest.approx(without["loss"].item(), rel=1e-6)


def test_bevloss_rejects_bad_config() -> None:
    with pytest.raises(ValueError, match=r"'bce', 'focal'"):
        BEVLoss(seg="dice")
    with pytest.raises(TypeError, match="compat"):  # named switches only, no mode string
        BEVLoss(compat="paper")
    with pytest.raises(ValueError, match="gamma"):
        BEVLoss(gamma=-1)


def test_bevloss_rejects_bad_inputs() -> None:
    outputs, batch = _batch()
    loss_fn = BEVLoss()
    with pytest.raises(KeyError, match="center"):
        loss_fn(outputs, {k: v for k, v in batch.items() if k != "center"})
    with pytest.raises(KeyError, match="offset"):
        loss_fn({k: v for k, v in outputs.items() if k != "offset"}, batch)
    with pytest.raises(ValueError, match="offset"):
        loss_fn({**outputs, "offset": outputs["offset"][:, :1]}, batch)
    with pytest.raises(ValueError, match="mask"):
        loss_fn({**outputs, "mask": outputs["mask"][..., :5]}, batch)


def test_bevloss_from_hydra_node() -> None:
    cfg = {"_target_": "bev360.losses.BEVLoss", "seg": "focal", "gamma": 0, "alpha": 1.0}
    cfg["mask_loss_to_sampled_cells"] = False
    loss_fn = instantiate(cfg)
    assert isinstance(loss_fn, BEVLoss) and loss_fn.gamma == 0.0 and not loss_fn.mask_loss_to_sampled_cells
    outputs, batch = _batch(seed=9)
    expected = F.binary_cross_entropy_with_logits(outputs["seg"], batch["bev_seg"])
    assert loss_fn(outputs, batch)["loss_seg"].item() == pytest.approx(expected.item(), rel=1e-6)
