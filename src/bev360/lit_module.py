"""BEVLitModule: trains and evaluates a BEVNet with BEVLoss and RangeIoU under Lightning.

Facts: docs/reference.md (#training-hyper-parameters: optimisation; #quirk-gradients-never-zeroed,
#quirk-accumulated-loss-not-divided, #quirk-onecycle-extra-steps and #quirk-last-batch-counted-twice: the
reference quirks this module switches; #optimizer-and-scheduler-partials; #range-iou-wiring).
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn
from torchmetrics import MeanMetric

from bev360.callbacks import apply_float32_matmul_precision, offset_rng_by_rank, relax_determinism
from bev360.geometry import REFERENCE_RANGES_M, BEVGrid, DualFisheyeCamera
from bev360.guards import (
    NonFiniteTrainingError,
    StepGuard,
    assert_finite_checkpoint,
    configured_lr,
    finite_or_raise,
    likely_causes,
)
from bev360.metrics import RangeIoU, count_parameters, eff_score
from bev360.models.net import BEVNet
from bev360.models.norms import InstanceNorm2d
from bev360.registry import check_stored_config, written_by

#: Config key whose checkpoint entry holds the resolved run config (a plain dict). Beside it, at the checkpoint's
#: top level, ``bev360_version`` and ``bev360_record_schema`` record what wrote it (``bev360.registry.written_by``).
CONFIG_KEY = "bev360_config"
_PERSISTENT_GRADS_KEY = "bev360_persistent_grads"
_STEP_GUARD_KEY = "bev360_step_guard"
#: Checkpoint entries that must hold finite tensors only (``on_save_checkpoint`` refuses to write others).
_FINITE_KEYS = ("state_dict", "optimizer_states", _PERSISTENT_GRADS_KEY)


class BEVLitModule(L.LightningModule):
    """Lightning wrapper of BEVNet: steps, losses, range IoU, optimizer and scheduler from Hydra partials.

    Args:
        backbone: a ``bev360.models.backbones.Backbone`` (or compatible module).
        sampler: a sampler partial completed by BEVNet with ``in_channels``, ``grid``, ``camera``.
        loss: a ``bev360.losses.BEVLoss``; its learned weights are optimised with the network.
        optimizer: partial completed with ``params=``.
        scheduler: partial completed with ``optimizer=`` (and ``total_steps=`` when it takes one and none is set),
            or None.
        grid, camera: the BEV grid of targets and metrics, and the camera (defaults: the reference ones).
        neck: neck partial, or None for the sampler's default neck.
        zero_grad: zero gradients before each accumulation window; False keeps them, as the reference
            (docs/reference.md#quirk-gradients-never-zeroed; the kept gradients travel in checkpoints).
        divide_accumulated_loss: Lightning's division of the loss by ``accumulate_grad_batches``; False sums the
            micro-batch gradients, as the reference (#quirk-accumulated-loss-not-divided).
        double_count_last_batch: RangeIoU counts the last evaluation batch twice, as the reference
            (#quirk-last-batch-counted-twice).
        ranges_m: square sides in metres of the IoU crops.
        viz_every_n_val_steps: every N-th validation step returns a BEV picture for ``BEVPictureLogger``
            (0: never); counted over all validation steps of the run.
        channels_last: NHWC memory format for the network and its input (faster convolutions on CPU and GPU).
        scheduler_interval: "step" or "epoch".
        scheduler_extra_steps: added to the derived OneCycle ``total_steps`` (the reference: 100,
            #quirk-onecycle-extra-steps).
        lattice_stride: the sampler works on ``grid`` coarsened by this whole factor (``BEVGrid.coarsened``); its
            outputs are upsampled back to ``grid``, so targets and IoUs stay on ``grid``. 1 → ``grid`` itself.
            Relative to ``grid``, so it holds for any grid (e.g. the smaller one of ``debug=smoke``).
        lattice_heights: the heights of the sampler's pillars; None → ``grid.heights``.
        fast_instance_norm: every ``bev360.models.norms.InstanceNorm2d`` of the network keeps a channels_last CPU
            input channels_last through ``F.group_norm`` (faster on CPU; agrees to ~2e-5, so it is off by default
            to keep the published figures reproducible).
        max_consecutive_skipped_steps: an optimizer step whose loss (any micro-batch) or gradient is NaN/inf is
            skipped and counted (``train/skipped_steps``); this many skipped steps in a row stop the run with
            ``bev360.guards.NonFiniteTrainingError``.
    """

    val_best: Tensor

    def __init__(
        self,
        backbone: nn.Module,
        sampler: Callable[..., nn.Module],
        loss: nn.Module,
        optimizer: Callable[..., torch.optim.Optimizer],
        scheduler: Callable[..., Any] | None = None,
        grid: BEVGrid | None = None,
        camera: DualFisheyeCamera | None = None,
        neck: Callable[..., nn.Module] | None = None,
        zero_grad: bool = True,
        divide_accumulated_loss: bool = True,
        double_count_last_batch: bool = False,
        ranges_m: Sequence[float] = REFERENCE_RANGES_M,
        viz_every_n_val_steps: int = 50,
        channels_last: bool = True,
        scheduler_interval: str = "step",
        scheduler_extra_steps: int = 0,
        lattice_stride: int = 1,
        lattice_heights: Sequence[float] | None = None,
        fast_instance_norm: bool = False,
        max_consecutive_skipped_steps: int = 3,
    ) -> None:
        super().__init__()
        if scheduler_interval not in ("step", "epoch"):
            raise ValueError(
                f"BEVLitModule scheduler_interval={scheduler_interval!r}: set model.scheduler_interval to step or epoch"
            )
        if int(viz_every_n_val_steps) < 0:
            raise ValueError(
                f"model.viz_every_n_val_steps must be >= 0 (0 disables), got {viz_every_n_val_steps}"
            )
        if not callable(optimizer):
            raise TypeError(
                "model.optimizer must be a `_partial_: true` optimizer node (a callable), got a value"
            )
        if isinstance(max_consecutive_skipped_steps, bool) or int(max_consecutive_skipped_steps) < 1:
            raise ValueError(
                "model.max_consecutive_skipped_steps must be an integer >= 1 (skipped non-finite steps in a row "
                f"before the run stops), got {max_consecutive_skipped_steps!r}"
            )
        grid = grid if grid is not None else BEVGrid()
        camera = camera if camera is not None else DualFisheyeCamera()
        lattice = grid.coarsened(lattice_stride, lattice_heights)
        ranges = tuple(float(r) for r in ranges_m)
        # Only plain values: checkpoints then load with torch.load(weights_only=True).
        self.save_hyperparameters(
            {
                "zero_grad": bool(zero_grad),
                "divide_accumulated_loss": bool(divide_accumulated_loss),
                "double_count_last_batch": bool(double_count_last_batch),
                "ranges_m": list(ranges),
                "viz_every_n_val_steps": int(viz_every_n_val_steps),
                "channels_last": bool(channels_last),
                "scheduler_interval": scheduler_interval,
                "scheduler_extra_steps": int(scheduler_extra_steps),
                "fast_instance_norm": bool(fast_instance_norm),
                "max_consecutive_skipped_steps": int(max_consecutive_skipped_steps),
            },
            logger=False,
        )
        self.grid = grid
        self.net = self._build_net(backbone, sampler, neck, lattice, camera, grid)
        if channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        for module in self.net.modules():
            if isinstance(module, InstanceNorm2d):
                module.channels_last_fast_path = bool(fast_instance_norm)
        self.loss = loss
        self._optimizer_factory = optimizer
        self._scheduler_factory = scheduler
        double = bool(double_count_last_batch)
        self.val_iou = RangeIoU(ranges, grid=grid, double_count_last=double)
        self.test_iou = RangeIoU(ranges, grid=grid, double_count_last=double)
        self.iou_names = self.val_iou.names
        # Persistent, so bests survive a resume; -1 means "no validation epoch yet".
        self.register_buffer("val_best", torch.full((len(ranges),), -1.0))
        # The deployed network only: the loss's learned weights are not part of the model
        # (docs/reference.md#efficiency-score).
        self.params_m = count_parameters(self.net) / 1e6
        #: Resolved run config (plain dict) stored in every checkpoint; set by bev360.train.
        self.run_config: dict | None = None
        self._val_steps_seen = 0
        self._pending_grads: dict[str, Tensor] | None = None
        self._step_guard = StepGuard(limit=int(max_consecutive_skipped_steps))
        self._non_finite_frames: str | None = None

    def _build_net(
        self,
        backbone: nn.Module,
        sampler: Callable[..., nn.Module],
        neck: Callable[..., nn.Module] | None,
        lattice: BEVGrid,
        camera: DualFisheyeCamera,
        grid: BEVGrid,
    ) -> nn.Module:
        """The network this module trains (a BEVNet); a subclass with another input builds its own here
        (``bev360.distill.LidarTeacherModule``)."""
        return BEVNet(
            backbone=backbone, sampler=sampler, neck=neck, grid=lattice, camera=camera, out_grid=grid
        )

    # ------------------------------------------------------------------ set-up
    def setup(self, stage: str) -> None:
        """Before each stage (and a resume's restore): warn-only determinism, loss means; fit: TF32, rank streams."""
        # Trainer(deterministic=True) makes torch raise on ops without a deterministic kernel, which on CUDA
        # includes grid_sample and bilinear interpolate backward: warn-only keeps every deterministic kernel.
        relax_determinism()
        for split in ("val", "test"):
            self._loss_mean(split)  # before the strategy moves the module to its device
        if stage != "fit":
            return
        config = self.run_config or {}
        apply_float32_matmul_precision(config.get("float32_matmul_precision"))
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1:
            # Weights are already built (identical on every rank); from here each rank draws its own flips and
            # pillars. The checkpoint's per-rank states, restored after this hook, take over on a resume.
            offset_rng_by_rank(trainer.global_rank)

    def _loss_mean(self, stage: str) -> MeanMetric:
        """The running frame-weighted mean of the ``stage`` ("val"/"test") loss, created on first use."""
        # Lightning's own sync_dist mean divides the all-reduced batch count by the world size in integers, so
        # ranks with unequal batch counts (the unpadded held-out split) would get a wrong mean; MeanMetric sums
        # its states across processes. Built here, not in __init__, so checkpoints keep their keys (its states
        # are not persistent anyway) and the parameter list stays.
        name = f"_{stage}_loss_mean"
        if name not in self._modules:
            self.add_module(name, MeanMetric().to(self.device))
        mean = self._modules[name]
        assert isinstance(mean, MeanMetric)
        return mean

    # ------------------------------------------------------------------ forward
    def forward(self, image: Tensor) -> dict[str, Tensor]:
        """(B, 3, H, W) in [0, 1] → dict(seg, center, offset, mask) on the BEV grid."""
        if self.hparams["channels_last"]:
            image = image.contiguous(memory_format=torch.channels_last)
        return self.net(image)

    def _check_batch(self, batch: Mapping[str, Any]) -> None:
        for key in ("image", "bev_seg", "center", "offset"):
            if key not in batch:
                raise KeyError(
                    f"batch lacks {key!r}: the data module must yield image, bev_seg, center, offset"
                )
        got = tuple(batch["bev_seg"].shape[-2:])
        if got != self.grid.shape:
            raise ValueError(
                f"targets are {got[0]}×{got[1]} but the model grid is {self.grid.rows}×{self.grid.cols}: "
                "set grid.rows/grid.cols/grid.resolution to match the dataset's BEV targets"
            )

    def _forward_batch(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """The network's outputs for a batch: the image through ``forward`` (a LiDAR model reads its points)."""
        return self(batch["image"])

    def _shared_step(self, batch: Mapping[str, Any]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        self._check_batch(batch)
        out = self._forward_batch(batch)
        losses = self.loss(out, batch)
        return out, losses

    def _training_losses(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """The loss terms of a training micro-batch (``loss`` is back-propagated); distillation adds its own
        (``bev360.distill.DistillModule``)."""
        return self._shared_step(batch)[1]

    # ------------------------------------------------------------------ training
    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        """One micro-batch: forward, BEVLoss, log the terms; returns the loss to back-propagate."""
        losses = self._training_losses(batch)
        bs = batch["image"].shape[0]
        self.log("train/loss", losses["loss"], prog_bar=True, batch_size=bs)
        for key in ("loss_seg", "loss_center", "loss_offset", "w_s", "w_c", "w_o"):
            if key in losses:
                self.log(f"train/{key}", losses[key], batch_size=bs)
        loss = losses["loss"]
        self._step_guard.observe_loss(loss)
        accumulate = self.trainer.accumulate_grad_batches if self._trainer is not None else 1
        if not self.hparams["divide_accumulated_loss"] and accumulate > 1:
            # Lightning divides by accumulate_grad_batches; the reference sums micro-batch gradients
            # (docs/reference.md#quirk-accumulated-loss-not-divided).
            loss = loss * accumulate
        return loss

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        """At an accumulation window's first micro-batch: copy what a skipped step must put back."""
        if not self._step_guard.window_started():
            self._step_guard.begin_window(self, keep_grads=not self.hparams["zero_grad"])

    def optimizer_step(
        self,
        epoch: int,
        batch_idx: int,
        optimizer: Any,
        optimizer_closure: Callable[[], Any] | None = None,
    ) -> None:
        """Run the closure, then step only when every rank saw a finite loss and finite gradients.

        A non-finite window is skipped: no update, buffers (batch-norm statistics) and kept gradients as before the
        window, the count logged as ``train/skipped_steps``; the global step and the LR schedule still advance.
        Under a GradScaler (fp16) the scaler itself skips steps with inf gradients (and lowers its scale), so only
        the loss is checked here and the scaler's skips are not counted (their buffers are put back too).
        """
        guard = self._step_guard
        loss = optimizer_closure() if optimizer_closure is not None else None
        scaler = getattr(self.trainer.precision_plugin, "scaler", None)
        finite = guard.window_finite(self, check_grads=scaler is None)
        # DDP: gradients are already averaged, but a loss is per rank; one rank stepping alone would desynchronise
        # the replicas, so every rank takes the all-reduced decision.
        finite = self.trainer.strategy.reduce_boolean_decision(finite, all=True)
        lr = configured_lr(self._optimizer_factory, optimizer)
        precision = str(self.trainer.precision)
        if finite:
            scale = scaler.get_scale() if scaler is not None else None
            optimizer.step(closure=lambda: loss)
            if scaler is not None and scaler.get_scale() < scale:
                # the scaler found inf/NaN gradients, skipped the update and lowered its scale: its own skip,
                # not counted, but the window's batch-norm statistics are put back all the same
                guard.restore(self)
            else:
                guard.end_window()
                guard.step_taken()
                finite_or_raise(self, self.global_step, lr, precision)
        else:
            guard.restore(self)
            guard.step_skipped()
        self.log("train/skipped_steps", float(guard.skipped), on_step=True, on_epoch=False)
        if guard.exhausted:
            raise guard.error(self.global_step, lr, precision)

    def optimizer_zero_grad(self, epoch: int, batch_idx: int, optimizer: torch.optim.Optimizer) -> None:
        """Zero gradients before each accumulation window, unless ``zero_grad`` is False."""
        if not self.hparams["zero_grad"]:
            # The reference never zeroes: clipped gradients persist and add up across steps
            # (docs/reference.md#quirk-gradients-never-zeroed).
            return
        super().optimizer_zero_grad(epoch, batch_idx, optimizer)

    # ------------------------------------------------------------------ evaluation
    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any] | None:
        """Loss and IoU statistics of one batch; every N-th step also the tensors of a BEV picture."""
        out, losses = self._shared_step(batch)
        self._note_non_finite_loss(losses["loss"], batch)
        bs = batch["image"].shape[0]
        # A frame-weighted mean synced as sums (see _loss_mean), logged as a Metric: computed and reset per epoch.
        mean = self._loss_mean("val")
        mean.update(losses["loss"].detach().float(), weight=bs)
        self.log("val/loss", mean, on_epoch=True, batch_size=bs)
        self.val_iou.update(out["seg"].float(), batch["bev_seg"])
        every = self.hparams["viz_every_n_val_steps"]
        due = every > 0 and not self.trainer.sanity_checking and self._val_steps_seen % every == 0
        if not self.trainer.sanity_checking:
            self._val_steps_seen += 1
        if due:
            return {"viz": _picture_tensors(batch, out)}
        return None

    def _note_non_finite_loss(self, loss: Tensor, batch: Mapping[str, Any]) -> None:
        """Remember the frames of the first evaluation batch whose loss is NaN/inf (raised at the epoch's end)."""
        if self._non_finite_frames is not None or bool(torch.isfinite(loss.detach()).all()):
            return
        stems = batch.get("stem")
        self._non_finite_frames = ", ".join(str(s) for s in stems) if isinstance(stems, Sequence) else "?"

    def _raise_if_non_finite(self, stage: str) -> None:
        """At an evaluation epoch's end: raise ``NonFiniteTrainingError`` on every rank if any rank saw a NaN/inf loss.

        A NaN logit is no prediction (RangeIoU would count it as "no vehicle"), so no IoU is reported and no
        checkpoint written. Decided at the epoch's end, once per rank: held-out frames are not padded, so ranks run
        unequal numbers of evaluation steps and a per-step collective would hang.
        """
        frames, self._non_finite_frames = self._non_finite_frames, None
        trainer = self._trainer
        bad = frames is not None
        if trainer is not None:
            bad = trainer.strategy.reduce_boolean_decision(bad, all=False)
        if not bad:
            return
        where = f"on frames [{frames}]" if frames is not None else "on another process's frames"
        precision = str(trainer.precision) if trainer is not None else None
        raise NonFiniteTrainingError(
            f"the {stage} loss is non-finite (NaN/inf) at global step {self.global_step} {where}: the weights or "
            "these frames give non-finite outputs. "
            + likely_causes(configured_lr(self._optimizer_factory, None), precision)
        )

    def on_validation_epoch_end(self) -> None:
        """Log dataset-level IoUs, their bests, the efficiency score and the parameter count."""
        self._raise_if_non_finite("validation")
        ious = self.val_iou.compute()  # synced across processes by torchmetrics
        self.val_iou.reset()
        if self.trainer.sanity_checking:
            return
        values = torch.stack([ious[name].float() for name in self.iou_names]).to(self.val_best)
        self.val_best.copy_(torch.maximum(self.val_best, values))
        metrics = {f"val/{name}": float(v) for name, v in zip(self.iou_names, values)}
        metrics.update({f"val/{name}_best": float(v) for name, v in zip(self.iou_names, self.val_best)})
        metrics.update(self._efficiency("val", metrics))
        self.log_dict(metrics, sync_dist=False)

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """IoU statistics of one test batch."""
        out, losses = self._shared_step(batch)
        self._note_non_finite_loss(losses["loss"], batch)
        bs = batch["image"].shape[0]
        # A frame-weighted mean synced as sums (see _loss_mean), logged as a Metric: computed and reset per epoch.
        mean = self._loss_mean("test")
        mean.update(losses["loss"].detach().float(), weight=bs)
        self.log("test/loss", mean, on_epoch=True, batch_size=bs)
        self.test_iou.update(out["seg"].float(), batch["bev_seg"])

    def on_test_epoch_end(self) -> None:
        """Log the test IoUs, per-range precision and recall, efficiency score and parameter count."""
        self._raise_if_non_finite("test")
        # One compute(): IoUs, precision and recall all from the states synced across processes.
        values = self.test_iou.compute()
        self.test_iou.reset()
        metrics = {f"test/{name}": float(values[name]) for name in self.iou_names}
        rates = {k: v for k, v in values.items() if k.startswith(("precision_", "recall_"))}
        metrics.update({f"test/{name}": float(v) for name, v in rates.items()})
        metrics.update(self._efficiency("test", metrics))
        self.log_dict(metrics, sync_dist=False)

    def _efficiency(self, stage: str, metrics: Mapping[str, float]) -> dict[str, float]:
        out = {"model/params_m": self.params_m}
        key = f"{stage}/iou_100"
        if key in metrics:
            out[f"{stage}/eff_score"] = eff_score(metrics[key], self.params_m)
        return out

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self) -> Any:
        """Complete the optimizer partial (network + loss weights) and the scheduler partial."""
        # trainer.model, not self: wrapped (FSDP/DDP) parameters are the ones to optimise
        # (docs/reference.md#optimizer-and-scheduler-partials).
        model = self.trainer.model
        assert model is not None  # set by the trainer before configure_optimizers
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = self._optimizer_factory(params=params)
        if self._scheduler_factory is None:
            return optimizer
        kwargs: dict[str, Any] = {}
        if _needs_total_steps(self._scheduler_factory):
            extra = self.hparams["scheduler_extra_steps"]
            steps = self.trainer.estimated_stepping_batches
            if not (isinstance(steps, int) or float(steps).is_integer()) or steps <= 0:
                raise ValueError(
                    f"cannot derive the scheduler's total_steps from the trainer ({steps}): set trainer.max_steps "
                    "or trainer.max_epochs, or model.scheduler.total_steps"
                )
            kwargs["total_steps"] = int(steps) + int(extra)
        try:
            scheduler = self._scheduler_factory(optimizer=optimizer, **kwargs)
        except ZeroDivisionError as err:  # OneCycleLR with a warm-up phase of one step or less
            raise ValueError(
                f"model.scheduler cannot be built for {kwargs.get('total_steps', '?')} total steps: its warm-up "
                "(pct_start × total_steps) must span at least 2 steps; raise model.scheduler.pct_start or "
                "train for more steps"
            ) from err
        config: dict[str, Any] = {
            "scheduler": scheduler,
            "interval": self.hparams["scheduler_interval"],
            "frequency": 1,
        }
        if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
            config["monitor"] = "val/iou_100"
        return {"optimizer": optimizer, "lr_scheduler": config}

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Store the run config and what wrote it, the skip counters and, without ``zero_grad``, kept gradients.

        What wrote it: the bev360 release and the run-record schema, under ``bev360.registry.VERSION_KEY`` and
        ``SCHEMA_KEY`` at the checkpoint's top level, so a reader can refuse a checkpoint of a newer bev360 and
        say which older one wrote a config it can no longer build.

        Refuses (``NonFiniteCheckpointError``) when the weights, buffers, optimizer state or kept gradients hold a
        NaN/inf: the step guard keeps them finite, so this is the last line should anything get past it.
        """
        checkpoint[CONFIG_KEY] = self.run_config
        checkpoint.update(written_by())
        checkpoint[_STEP_GUARD_KEY] = self._step_guard.state_dict()
        if not self.hparams["zero_grad"]:
            checkpoint[_PERSISTENT_GRADS_KEY] = {
                name: p.grad.detach().clone() for name, p in self.named_parameters() if p.grad is not None
            }
        assert_finite_checkpoint(checkpoint, _FINITE_KEYS)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Keep the stored config, the skip counters and the persisting gradients (restored when training starts).

        The stored config is checked as data first (``bev360.registry.check_stored_config``; nothing is built from
        it here, so its values are not type-checked): one refused (an interpolation, an unregistered target, a
        newer bev360) is never carried into the checkpoints of the resumed run.
        """
        if checkpoint.get(CONFIG_KEY) is not None:
            path = getattr(self._trainer, "ckpt_path", None) if self._trainer is not None else None
            self.run_config = check_stored_config(
                checkpoint[CONFIG_KEY],
                file=f"checkpoint {path or '(being restored)'}",
                key=CONFIG_KEY,
                written=checkpoint,
                build=(),
            )
        self._step_guard.load_state_dict(checkpoint.get(_STEP_GUARD_KEY) or {})
        self._pending_grads = checkpoint.get(_PERSISTENT_GRADS_KEY)

    def on_train_start(self) -> None:
        """Restore never-zeroed gradients of a resumed ``zero_grad=False`` run (Lightning clears them before fitting)."""
        if self._pending_grads:
            params = dict(self.named_parameters())
            for name, grad in self._pending_grads.items():
                if name in params:
                    params[name].grad = grad.to(params[name])
        self._pending_grads = None


def _needs_total_steps(factory: Callable[..., Any]) -> bool:
    """True when the scheduler takes ``total_steps`` and the partial sets neither it nor epochs/steps_per_epoch."""
    func = factory.func if isinstance(factory, functools.partial) else factory
    bound = factory.keywords if isinstance(factory, functools.partial) else {}
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return False
    if "total_steps" not in params:
        return False
    if bound.get("total_steps") is not None:
        return False
    return bound.get("epochs") is None or bound.get("steps_per_epoch") is None


def _picture_tensors(batch: Mapping[str, Any], out: Mapping[str, Tensor]) -> dict[str, Any]:
    """First sample of a batch as CPU float tensors: image (3,H,W), target and logits (R,C)."""
    stem = batch.get("stem")
    return {
        "image": batch["image"][0].detach().float().cpu(),
        "target": batch["bev_seg"][0, 0].detach().float().cpu(),
        "logits": out["seg"][0, 0].detach().float().cpu(),
        "stem": str(stem[0]) if isinstance(stem, Sequence) and len(stem) else "",
    }
