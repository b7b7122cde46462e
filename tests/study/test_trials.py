"""Trials of a study: a trial whose local worker died is failed so it does not count."""

from __future__ import annotations

import subprocess
import sys

import optuna
from optuna.trial import TrialState

from bev360.study import fail_dead_local_trials, worker_tag


def test_dead_worker_trial_is_failed_so_it_does_not_count(tmp_path):
    study = optuna.create_study(storage=f"sqlite:///{tmp_path}/s.db")
    orphan, alive = study.ask(), study.ask()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    host = worker_tag().rpartition(":")[0]
    orphan.set_user_attr("worker", f"{host}:{int(dead.stdout)}")
    alive.set_user_attr("worker", worker_tag())
    assert fail_dead_local_trials(study) == [orphan.number]
    states = {t.number: t.state for t in study.trials}
    assert states == {orphan.number: TrialState.FAIL, alive.number: TrialState.RUNNING}
    assert "died" in study.trials[0].user_attrs["error"]
