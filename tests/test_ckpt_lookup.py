"""``ckpt_path=last``: the newest earlier ``last.ckpt`` that loads is taken; broken ones are skipped and named."""

from __future__ import annotations

import logging
import os
import pickle
import shutil
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from bev360.errors import UserError
from bev360.runs import (
    NoCheckpointError,
    NoLoadableCheckpointError,
    checkpoint_problem,
    find_last_checkpoint,
    resolve_ckpt_path,
)
from bev360.train import resume_in_place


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
    with pytest.raises(NoLoadableCheckpointError, match="last.ckpt files under") as info:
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


def test_no_last_ckpt_names_the_task_the_folder_and_the_runs_found_there(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    (logs / "debug" / "runs" / "stopped_early").mkdir(parents=True)  # a run folder that saved nothing
    with pytest.raises(
        NoCheckpointError, match="1 run folder.s. there, none with checkpoints/last.ckpt"
    ) as info:
        find_last_checkpoint(logs, "debug")
    assert f"no last.ckpt of task_name=debug under {logs / 'debug'}" in str(info.value)
    assert "train `task_name" not in str(info.value)  # never tells to train a task whose run exists
    assert isinstance(info.value, UserError) and isinstance(info.value, FileNotFoundError)


# ------------------------------------------------------------------ resuming in place; a finished run is left alone


def finished_run(logs: Path, run: str, epochs: int, steps: int, max_epochs: int, metrics: bool) -> Path:
    """A run folder (``.hydra``) whose last.ckpt ends epoch ``epochs`` at step ``steps`` of a ``max_epochs`` run."""
    folder = logs / "train" / "runs" / run
    (folder / ".hydra").mkdir(parents=True)
    path = folder / "checkpoints" / "last.ckpt"
    path.parent.mkdir()
    progress = {
        "current": {"ready": epochs, "started": epochs, "processed": epochs - 1, "completed": epochs - 1}
    }
    torch.save(
        {
            "state_dict": {"w": torch.zeros(1)},
            "global_step": steps,
            "epoch": epochs - 1,
            # saved at the last validation of epoch `epochs`: all its batches done, the epoch not yet marked so
            "loops": {
                "fit_loop": {"epoch_progress": progress, "epoch_loop.batch_progress": {"is_last_batch": True}}
            },
            "bev360_config": {"trainer": {"max_epochs": max_epochs, "max_steps": -1}},
        },
        path,
    )
    if metrics:
        (folder / "metrics.json").write_text("{}")
    return path


def resume_args(logs: Path, *extra: str) -> list[str]:
    return ["ckpt_path=last", f"paths.log_dir={logs}", "task_name=train", *extra]


def test_resume_continues_in_the_checkpoints_run_folder(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    ckpt = finished_run(logs, "a_run", epochs=1, steps=3, max_epochs=2, metrics=False)
    args = resume_args(logs, "trainer.max_epochs=2")
    out = resume_in_place(args)
    assert out == [*args[1:], f"ckpt_path='{ckpt}'", f"hydra.run.dir='{ckpt.parent.parent}'"]
    # not a run folder (no .hydra): the resume starts a new folder, as before
    shutil.rmtree(ckpt.parent.parent / ".hydra")
    assert resume_in_place(args) == args


@pytest.mark.parametrize(
    ("epochs", "max_epochs", "metrics", "extra", "shown"),
    [
        (2, 2, False, [], "epoch 2 of 2, checkpoint: "),  # trained out, stopped before its test
        (2, 2, True, [], "epoch 2 of 2, metrics: "),
        (1, 2, True, [], "epoch 1 of 2, metrics: "),  # ended early (e.g. early stopping), recorded
    ],
)
def test_resume_of_a_finished_run_says_so_in_one_line_exits_0_and_writes_nothing(
    tmp_path: Path, capsys, epochs: int, max_epochs: int, metrics: bool, extra: list[str], shown: str
) -> None:
    logs = tmp_path / "logs"
    ckpt = finished_run(logs, "done", epochs=epochs, steps=3 * epochs, max_epochs=max_epochs, metrics=metrics)
    before = sorted(p for p in tmp_path.rglob("*"))
    with pytest.raises(SystemExit, match="0"):
        resume_in_place(resume_args(logs, f"trainer.max_epochs={max_epochs}", *extra))
    (line,) = capsys.readouterr().out.splitlines()
    run = ckpt.parent.parent
    assert line.startswith(f"{run} already finished ({shown}")
    assert line.endswith("nothing to resume — start a new run without ckpt_path, or raise trainer.max_epochs")
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_raising_max_epochs_resumes_a_finished_run(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    ckpt = finished_run(logs, "done", epochs=2, steps=6, max_epochs=2, metrics=True)
    out = resume_in_place(resume_args(logs, "trainer.max_epochs=4"))
    assert f"hydra.run.dir='{ckpt.parent.parent}'" in out


def test_hydra_flags_and_no_ckpt_path_leave_the_command_line_alone(tmp_path: Path) -> None:
    assert resume_in_place(["seed=1"]) == ["seed=1"]
    assert resume_in_place(["--help", "ckpt_path=last"]) == ["--help", "ckpt_path=last"]
    assert resume_in_place(["ckpt_path=null"]) == ["ckpt_path=null"]


def test_an_explicit_crafted_checkpoint_is_refused_before_any_run_folder(tmp_path: Path) -> None:
    from bev360.runs import CheckpointReadError

    logs = tmp_path / "logs"
    ckpt = finished_run(logs, "crafted", epochs=1, steps=3, max_epochs=2, metrics=False)
    checkpoint = torch.load(ckpt, weights_only=True)
    marker = tmp_path / "pwned"
    checkpoint["bev360_config"]["grid"] = {
        "rows": f"${{oc.create:{{_target_: builtins.open, file: {marker}, mode: w}}}}"
    }
    torch.save(checkpoint, ckpt)
    before = sorted(p for p in tmp_path.rglob("*"))
    with pytest.raises(
        CheckpointReadError, match=r"cannot resume a run: it is refused as data: .*grid\.rows"
    ):
        resume_in_place([f"ckpt_path={ckpt}", f"paths.log_dir={logs}", "trainer.max_epochs=2"])
    assert not marker.exists() and sorted(p for p in tmp_path.rglob("*")) == before
