"""One machine standing in for a cluster: faked SLURM variables, a fake ``scontrol``, a requeue signal, torchrun.

``python -m helpers.cluster SIGNAL_STEP RECORD [train overrides]`` (``PYTHONPATH=tests``) runs the real
``bev360.train`` entry point with ``SignalAtStep`` added as ``+callbacks.requeue``: it appends the global step each
fit starts from to ``RECORD`` (one JSON line per fit) and, with ``SIGNAL_STEP`` > 0, sends this process the SLURM
requeue signal once the fit has made that many optimizer steps, as ``sbatch --signal=SIGUSR1@90`` would before
the time limit.

``python -m helpers.cluster study [overrides]`` is ``python -m helpers.sweeper_task`` (the stand-in training of
the sweeper's tests) whose job SIGKILLs its own process first at every γ listed in ``$KILL_GAMMAS``
(comma-separated, as ``%g`` prints them), as the OOM killer or a lost node ends a job: nothing returns from it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import sys
from pathlib import Path
from typing import Any

import lightning as L

#: The variable listing the γ values at which :func:`stand_in_task` kills its own process.
KILL_ENV = "KILL_GAMMAS"

#: The faked job's name: anything but ``bash`` / ``interactive``, which Lightning takes for an interactive shell.
JOB_NAME = "bev360-test"


def slurm_env(job_id: int, master_port: int, **extra: str) -> dict[str, str]:
    """The variables ``srun`` gives the one task of a 1-node, 1-task job ``job_id`` (plus ``extra``)."""
    return {
        "SLURM_JOB_ID": str(job_id),
        "SLURM_JOB_NAME": JOB_NAME,
        "SLURM_NTASKS": "1",
        "SLURM_NTASKS_PER_NODE": "1",
        "SLURM_NNODES": "1",
        "SLURM_PROCID": "0",
        "SLURM_LOCALID": "0",
        "SLURM_NODEID": "0",
        "SLURM_NODELIST": "127.0.0.1",
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(master_port),
        **extra,
    }


def without_cluster_vars(env: dict[str, str]) -> dict[str, str]:
    """``env`` less every SLURM, torchrun and run-id variable, so a test starts from no cluster at all."""
    cluster = ("SLURM_", "TORCHELASTIC_", "BEV360_RUN_ID", "MASTER_ADDR", "MASTER_PORT", "WORLD_SIZE", "RANK")
    return {
        k: v for k, v in env.items() if not k.startswith(cluster) and k not in ("LOCAL_RANK", "GROUP_RANK")
    }


def fake_scontrol(bin_dir: Path, calls: Path) -> Path:
    """An executable ``scontrol`` in ``bin_dir`` that appends its arguments (one call a line) to ``calls``.

    ``scontrol requeue`` ends the running job as SLURM would: the fake SIGKILLs its caller (the process whose
    requeue handler called it) once the call is recorded.
    """
    bin_dir.mkdir(parents=True, exist_ok=True)
    script = bin_dir / "scontrol"
    script.write_text(
        f'#!/bin/sh\necho "$@" >> "{calls}"\n[ "$1" = requeue ] && kill -KILL "$PPID"\nexit 0\n'
    )
    script.chmod(script.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return script


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class SignalAtStep(L.Callback):
    """Record each fit's starting global step in ``record``; send ``SIGUSR1`` to this process at step ``step``.

    ``step`` <= 0 never signals. The signal goes out once, from ``on_train_batch_end`` of the batch whose optimizer
    step makes ``trainer.global_step == step``; Lightning's handler runs there and then.
    """

    def __init__(self, step: int, record: str) -> None:
        super().__init__()
        self.step, self.record = int(step), record

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        with open(self.record, "a") as f:
            f.write(json.dumps({"start_step": trainer.global_step, "pid": os.getpid()}) + "\n")

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        if self.step > 0 and trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGUSR1)


def stand_in_task(cfg: Any) -> float:
    """``helpers.sweeper_task``'s task, except that a γ listed in ``$KILL_GAMMAS`` SIGKILLs this process first."""
    from helpers import sweeper_task

    if f"{float(cfg.model.loss.gamma):g}" in os.environ.get(KILL_ENV, "").split(","):
        os.kill(os.getpid(), signal.SIGKILL)
    return float(sweeper_task.main.__wrapped__(cfg))


def main(argv: list[str]) -> None:
    """Register ``SignalAtStep`` and run ``bev360.train`` with it (signal step ``argv[0]``, record ``argv[1]``);
    ``study`` first: the stand-in Hydra app of :func:`stand_in_task` on the rest."""
    if argv[:1] == ["study"]:
        import hydra

        from bev360.config import CONFIG_DIR

        sys.argv = [sys.argv[0], *argv[1:]]
        hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")(stand_in_task)()
        return
    from bev360 import registry
    from bev360 import train as train_module
    from bev360.runs import null_group_overrides

    target = registry.register("helpers.cluster.SignalAtStep")  # the importable path, also under `-m`
    step, record, overrides = argv[0], argv[1], argv[2:]
    sys.argv = [
        sys.argv[0],
        *null_group_overrides(overrides),
        f"+callbacks.requeue._target_={target}",
        f"+callbacks.requeue.step={step}",
        f"+callbacks.requeue.record={record}",
    ]
    train_module.main()


if __name__ == "__main__":
    main(sys.argv[1:])
