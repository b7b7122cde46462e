"""A training process that SIGKILLs itself mid-epoch: ``python -m helpers.kill_at KILL_STEP [train overrides]``.

``KillAtStep(step)`` kills its own process at the start of the first training batch after optimizer step
``step``, i.e. once every checkpoint of that step has been written (ModelCheckpoint saves in
``on_train_batch_end``, before the next batch starts). Run as a module (``PYTHONPATH=tests``) it registers itself
as a config target and runs the real ``bev360.train`` entry point with ``+callbacks.killer`` added, so the killed
run is the CLI run in every other respect.
"""

from __future__ import annotations

import os
import signal
import sys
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


def main(argv: list[str]) -> None:
    """Register ``KillAtStep`` and run ``bev360.train`` with it killing at step ``argv[0]``."""
    from bev360 import registry
    from bev360 import train as train_module
    from bev360.runs import null_group_overrides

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
