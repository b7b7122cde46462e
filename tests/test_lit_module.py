"""BEVLitModule: logged keys, optimizer/scheduler completion, the reference's gradient quirks, checkpoint contents."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from bev360.geometry import BEVGrid
from bev360.lit_module import CONFIG_KEY, BEVLitModule
from bev360.losses import BEVLoss
from bev360.metrics import eff_score
from bev360.models.backbones import Backbone
from bev360.models.samplers import DenseSampler

GRID = BEVGrid(rows=40, cols=40, resolution=2.5)
IMAGE = (64, 128)


class RandomFrames(Dataset):
    """Fixed random frames with a few vehicle cells, on the 40 × 40 grid."""

    def __init__(self, n: int, seed: int = 0, rows: int = 40) -> None:
        g = torch.Generator().manual_seed(seed)
        self.images = torch.rand(n, 3, *IMAGE, generator=g)
        self.seg = (torch.rand(n, 1, rows, rows, generator=g) > 0.9).float()
        self.center = torch.rand(n, 1, rows, rows, generator=g) * self.seg
        self.offset = torch.randn(n, 2, rows, rows, generator=g) * self.seg

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict:
        return {
            "image": self.images[i],
            "bev_seg": self.seg[i],
            "center": self.center[i],
            "offset": self.offset[i],
        }


#: The switches conf/compat/paper.yaml sets for the module, the backbone and the loss (the dense sampler's flips
#: stay off: the gradient tests need identical gradients for identical batches).
PAPER_MODULE = {
    "zero_grad": False,
    "divide_accumulated_loss": False,
    "double_count_last_batch": True,
    "scheduler_extra_steps": 100,
}
PAPER_BACKBONE = {"normalize": "reference", "reference_batchnorm": True}
PAPER_LOSS = {"mask_loss_to_sampled_cells": False}


def make_module(paper: bool = False, optimizer=None, scheduler="onecycle", **kwargs) -> BEVLitModule:
    """A small dense module; ``paper`` turns on every switch of compat=paper, ``kwargs`` set module switches."""
    optimizer = optimizer or functools.partial(torch.optim.AdamW, lr=1e-3)
    if scheduler == "onecycle":
        scheduler = functools.partial(
            torch.optim.lr_scheduler.OneCycleLR, max_lr=1e-3, anneal_strategy="linear"
        )
    sampler = functools.partial(DenseSampler, bev_flips=False)
    return BEVLitModule(
        backbone=Backbone("resnet18", **(PAPER_BACKBONE if paper else {})),
        sampler=sampler,
        loss=BEVLoss(**(PAPER_LOSS if paper else {})),
        optimizer=optimizer,
        scheduler=scheduler,
        grid=GRID,
        **{**(PAPER_MODULE if paper else {}), **kwargs},
    )


def make_trainer(tmp_path: Path, **kwargs) -> L.Trainer:
    defaults = {
        "accelerator": "cpu",
        "devices": 1,
        "logger": False,
        "enable_checkpointing": False,
        "enable_progress_bar": False,
        "enable_model_summary": False,
        "num_sanity_val_steps": 0,
        "default_root_dir": tmp_path,
    }
    return L.Trainer(**{**defaults, **kwargs})


def loader(n: int = 4, batch_size: int = 2, seed: int = 0) -> DataLoader:
    return DataLoader(RandomFrames(n, seed), batch_size=batch_size, shuffle=False)


def test_fit_logs_the_contract_keys_and_optimises_the_loss_weights(tmp_path: Path) -> None:
    module = make_module()
    trainer = make_trainer(tmp_path, max_epochs=1, log_every_n_steps=1)
    trainer.fit(module, train_dataloaders=loader(), val_dataloaders=loader(2, seed=1))
    metrics = trainer.callback_metrics
    for key in ("train/loss", "train/loss_seg", "train/loss_center", "train/loss_offset"):
        assert key in metrics and math.isfinite(float(metrics[key]))
    for r in (100, 50, 20):
        assert 0.0 <= float(metrics[f"val/iou_{r}"]) <= 1.0
        assert float(metrics[f"val/iou_{r}_best"]) == pytest.approx(float(metrics[f"val/iou_{r}"]))
    params_m = sum(p.numel() for p in module.net.parameters()) / 1e6
    assert float(metrics["model/params_m"]) == pytest.approx(params_m)
    assert float(metrics["val/eff_score"]) == pytest.approx(
        eff_score(float(metrics["val/iou_100"]), params_m), rel=1e-5
    )
    # The three learned loss weights are in the optimizer and moved away from 0.
    optimizer = trainer.optimizers[0]
    in_opt = {id(p) for group in optimizer.param_groups for p in group["params"]}
    for name in ("w_s", "w_c", "w_o"):
        w = getattr(module.loss, name)
        assert id(w) in in_opt
        assert float(w.detach()) != 0.0


class _LoggedAfterValidation(L.Callback):
    """Keeps a copy of the logged IoUs and their bests after each validation epoch."""

    def __init__(self) -> None:
        self.epochs: list[dict[str, float]] = []

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        logged = trainer.callback_metrics
        self.epochs.append({k: float(v) for k, v in logged.items() if k.startswith("val/iou_")})


def test_the_best_iou_keeps_the_best_epoch_per_range_when_a_later_epoch_is_worse(tmp_path: Path) -> None:
    """Three validation epochs with scripted IoUs: epoch 1 is worse than epoch 0 at 100 and 20 m, better at 50 m;
    each `val/iou_*_best` is the running maximum of its own range, not the last value or another range's."""
    module = make_module()
    scripted = iter(
        [
            {"iou_100": 0.60, "iou_50": 0.30, "iou_20": 0.50},
            {"iou_100": 0.20, "iou_50": 0.45, "iou_20": 0.10},
            {"iou_100": 0.40, "iou_50": 0.05, "iou_20": 0.70},
        ]
    )
    # the metric's figures are injected; everything from them to the logged bests is the module's own code
    module.val_iou.compute = lambda: {k: torch.tensor(v) for k, v in next(scripted).items()}
    seen = _LoggedAfterValidation()
    trainer = make_trainer(tmp_path, max_epochs=3, limit_train_batches=1, callbacks=[seen])
    trainer.fit(module, train_dataloaders=loader(2), val_dataloaders=loader(2, seed=1))
    assert [e["val/iou_100"] for e in seen.epochs] == pytest.approx([0.60, 0.20, 0.40])
    assert [e["val/iou_100_best"] for e in seen.epochs] == pytest.approx([0.60, 0.60, 0.60])
    assert [e["val/iou_50_best"] for e in seen.epochs] == pytest.approx([0.30, 0.45, 0.45])
    assert [e["val/iou_20_best"] for e in seen.epochs] == pytest.approx([0.50, 0.50, 0.70])
    # the bests live in a persistent buffer, so a resumed run goes on from them
    assert module.val_best.tolist() == pytest.approx([0.60, 0.45, 0.70])
    assert "val_best" in module.state_dict()


