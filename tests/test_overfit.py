"""Training learns: ``debug=overfit`` on one batch of the tiny dataset lowers the loss by a clear factor and lifts
the IoU on that batch from about 0 to a clearly positive value."""

from __future__ import annotations

from typing import Any

import lightning as L
import pytest
import torch
from hydra.utils import instantiate

from bev360.metrics import RangeIoU
from bev360.runs import seed_run

#: Steps of the fit (one batch, so one step per epoch): a few dozen.
STEPS = 40
OVERFIT = [
    "debug=overfit",
    f"trainer.max_epochs={STEPS}",
    # the IoU is measured on the training batch itself, below; Lightning's overfit validation reads the first
    # batch of the held-out split, so it is left out
    f"trainer.check_val_every_n_epoch={STEPS + 1}",
    "trainer.enable_progress_bar=false",
    "model.optimizer.lr=3e-3",
    # BCE with positives weighted ×10: on one frame, vehicles are ~2 % of the 40 × 40 cells, and the focal loss
    # first learns to predict no cell at all (its loss falls, its IoU goes to 0) for more steps than a test affords
    "loss=bce",
    "+model.loss.pos_weight=10",
    "model.viz_every_n_val_steps=0",
]


class StepLosses(L.Callback):
    """The total and segmentation loss of every training step."""

    def __init__(self) -> None:
        self.loss: list[float] = []
        self.seg: list[float] = []

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: Any, outputs: Any, batch: Any, idx: int
    ) -> None:
        self.loss.append(float(outputs["loss"]))
        self.seg.append(float(trainer.callback_metrics["train/loss_seg"]))


def _iou_100(model: Any, batch: dict[str, Any]) -> float:
    """IoU at 100 m of the model (eval mode) on one batch."""
    metric = RangeIoU(grid=model.grid)
    with torch.no_grad():
        metric.update(model.eval()(batch["image"])["seg"].float(), batch["bev_seg"])
    model.train()
    return float(metric.compute()["iou_100"])


@pytest.mark.slow
def test_one_batch_is_overfit(compose_fast):
    cfg = compose_fast(OVERFIT)
    assert cfg.trainer.overfit_batches == 1 and not cfg.data.shuffle_train
    seed_run(cfg.seed)
    model = instantiate(cfg.model)
    datamodule = instantiate(cfg.data)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))  # the batch Lightning overfits: the first, unshuffled
    assert float(batch["bev_seg"].sum()) > 0  # vehicles to find
    before = _iou_100(model, batch)

    losses = StepLosses()
    trainer = instantiate(cfg.trainer, callbacks=[losses], logger=False, enable_checkpointing=False)
    trainer.fit(model, datamodule=datamodule)

    assert trainer.global_step == STEPS and len(losses.seg) == STEPS
    after = _iou_100(model, batch)
    print(
        f"overfit: loss_seg {losses.seg[0]:.4f} -> {losses.seg[-1]:.4f}, IoU_100 {before:.4f} -> {after:.4f}"
    )
    # the segmentation loss (positive; the total can go below 0 through the learned weights) falls ≥ 4× (5.1× on
    # the machine that wrote this: 0.808 → 0.157)
    assert losses.seg[-1] * 4 <= losses.seg[0], (losses.seg, before, after)
    assert losses.loss[-1] < losses.loss[0], losses.loss
    # IoU_100 on that batch: 0.012 → 0.32 there
    assert before < 0.05 and after > 0.2, (before, after, losses.seg)
