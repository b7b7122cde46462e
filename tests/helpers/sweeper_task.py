"""A Hydra app on the real conf/ whose task stands in for training: ``python -m helpers.sweeper_task ...``.

Its objective is a smooth function of γ; it writes a run record as ``bev360.train`` does, reports to the running
trial's pruner like ``TrialPruning`` after one "epoch", fails on request and waits for a trial of another process
at a barrier on request (environment variables below). It
keeps its own command line (``cmdline.txt``, from ``/proc/self/cmdline``) so tests can check what ``ps`` shows.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import hydra
import optuna
from omegaconf import DictConfig

from bev360.config import CONFIG_DIR
from bev360.record import RunRecord, write_record


def objective(gamma: float, seed: int = 0) -> float:
    """The stand-in IoU: best at γ = 1.5, 0.01 higher per unit of seed (seed 0: the plain curve)."""
    return 0.5 - 0.02 * (gamma - 1.5) ** 2 + 0.01 * seed


#: How long a trial waits at ``$FAKE_TRAIN_BARRIER`` for a trial of another process before going on alone.
BARRIER_TIMEOUT_S = 120.0


def _meet_at_barrier(folder: str | None, parties: int = 2) -> None:
    """With ``$FAKE_TRAIN_BARRIER`` set: leave this process's id in that folder and wait until ``parties``
    processes have, so a study's trials are sure to overlap in as many workers (or time out: the test then sees
    a single worker)."""
    if not folder:
        return
    barrier = Path(folder)
    barrier.mkdir(parents=True, exist_ok=True)
    (barrier / str(os.getpid())).touch()
    deadline = time.monotonic() + BARRIER_TIMEOUT_S
    while len(list(barrier.iterdir())) < parties and time.monotonic() < deadline:
        time.sleep(0.05)


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")
def main(cfg: DictConfig) -> float:
    """Write calls.txt and metrics.json into the job's run dir and return the objective."""
    gamma = float(cfg.model.loss.gamma)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "calls.txt", "a") as f:  # one line per call: a trial run twice shows two
        f.write(f"{os.getpid()}\n")
    (out / "cmdline.txt").write_bytes(Path("/proc/self/cmdline").read_bytes().replace(b"\0", b" "))
    time.sleep(float(os.environ.get("FAKE_TRAIN_SLEEP", "0")))
    _meet_at_barrier(os.environ.get("FAKE_TRAIN_BARRIER"))
    seed = int(cfg.seed or 0)
    if f"{gamma:g}" in os.environ.get("FAIL_GAMMAS", "").split(",") or str(seed) in os.environ.get(
        "FAIL_SEEDS", ""
    ).split(","):
        raise RuntimeError(f"CUDA out of memory (simulated) at gamma {gamma:g}")
    iou = objective(gamma, seed)
    from bev360.study.pruning import current_trial

    trial = current_trial()
    trial.report(iou, step=0)
    if trial.should_prune():
        raise optuna.TrialPruned(f"pruned at epoch 0 (val/iou_100 {iou:.3f})")
    if os.environ.get("CORRUPT_RECORD") == "directory":  # unreadable as a file, whoever reads it (root too)
        (out / "metrics.json").mkdir()
    elif os.environ.get("CORRUPT_RECORD"):
        (out / "metrics.json").write_text("{ not json")
    else:
        write_record(
            out / "metrics.json",
            RunRecord(
                iou_100=iou,
                iou_50=iou + 0.1,
                iou_20=iou + 0.2,
                params_m=2.0,
                eff_score=50 * iou,
                stage="val",
                gamma=gamma,
                seed=seed,
            ),
        )
    return iou


if __name__ == "__main__":
    main()