@pytest.mark.parametrize(
    ("switches", "extra"), [({}, 0), ({"paper": True}, 100), ({"scheduler_extra_steps": 7}, 7)]
)
def test_onecycle_length_comes_from_the_trainer(tmp_path: Path, switches: dict, extra: int) -> None:
    # docs/reference.md#quirk-onecycle-extra-steps
    module = make_module(**switches)
    trainer = make_trainer(tmp_path, max_steps=3, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=loader(8))
    scheduler = trainer.lr_scheduler_configs[0]
    assert scheduler.interval == "step"
    assert scheduler.scheduler.total_steps == 3 + extra
    assert scheduler.scheduler.last_epoch == 3  # stepped once per optimizer step


def test_explicit_total_steps_is_kept(tmp_path: Path) -> None:
    scheduler = functools.partial(torch.optim.lr_scheduler.OneCycleLR, max_lr=1e-3, total_steps=50)
    module = make_module(scheduler=scheduler)
    trainer = make_trainer(tmp_path, max_steps=2, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=loader())
    assert trainer.lr_scheduler_configs[0].scheduler.total_steps == 50


def test_no_scheduler_means_a_constant_lr(tmp_path: Path) -> None:
    module = make_module(scheduler=None)
    trainer = make_trainer(tmp_path, max_steps=2, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=loader())
    assert trainer.lr_scheduler_configs == [] and trainer.optimizers[0].param_groups[0]["lr"] == 1e-3


