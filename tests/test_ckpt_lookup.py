"""``ckpt_path=last``: the newest earlier ``last.ckpt`` that loads is taken; broken ones are skipped and named."""

from __future__ import annotations

import logging
import os
import pickle
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from bev360.runs import NoLoadableCheckpointError, checkpoint_problem, find_last_checkpoint, resolve_ckpt_path


def write_run(logs: Path, run: str, mtime: float, step: int = 3, task: str = "train") -> Path:
    """A run's last.ckpt with Lightning's two resume keys, modified at ``mtime`` (seconds since the epoch)."""
    path = logs / task / "runs" / run / "checkpoints" / "last.ckpt"
    path.parent.mkdir(parents=True)
    torch.save({"state_dict": OrderedDict(w=torch.full((64, 64), float(step))), "global_step": step}, path)
    os.utime(path, (mtime, mtime))
    return path


class NotData:
    """Anything but tensors and plain values: ``weights_only=True`` refuses to unpickle it."""


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a write cut short (kill, full disk)


def garble(path: Path) -> None:
    path.write_bytes(b"\0" * 4096)


def no_global_step(path: Path) -> None:
    torch.save({"state_dict": {"w": torch.zeros(1)}}, path)  # e.g. a bare weights file saved under the name


def not_data(path: Path) -> None:
    path.write_bytes(pickle.dumps({"state_dict": NotData(), "global_step": 1}))


BREAKS = {
    "truncated": (truncate, "does not load"),
    "garbage": (garble, "does not load"),
    "no global_step": (no_global_step, "no global_step"),
    "pickled object": (not_data, "does not load"),
}


@pytest.mark.parametrize("kind", list(BREAKS))
def test_newest_broken_last_ckpt_is_skipped_with_a_warning_naming_it(
    tmp_path: Path, caplog, kind: str
) -> None:
    logs = tmp_path / "logs"
    older = write_run(logs, "older", mtime=1_000_000, step=3)
    newest = write_run(logs, "newest", mtime=2_000_000, step=5)
    breaker, reason = BREAKS[kind]
    breaker(newest)
    os.utime(newest, (2_000_000, 2_000_000))  # still the newest after the damage
    with caplog.at_level(logging.WARNING, logger="bev360.runs"):
        chosen = find_last_checkpoint(logs, "train")
    assert chosen == older
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(newest) in warnings[0] and reason in warnings[0]
    assert str(older) not in warnings[0]


def test_every_last_ckpt_broken_is_a_clear_error_naming_the_folder_and_each_file(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    first = write_run(logs, "a", mtime=1_000_000)
    second = write_run(logs, "b", mtime=2_000_000)
    truncate(first)
    no_global_step(second)
    with pytest.raises(NoLoadableCheckpointError) as info:
        find_last_checkpoint(logs, "train")
    message = str(info.value)
    assert f"none of the 2 last.ckpt files under {logs / 'train'} loads" in message
    assert (
        f"{first}: does not load" in message and f"{second}: is no Lightning training checkpoint" in message
    )
    assert "ckpt_path=" in message  # says what to do
    assert isinstance(info.value, FileNotFoundError)  # callers that handle "nothing to resume" still do


def test_newest_of_several_good_checkpoints_wins_runs_and_multiruns_alike(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_run(logs, "old", mtime=1_000_000)
    newest = logs / "train" / "multiruns" / "sweep" / "0" / "checkpoints" / "last.ckpt"
    newest.parent.mkdir(parents=True)
    torch.save({"state_dict": {"w": torch.zeros(1)}, "global_step": 9}, newest)
    os.utime(newest, (3_000_000, 3_000_000))
    write_run(logs, "middle", mtime=2_000_000)
    assert find_last_checkpoint(logs, "train") == newest


def test_ckpt_path_last_resolves_past_a_broken_checkpoint_and_skips_the_current_run(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    good = write_run(logs, "good", mtime=1_000_000)
    broken = write_run(logs, "broken", mtime=2_000_000)
    truncate(broken)
    current = write_run(
        logs, "current", mtime=3_000_000
    )  # this run's own (newest, good) file is never resumed
    cfg = OmegaConf.create(
        {
            "ckpt_path": "last",
            "task_name": "train",
            "paths": {"log_dir": str(logs), "output_dir": str(current.parent.parent)},
        }
    )
    assert resolve_ckpt_path(cfg) == str(good)


def test_checkpoint_problem_accepts_a_real_checkpoint(tmp_path: Path) -> None:
    assert checkpoint_problem(write_run(tmp_path, "ok", mtime=1_000_000)) is None
    assert "does not load" in checkpoint_problem(tmp_path / "missing.ckpt")
