"""The non-finite guard: optimizer steps whose loss or gradients are not finite never reach the weights.

``BEVLitModule`` runs each optimizer step's closure itself and asks a ``StepGuard`` whether to step: a step with a
NaN/inf loss (any micro-batch of the accumulation window) or gradient is skipped and counted, the module's buffers
(batch-norm statistics) and kept gradients are put back as they were before the window, and after
``limit`` consecutive skipped steps the run stops with ``NonFiniteTrainingError``. A step taken on finite
gradients that makes a weight non-finite (``finite_or_raise``) and a NaN/inf validation or test loss stop the run
with the same error; ``assert_finite_checkpoint`` refuses to let a checkpoint with a non-finite tensor be written.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.utils import get_total_norm

#: The optimizer-learning-rate key named in the error's list of likely causes.
LR_KEY = "model.optimizer.lr"


class NonFiniteTrainingError(RuntimeError):
    """Training produced non-finite numbers that the guard cannot skip: too many bad steps in a row, or bad weights."""


class NonFiniteCheckpointError(RuntimeError):
    """A checkpoint about to be written holds a non-finite tensor."""


def likely_causes(lr: float | None, precision: str | None) -> str:
    """The causes a user should check, with the config keys that change them."""
    lr_text = f"{LR_KEY}={lr:g}" if lr is not None else LR_KEY
    if precision is not None and precision.startswith("16"):
        fp16 = f"fp16 overflow (trainer.precision={precision}: train in bf16-mixed or 32-true)"
    else:
        fp16 = f"fp16 overflow under trainer.precision=16-mixed (this run: {precision or '?'}, so not that)"
    return (
        f"Likely causes: the learning rate is too high (lower {lr_text}); bad input data (NaN/inf or absurd "
        "values in the frames or labels under data.root: check them with `python -m bev360.data verify <root>`); "
        f"{fp16}."
    )


def all_finite(tensors: Iterable[Tensor]) -> bool:
    """True when every element of every floating tensor is finite (one host sync)."""
    floats = [t for t in tensors if t.is_floating_point()]
    if not floats:
        return True
    # The max-norm: NaN and inf propagate and, unlike the 2-norm, finite values cannot overflow; one fused pass,
    # about 5x cheaper than isfinite per tensor.
    return bool(torch.isfinite(get_total_norm(floats, norm_type=math.inf)))


def _tensors(obj: Any, prefix: str) -> Iterator[tuple[str, Tensor]]:
    """(dotted name, tensor) of every tensor nested in dicts, lists and tuples."""
    if isinstance(obj, Tensor):
        yield prefix, obj
    elif isinstance(obj, Mapping):
        for key, value in obj.items():
            yield from _tensors(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from _tensors(value, f"{prefix}[{i}]")


def non_finite_names(obj: Any, prefix: str = "") -> list[str]:
    """Names of the floating tensors nested in ``obj`` that hold a NaN or inf."""
    return [
        name
        for name, t in _tensors(obj, prefix)
        if (t.is_floating_point() or t.is_complex()) and not bool(torch.isfinite(t).all())
    ]


def assert_finite_checkpoint(checkpoint: Mapping[str, Any], keys: Iterable[str]) -> None:
    """Raise ``NonFiniteCheckpointError`` naming the tensors when any tensor under ``keys`` is not finite."""
    bad: list[str] = []
    for key in keys:
        if key in checkpoint:
            bad += non_finite_names(checkpoint[key], key)
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise NonFiniteCheckpointError(
            f"refusing to write a checkpoint with non-finite tensors ({len(bad)}: {shown}) at global step "
            f"{checkpoint.get('global_step', '?')}; training produced NaN/inf weights or state"
        )


@dataclass
class StepGuard:
    """Counts skipped optimizer steps and keeps what a skipped step must put back.

    ``limit`` consecutive skipped steps raise ``NonFiniteTrainingError``; ``skipped`` is the run's total,
    ``consecutive`` the current streak (both travel in checkpoints through ``state_dict``).
    """

    limit: int
    skipped: int = 0
    consecutive: int = 0
    _loss_finite: Tensor | None = field(default=None, repr=False)
    _buffers: dict[str, Tensor] | None = field(default=None, repr=False)
    _grads: dict[str, Tensor | None] | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ the accumulation window
    def window_started(self) -> bool:
        """True once ``begin_window`` has run for the current accumulation window."""
        return self._buffers is not None

    def begin_window(self, module: nn.Module, keep_grads: bool) -> None:
        """Before the window's first forward: copy the buffers and, when gradients persist, the gradients."""
        # all buffers: batch-norm statistics and their integer batch counts
        self._buffers = {name: b.detach().clone() for name, b in module.named_buffers()}
        self._grads = None
        if keep_grads:
            self._grads = {
                name: None if p.grad is None else p.grad.detach().clone()
                for name, p in module.named_parameters()
                if p.requires_grad
            }
        self._loss_finite = None

    def observe_loss(self, loss: Tensor) -> None:
        """Record whether one micro-batch's loss is finite (no host sync here)."""
        ok = torch.isfinite(loss.detach()).all()
        self._loss_finite = ok if self._loss_finite is None else self._loss_finite & ok

    def window_finite(self, module: nn.Module, check_grads: bool) -> bool:
        """This rank's verdict on the window: every micro-batch loss finite and, if asked, every gradient."""
        if self._loss_finite is not None and not bool(self._loss_finite):
            return False
        return not check_grads or all_finite(
            p.grad.detach() for p in module.parameters() if p.grad is not None
        )

    def restore(self, module: nn.Module) -> None:
        """Undo the window: buffers back to their copies; gradients back to theirs, or cleared."""
        buffers = dict(module.named_buffers())
        for name, saved in (self._buffers or {}).items():
            if name in buffers:
                buffers[name].copy_(saved)
        params = dict(module.named_parameters())
        if self._grads is None:
            for p in params.values():
                p.grad = None
        else:
            for name, grad in self._grads.items():
                if name in params:
                    params[name].grad = grad
        self.end_window()

    def end_window(self) -> None:
        """Drop the window's copies."""
        self._buffers = None
        self._grads = None
        self._loss_finite = None

    # ------------------------------------------------------------------ counting
    def step_taken(self) -> None:
        """A finite step: the streak ends."""
        self.consecutive = 0

    def step_skipped(self) -> None:
        """Count a skipped step."""
        self.skipped += 1
        self.consecutive += 1

    @property
    def exhausted(self) -> bool:
        """True when the streak of skipped steps has reached ``limit``."""
        return self.consecutive >= self.limit

    def error(self, global_step: int, lr: float | None, precision: str | None) -> NonFiniteTrainingError:
        """The error that stops the run at ``global_step`` (the last skipped step)."""
        first = global_step - self.consecutive + 1
        return NonFiniteTrainingError(
            f"training stopped at global step {global_step}: the loss or the gradients were non-finite (NaN/inf) "
            f"for {self.consecutive} optimizer steps in a row (global steps {first}-{global_step}; "
            f"model.max_consecutive_skipped_steps={self.limit}), {self.skipped} skipped in all; the weights are "
            f"those of the last finite step. {likely_causes(lr, precision)}"
        )

    def state_dict(self) -> dict[str, int]:
        """The counters, for checkpoints."""
        return {"skipped": self.skipped, "consecutive": self.consecutive}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore the counters of a checkpoint (read from a file: each must be an integer >= 0)."""
        if not isinstance(state, Mapping):
            raise ValueError(
                f"checkpoint entry `bev360_step_guard` must be a mapping of counters, got {state!r}"
            )
        for key in ("skipped", "consecutive"):
            value = state.get(key, 0)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(
                    f"checkpoint entry `bev360_step_guard.{key}` must be an integer >= 0, got {value!r}: the "
                    "checkpoint is damaged or was not written by bev360.train"
                )
        self.skipped = state.get("skipped", 0)
        self.consecutive = state.get("consecutive", 0)


def finite_or_raise(module: nn.Module, global_step: int, lr: float | None, precision: str | None) -> None:
    """After a step taken on finite gradients: raise ``NonFiniteTrainingError`` if the update made a weight non-finite."""
    if all_finite(p.detach() for p in module.parameters()):
        return
    bad = [name for name, p in module.named_parameters() if not bool(torch.isfinite(p.detach()).all())]
    raise NonFiniteTrainingError(
        f"the optimizer step at global step {global_step} made {len(bad)} weight tensors non-finite (first: "
        f"{bad[0]}) although the loss and the gradients were finite. {likely_causes(lr, precision)}"
    )


def configured_lr(factory: Any, optimizer: Any) -> float | None:
    """The learning rate the user set (the optimizer partial's ``lr``), else the first parameter group's."""
    lr = getattr(factory, "keywords", {}).get("lr")
    if lr is None:
        groups = getattr(optimizer, "param_groups", None) or []
        lr = groups[0].get("lr") if groups else None
    return float(lr) if isinstance(lr, (int, float)) else None
