"""SyncBatchNorm conversion that keeps every module's behaviour: the Lightning plugin ``trainer=ddp`` uses.

``torch.nn.SyncBatchNorm.convert_sync_batchnorm`` (what ``Trainer(sync_batchnorm=True)`` calls) replaces every
BatchNorm by a plain ``SyncBatchNorm``. timm's ``BatchNormAct2d`` keeps its activation and drop as child modules of
the BatchNorm, which a plain ``SyncBatchNorm`` never calls: an EfficientNet converted that way silently loses all of
its activations. timm's own ``convert_sync_batchnorm`` turns those layers into ``SyncBatchNormAct``, which does
call them, and converts plain BatchNorms as torch does. (``SparseBatchNorm`` wraps a ``BatchNorm1d``, so either
conversion swaps only that child and the sparse forward stays.)

:class:`TimmSyncBatchNorm` is that conversion as a Lightning ``LayerSync`` plugin. It subclasses Lightning's
``TorchSyncBatchNorm`` because Lightning accepts only that class next to ``Trainer(sync_batchnorm=True)`` and puts
the plugin in its place; ``enabled`` then follows ``trainer.sync_batchnorm`` (conf/trainer/ddp.yaml), so that flag
keeps switching synchronisation on and off.

torch's SyncBatchNorm synchronises only CUDA (and HPU, XPU, PrivateUse1) tensors: in training with a process group
it raises for CPU inputs. On a trainer whose root device is none of those (the CPU/gloo recipe of ddp.yaml) the
plugin therefore leaves the model unconverted and warns: batch statistics stay per process there.
"""

from __future__ import annotations

import torch
from lightning.pytorch.plugins import TorchSyncBatchNorm
from lightning.pytorch.utilities import rank_zero_warn
from timm.layers import BatchNormAct2d, convert_sync_batchnorm
from timm.layers.norm_act import SyncBatchNormAct
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

__all__ = ["TimmSyncBatchNorm", "sync_capable_device"]


def sync_capable_device(device: torch.device) -> bool:
    """Whether torch's SyncBatchNorm can synchronise tensors on ``device`` (it refuses CPU tensors)."""
    return device.type in ("cuda", "hpu", "xpu", torch._C._get_privateuse1_backend_name())


class _AnyDimBatchNorm(_BatchNorm):
    """BatchNorm for a reverted SyncBatchNorm whose original class is unknown; accepts any input rank."""

    def _check_input_dim(self, input: torch.Tensor) -> None:
        # The class of the layer before conversion is what checked the rank; it is not known here.
        return


class TimmSyncBatchNorm(TorchSyncBatchNorm):
    """Lightning ``LayerSync`` plugin: BatchNorms (timm's norm-act layers included) → SyncBatchNorm, and back.

    Args:
        enabled: convert at all; conf/trainer/ddp.yaml passes ``trainer.sync_batchnorm``, so setting that flag to
            false turns the plugin into a no-op.

    ``apply`` converts with ``timm.layers.convert_sync_batchnorm`` and records each converted layer's class by
    module name; ``revert`` (Lightning calls it when fitting ends) restores those classes with the same parameter
    and buffer tensors. A layer ``apply`` did not record is reverted to ``BatchNormAct2d`` (timm's
    ``SyncBatchNormAct``) or to a BatchNorm that accepts any input rank, as Lightning's own plugin does.
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = bool(enabled)
        self._classes: dict[str, type[_BatchNorm]] = {}

    def apply(self, model: nn.Module) -> nn.Module:
        """Convert every BatchNorm of ``model`` to its synchronised form (no-op when disabled or on CPU)."""
        if not self.enabled:
            return model
        device = _trainer_root_device(model)
        if device is not None and not sync_capable_device(device):
            rank_zero_warn(
                f"trainer.sync_batchnorm: torch's SyncBatchNorm cannot synchronise {device.type} tensors, so the "
                "model is left unconverted and batch-norm statistics stay per process"
            )
            return model
        self._classes = {name: type(m) for name, m in model.named_modules() if isinstance(m, _BatchNorm)}
        return convert_sync_batchnorm(model)

    def revert(self, model: nn.Module) -> nn.Module:
        """Turn the SyncBatchNorms of ``model`` back into the classes ``apply`` found."""
        if isinstance(model, nn.SyncBatchNorm):
            return self._revert_layer("", model)
        for name, module in list(model.named_modules()):
            for child_name, child in list(module.named_children()):
                if isinstance(child, nn.SyncBatchNorm):
                    full = f"{name}.{child_name}" if name else child_name
                    setattr(module, child_name, self._revert_layer(full, child))
        return model

    def _revert_layer(self, name: str, sync: nn.SyncBatchNorm) -> nn.Module:
        cls = self._classes.get(name)
        if cls is None or issubclass(cls, nn.SyncBatchNorm):
            cls = BatchNormAct2d if isinstance(sync, SyncBatchNormAct) else _AnyDimBatchNorm
        try:
            layer = cls(sync.num_features, sync.eps, sync.momentum, sync.affine, sync.track_running_stats)
        except TypeError:  # a BatchNorm subclass with another constructor: keep its tensors in a generic one
            layer = _AnyDimBatchNorm(
                sync.num_features, sync.eps, sync.momentum, sync.affine, sync.track_running_stats
            )
        # The very tensors, not copies: optimizers and other references keep pointing at the live parameters.
        if sync.affine:
            layer.weight, layer.bias = sync.weight, sync.bias
        layer.running_mean, layer.running_var = sync.running_mean, sync.running_var
        layer.num_batches_tracked = sync.num_batches_tracked
        layer.train(sync.training)
        for child_name, child in sync.named_children():  # timm's act and drop
            layer.add_module(child_name, child)
        if hasattr(sync, "qconfig"):
            layer.qconfig = sync.qconfig
        return layer


def _trainer_root_device(model: nn.Module) -> torch.device | None:
    """The root device of the Trainer a LightningModule is attached to, or None for a bare module."""
    trainer = getattr(model, "_trainer", None)
    strategy = getattr(trainer, "strategy", None)
    try:
        return None if strategy is None else torch.device(strategy.root_device)
    except (AttributeError, RuntimeError, NotImplementedError):
        return None
