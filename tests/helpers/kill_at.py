"""A training process that SIGKILLs itself mid-epoch: ``python -m helpers.kill_at KILL_STEP [train overrides]``;
or one that waits for a signal mid-epoch: ``python -m helpers.kill_at pause STEP [train overrides]``.

``KillAtStep(step)`` kills its own process at the start of the first training batch after optimizer step
``step``, i.e. once every checkpoint of that step has been written (ModelCheckpoint saves in
``on_train_batch_end``, before the next batch starts). Run as a module (``PYTHONPATH=tests``) it runs the real
``bev360.train`` command line with the callback added to the configured ones, so the killed run is the CLI run in
every other respect.

``PauseAtStep(step)`` prints ``PAUSE_MARKER`` and the step at the start of the first training batch after optimizer
step ``step`` and waits there until the run's ``InterruptCheckpoint`` has received a signal, so a test can send
SIGINT or SIGTERM at a known step without timing anything. The callback is added in code, not as an override, so the
run's overrides (and the resume command it prints) are exactly those given.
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


def main(argv: list[str]) -> None:
    """Run ``bev360.train``'s command line (``argv[1:]``) with ``KillAtStep(argv[0])``, or ``pause`` (``PauseAtStep``).

    The callback is added in code, not as a config override: the checkpoints keep the run's own config, which a
    plain ``python -m bev360.train ckpt_path=last`` resumes (it would refuse a ``_target_`` it has not registered).
    """
    from bev360 import train as train_module

    mode = PauseAtStep if argv and argv[0] == "pause" else KillAtStep
    argv = argv[1:] if mode is PauseAtStep else argv
    step, overrides = int(argv[0]), argv[1:]
    build = train_module.instantiate_callbacks
    train_module.instantiate_callbacks = lambda cfg: [*build(cfg), mode(step)]  # type: ignore[assignment]
    sys.argv = [sys.argv[0], *overrides]
    train_module.cli(overrides)


if __name__ == "__main__":
    main(sys.argv[1:])
