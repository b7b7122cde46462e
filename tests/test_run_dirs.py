"""Run directories are unique per process: two runs started at once never share one."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bev360.config import compose_config, run_id
from bev360.record import read_record
from bev360.runs import find_last_checkpoint
from helpers.config import fast_overrides

#: <date>_<time>_<microseconds>-p<pid>
RUN_NAME = re.compile(r"^\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2}_\d{6}-p(\d+)$")


@pytest.mark.slow
def test_two_runs_started_at_once_get_their_own_run_dirs(tiny_dataset: Path, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    # the tiny data and sizes, but no paths.output_dir: each run gets the hydra.run.dir it resolves itself
    overrides = [
        o for o in fast_overrides(tiny_dataset, tmp_path, logs) if not o.startswith("paths.output_dir")
    ]
    command = [
        sys.executable,
        "-m",
        "bev360.train",
        *overrides,
        "logger=csv",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=1",
        "trainer.limit_val_batches=1",
        "trainer.num_sanity_val_steps=0",
        "callbacks=model_checkpoint",
        "test=false",
    ]
    procs = [
        subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for _ in range(2)
    ]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs

    runs = sorted((logs / "train" / "runs").iterdir())
    assert len(runs) == 2
    pids = set()
    for run in runs:
        match = RUN_NAME.match(run.name)
        assert match, run.name
        pids.add(int(match.group(1)))
        record = read_record(run / "metrics.json", legacy=False)
        assert Path(record.run_dir).resolve() == run.resolve()
        assert (run / "checkpoints" / "last.ckpt").is_file()
        assert (run / "train.log").is_file()
    assert pids == {p.pid for p in procs}  # each process named its own dir
    # ckpt_path=last still finds them: runs/*/checkpoints/last.ckpt
    assert find_last_checkpoint(logs, "train").parent.parent in runs


def test_run_and_multirun_dirs_carry_this_process_id(tmp_path: Path) -> None:
    cfg = compose_config("train", [f"paths.log_dir={tmp_path}"])
    stamp = run_id()
    assert RUN_NAME.match(stamp) and stamp.endswith(f"-p{os.getpid()}")
    assert cfg.hydra.run.dir == f"{tmp_path}/train/runs/{stamp}"
    assert cfg.hydra.sweep.dir == f"{tmp_path}/train/multiruns/{stamp}"
    # every copy of a config, and every config of this process, names the same folder
    assert compose_config("train", [f"paths.log_dir={tmp_path}"]).hydra.run.dir == cfg.hydra.run.dir
    other = subprocess.run(
        [sys.executable, "-c", "from bev360.config import run_id; print(run_id())"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert RUN_NAME.match(other) and other != stamp and other > stamp  # later process, later name