@pytest.fixture(scope="module")
def final_grad(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., torch.Tensor]:
    """final_grad(switches, max_steps, accumulate) → ``_final_grad``'s gradient, each combination fitted once per
    module: the fit is deterministic (seeded, lr 0), and both gradient tests need the single-step g of each
    switch set."""
    root = tmp_path_factory.mktemp("final_grad")
    fitted: dict[tuple, torch.Tensor] = {}

    def get(switches: dict, max_steps: int, accumulate: int) -> torch.Tensor:
        key = (tuple(sorted(switches.items())), max_steps, accumulate)
        if key not in fitted:
            fitted[key] = _final_grad(root / str(len(fitted)), switches, max_steps, accumulate)
        return fitted[key].clone()

    return get


def _final_grad(tmp_path: Path, switches: dict, max_steps: int, accumulate: int) -> torch.Tensor:
    torch.manual_seed(0)
    # lr 0: the weights never change, so every micro-batch of the same frames gives the same gradient g.
    module = make_module(optimizer=functools.partial(torch.optim.SGD, lr=0.0), scheduler=None, **switches)
    same = DataLoader(RandomFrames(1), batch_size=1)
    frames = DataLoader(torch.utils.data.ConcatDataset([same.dataset] * 8), batch_size=1)
    trainer = make_trainer(
        tmp_path, max_steps=max_steps, accumulate_grad_batches=accumulate, limit_val_batches=0
    )
    trainer.fit(module, train_dataloaders=frames)
    return module.net.sampler.heads.heads["seg"][-1].bias.grad.clone()


# Each switch alone and the whole compat=paper set (which also normalises differently, so each set has its own g).
@pytest.mark.parametrize(
    ("switches", "factor"),
    [({}, 1), ({"zero_grad": False}, 3), ({"divide_accumulated_loss": False}, 1), ({"paper": True}, 3)],
)
def test_never_zeroed_gradients_persist_across_steps(final_grad, switches: dict, factor: int) -> None:
    g = final_grad(switches, max_steps=1, accumulate=1)
    assert g.abs().sum() > 0
    after_3 = final_grad(switches, max_steps=3, accumulate=1)
    # zeroed before each step: g; never zeroed: g + g + g (docs/reference.md#quirk-gradients-never-zeroed)
    torch.testing.assert_close(after_3, factor * g)


@pytest.mark.parametrize(
    ("switches", "factor"),
    [({}, 1), ({"divide_accumulated_loss": False}, 2), ({"zero_grad": False}, 1), ({"paper": True}, 2)],
)
def test_undivided_accumulation_sums_instead_of_averaging(final_grad, switches: dict, factor: int) -> None:
    g = final_grad(switches, max_steps=1, accumulate=1)
    accumulated = final_grad(switches, max_steps=1, accumulate=2)
    # divided: the mean of two equal micro-batch gradients; undivided: their sum
    # (docs/reference.md#quirk-accumulated-loss-not-divided)
    torch.testing.assert_close(accumulated, factor * g)


def test_double_counting_follows_its_switch_alone() -> None:
    # docs/reference.md#quirk-last-batch-counted-twice
    assert not make_module().val_iou.double_count_last
    module = make_module(double_count_last_batch=True)
    assert module.val_iou.double_count_last and module.test_iou.double_count_last
    assert module.hparams.zero_grad and module.hparams.divide_accumulated_loss


