"""Trials of a study: a RUNNING trial whose worker's lease is free is failed and queued again; a held lease is not."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import optuna
import pytest
from optuna.trial import TrialState

from bev360.study import (
    LEASE_ATTR,
    WorkerLease,
    lease_dir,
    lease_is_held,
    open_storage,
    reclaim_orphaned_trials,
    requeue_callback,
    tracked_running_trials,
    worker_tag,
)

HOLD_LOCK = textwrap.dedent(
    """
    import fcntl, os, sys, time
    fd = os.open(sys.argv[1], os.O_CREAT | os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    print("held", flush=True)
    time.sleep(120)
    """
)


def running_trial(study, gamma, lease_file, pid):
    """A RUNNING trial at ``gamma`` as a worker with ``lease_file`` and process id ``pid`` records it."""
    study.enqueue_trial({"g": gamma})
    trial = study.ask()
    trial.suggest_float("g", 0.0, 5.0)
    host = worker_tag().rpartition(":")[0]
    attr = {"host": host, "worker": f"{host}:{pid}", "file": str(lease_file)}
    study._storage.set_trial_system_attr(trial._trial_id, LEASE_ATTR, attr)
    trial.set_user_attr("worker", f"{host}:{pid}")
    return trial


def test_trial_whose_pid_lives_on_but_whose_lease_is_free_is_failed_and_queued_again(tmp_path):
    url = f"journal:{tmp_path}/s.journal"
    study = optuna.create_study(study_name="s", storage=open_storage(url))
    leases = lease_dir(url)
    assert leases == tmp_path / "s.journal.leases"
    leases.mkdir()
    # The dead worker's pid now belongs to a live process (this one): only the free lease tells it died.
    free = leases / "dead-worker.lock"
    free.touch()
    orphan = running_trial(study, 2.0, free, os.getpid())
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(leases / "live-worker.lock")], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        alive = running_trial(study, 3.0, leases / "live-worker.lock", holder.pid)
        assert lease_is_held(leases / "live-worker.lock") and not lease_is_held(free)
        assert reclaim_orphaned_trials(study, requeue_callback(3)) == [orphan.number]
    finally:
        holder.kill()
        holder.wait()
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.RUNNING, TrialState.WAITING]
    assert "died" in trials[0].user_attrs["error"] and str(free) in trials[0].user_attrs["error"]
    assert alive.number == trials[1].number
    retry = trials[2]  # same parameters, without the dead worker's lease, tag and error
    assert retry.params == {"g": 2.0} and retry.system_attrs["failed_trial"] == orphan.number
    assert LEASE_ATTR not in retry.system_attrs and not {"worker", "error"} & set(retry.user_attrs)
    assert not free.exists()
    # The live worker's process is gone now, so its lease is free too.
    assert reclaim_orphaned_trials(study, requeue_callback(3)) == [alive.number]


@pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")  # the test asks, as the sweeper does
def test_a_worker_holds_its_lease_until_released_and_a_retry_limit_holds(tmp_path):
    with WorkerLease(tmp_path / "leases") as lease:
        assert lease.path is not None and lease_is_held(lease.path)
        path = lease.path
    assert not path.exists() and not lease_is_held(path)
    assert WorkerLease(None).attr()["file"] is None  # a database server: heartbeats instead
    study = optuna.create_study(storage=open_storage(f"sqlite:///{tmp_path}/s.db"))
    (tmp_path / "free.lock").touch()
    running_trial(study, 1.0, tmp_path / "free.lock", os.getpid())
    assert reclaim_orphaned_trials(study, requeue_callback(0)) == [0]  # max_retry=0: failed, not queued
    assert [t.state for t in study.get_trials()] == [TrialState.FAIL]


@pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")  # the test asks, as a worker does
def test_a_running_trial_whose_worker_left_no_lease_is_reclaimed_after_the_grace_period(tmp_path):
    url = f"journal:{tmp_path}/s.journal"
    study = optuna.create_study(study_name="s", storage=open_storage(url))
    study.enqueue_trial({"g": 2.0})
    orphan = study.ask()  # its worker died before it recorded its lease: no lease, no heartbeat
    orphan.suggest_float("g", 0.0, 5.0)
    study = optuna.load_study(study_name="s", storage=open_storage(url))  # as the next sweep reads the file
    assert [t.number for t in tracked_running_trials(study)] == [orphan.number]  # a sweep waits for it
    # Within the grace period its worker may yet record its lease.
    assert reclaim_orphaned_trials(study, requeue_callback(3), grace_period=3600) == []
    assert [t.state for t in study.get_trials()] == [TrialState.RUNNING]
    assert reclaim_orphaned_trials(study, requeue_callback(3), grace_period=0) == [orphan.number]
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.WAITING]
    assert "left no lease within the 0 s grace period" in trials[0].user_attrs["error"]
    assert trials[1].params == {"g": 2.0} and trials[1].system_attrs["failed_trial"] == orphan.number
    assert reclaim_orphaned_trials(study, requeue_callback(3), grace_period=0) == []  # once only
