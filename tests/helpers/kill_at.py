"""A training process that SIGKILLs itself mid-epoch: ``python -m helpers.kill_at KILL_STEP [train overrides]``;
or one that waits for a signal mid-epoch: ``python -m helpers.kill_at pause STEP [train overrides]``.

``KillAtStep(step)`` kills its own process at the start of the first training batch after optimizer step
``step``, i.e. once every checkpoint of that step has been written (ModelCheckpoint saves in
``on_train_batch_end``, before the next batch starts). Run as a module (``PYTHONPATH=tests``) it registers itself
as a config target and runs the real ``bev360.train`` entry point with ``+callbacks.killer`` added, so the killed
run is the CLI run in every other respect.

``PauseAtStep(step)`` prints ``PAUSE_MARKER`` and the step at the start of the first training batch after optimizer
step ``step`` and waits there until the run's ``InterruptCheckpoint`` has received a signal, so a test can send
SIGINT or SIGTERM at a known step without timing anything. In ``pause`` mode the callback is added in code, not as an
override, so the run's overrides (and the resume command it prints) are exactly those given.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from typing import Any

import lightning as L


class KillAtStep(L.Callback):
    """SIGKILL this process when a training batch starts with ``trainer.global_step >= step``."""

    def __init__(self, step: int) -> None:
        super().__init__()
        self.step = int(step)

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        if trainer.global_step >= self.step:
            sys.stdout.flush()
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGKILL)


#: The line ``PauseAtStep`` prints (then the step) when it starts waiting for a signal.
PAUSE_MARKER = "bev360-test: waiting for a signal at step"


class PauseAtStep(L.Callback):
    """Wait (up to ``timeout_s``) at the start of the first training batch with ``global_step >= step`` for a signal."""

    def __init__(self, step: int, timeout_s: float = 300.0) -> None:
        super().__init__()
        self.step = int(step)
        self.timeout_s = timeout_s
        self.paused = False

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        if self.paused or trainer.global_step < self.step:
            return
        from bev360.callbacks import InterruptCheckpoint

        self.paused = True
        (interrupt,) = [c for c in trainer.callbacks if isinstance(c, InterruptCheckpoint)]
        print(f"{PAUSE_MARKER} {trainer.global_step}", flush=True)
        deadline = time.monotonic() + self.timeout_s
        while interrupt.requested is None:  # the signal handler sets it; sleep returns early for the signal
            if time.monotonic() > deadline:
                raise RuntimeError(f"PauseAtStep: no signal within {self.timeout_s:g} s")
            time.sleep(0.05)


def pause(argv: list[str]) -> None:
    """Run ``bev360.train``'s command line (``argv[1:]``) with ``PauseAtStep(argv[0])`` among its callbacks."""
    from bev360 import train as train_module

    step, overrides = int(argv[0]), argv[1:]
    build = train_module.instantiate_callbacks
    train_module.instantiate_callbacks = lambda cfg: [*build(cfg), PauseAtStep(step)]  # type: ignore[assignment]
    sys.argv = [sys.argv[0], *overrides]
    train_module.cli(overrides)


def main(argv: list[str]) -> None:
    """Register ``KillAtStep`` and run ``bev360.train`` with it killing at step ``argv[0]``."""
    from bev360 import registry
    from bev360 import train as train_module
    from bev360.runs import null_group_overrides

    if argv and argv[0] == "pause":
        pause(argv[1:])
        return
    target = registry.register("helpers.kill_at.KillAtStep")  # the importable path, also under `-m`
    step, overrides = argv[0], argv[1:]
    sys.argv = [
        sys.argv[0],
        *null_group_overrides(overrides),
        f"+callbacks.killer._target_={target}",
        f"+callbacks.killer.step={step}",
    ]
    train_module.main()


if __name__ == "__main__":
    main(sys.argv[1:])