def test_targets_on_another_grid_are_refused(tmp_path: Path) -> None:
    module = make_module()
    batch = RandomFrames(1, rows=200)[0]
    batch = {k: v.unsqueeze(0) for k, v in batch.items()}
    with pytest.raises(ValueError, match="grid.rows"):
        module.training_step(batch, 0)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(TypeError, match="compat"):  # named switches only, no mode string
        make_module(compat="paper")
    with pytest.raises(ValueError, match="scheduler_interval"):
        make_module(scheduler_interval="batch")
    with pytest.raises(ValueError, match="viz_every_n_val_steps"):
        make_module(viz_every_n_val_steps=-1)


def test_validation_returns_pictures_every_n_steps(tmp_path: Path) -> None:
    module = make_module(viz_every_n_val_steps=2)
    trainer = make_trainer(tmp_path, limit_val_batches=3)
    returned = []

    class Collect(L.Callback):
        def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
            returned.append(outputs)

    trainer.callbacks.append(Collect())
    trainer.validate(module, dataloaders=loader(6, batch_size=2))
    assert [o is not None for o in returned] == [True, False, True]
    viz = returned[0]["viz"]
    assert viz["image"].shape == (3, *IMAGE) and viz["target"].shape == viz["logits"].shape == (40, 40)


def test_checkpoint_holds_the_run_config_and_loads_weights_only(tmp_path: Path) -> None:
    module = make_module()
    module.run_config = {"compat": {"name": "clean"}, "seed": 0}
    trainer = make_trainer(tmp_path, max_steps=1, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=loader(2))
    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    assert ckpt[CONFIG_KEY] == module.run_config
    hparams = ckpt["hyper_parameters"]
    assert hparams["zero_grad"] is True and hparams["scheduler_extra_steps"] == 0 and "compat" not in hparams
    fresh = make_module()
    fresh.load_state_dict(ckpt["state_dict"])
    for (name, a), b in zip(module.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name


def test_channels_last_keeps_the_prediction(tmp_path: Path) -> None:
    torch.manual_seed(0)
    a = make_module(channels_last=True).eval()
    b = make_module(channels_last=False).eval()
    b.load_state_dict(a.state_dict())
    x = torch.rand(1, 3, *IMAGE)
    with torch.no_grad():
        torch.testing.assert_close(a(x)["seg"], b(x)["seg"], rtol=1e-4, atol=1e-4)


def test_never_zeroed_gradients_travel_in_checkpoints(tmp_path: Path) -> None:
    module = make_module(zero_grad=False, scheduler=None)
    trainer = make_trainer(tmp_path, max_steps=1, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=loader(2))
    path = tmp_path / "paper.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    resumed = make_module(zero_grad=False, scheduler=None)
    resumed.load_state_dict(ckpt["state_dict"])
    resumed.on_load_checkpoint(ckpt)
    resumed.on_train_start()  # where a resumed fit puts them back, after Lightning's zero_grad
    grads = {n: p.grad for n, p in module.named_parameters() if p.grad is not None}
    assert grads
    for name, p in resumed.named_parameters():
        if name in grads:
            assert torch.equal(p.grad, grads[name]), name


def test_one_cycle_too_short_warmup_is_a_clear_error(tmp_path: Path) -> None:
    # 20 steps × pct_start 0.05 = a one-step warm-up, which torch's OneCycleLR divides by zero on.
    scheduler = functools.partial(torch.optim.lr_scheduler.OneCycleLR, max_lr=1e-3, pct_start=0.05)
    module = make_module(scheduler=scheduler)
    trainer = make_trainer(tmp_path, max_steps=20, limit_val_batches=0)
    with pytest.raises(ValueError, match="pct_start"):
        trainer.fit(module, train_dataloaders=loader())
