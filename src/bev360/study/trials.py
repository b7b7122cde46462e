"""Trials of a study: what counts as finished, enqueued points, worker leases and the trials of dead workers,
the trial table."""

from __future__ import annotations

import copy
import datetime
import fcntl
import os
import socket
import statistics
import uuid
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import optuna
from optuna.storages import RetryHeartbeatStaleTrialCallback
from optuna.trial import FrozenTrial, TrialState

from bev360.study.storage import DEFAULT_GRACE_S, display_url

#: States that count towards ``n_trials``.
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)


def finished_trials(study: optuna.Study) -> list[FrozenTrial]:
    """The trials that count towards ``n_trials`` (complete or pruned), by number."""
    return sorted(study.get_trials(deepcopy=False, states=FINISHED), key=lambda t: t.number)


#: The ``_target_`` of the pruning callback (``bev360.study.pruning.TrialPruning``), named here so the sweeper can
#: find its config node without importing Lightning.
TRIAL_PRUNING_TARGET = "bev360.study.pruning.TrialPruning"

#: The run record fields a trial run over several seeds (``hydra.sweeper.seeds``) averages into its attributes.
SEED_FIELDS = ("iou_100", "iou_50", "iou_20", "eff_score", "params_m")


@dataclass
class JobResult:
    """What one job of a trial came to, as the sweeper judges it: complete (with its objective), pruned, or fail
    (with the error text). A plain module's class: Hydra loads the sweeper's module outside ``sys.modules``."""

    outcome: Literal["complete", "pruned", "fail"]
    run_dir: Path | None = None
    value: float | None = None
    error: str | None = None
    headline: dict[str, Any] = field(default_factory=dict)  # the run record's score fields and stage
    record_error: str | None = None  # why the run record could not be read, for a complete job


def seed_statistics(results: Sequence[Mapping[str, Any]]) -> dict[str, tuple[float, float | None]]:
    """Mean and sample standard deviation (None for one seed) over the seeds' ``results`` of each of ``value``
    and :data:`SEED_FIELDS` that every result holds (a seed whose run record was unreadable has none)."""
    out: dict[str, tuple[float, float | None]] = {}
    for key in ("value", *SEED_FIELDS):
        values = [r.get(key) for r in results]
        if not values or any(v is None for v in values):
            continue
        numbers = [float(v) for v in values if v is not None]
        out[key] = (statistics.fmean(numbers), statistics.stdev(numbers) if len(numbers) > 1 else None)
    return out


def enqueue_missing(study: optuna.Study, points: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Enqueue each parameter set the study does not hold yet; returns those enqueued.

    A point counts as held by a waiting, running, complete or pruned trial; a point whose trial FAILED is
    enqueued again, so an interrupted or crashed start-up trial is retried when the study resumes.
    """
    held = []
    for trial in study.get_trials(deepcopy=False):
        if trial.state != TrialState.FAIL:
            held.append(dict(trial.params) or dict(trial.system_attrs.get("fixed_params", {})))
    added = []
    for point in points:
        point = dict(point)
        if any(all(h.get(k) == v for k, v in point.items()) for h in held):
            continue
        study.enqueue_trial(point)
        held.append(point)
        added.append(point)
    return added


def worker_tag() -> str:
    """``host:pid`` of this process, stored on each trial it runs."""
    return f"{socket.gethostname()}:{os.getpid()}"


#: Trial system attr naming the lease of the worker running it: ``{"host": ..., "file": path or None}``.
LEASE_ATTR = "bev360:lease"

#: The storage URL (it may hold a password) as the sweeper hands it to the processes it starts: its
#: ``hydra.sweeper.workers`` and, around each launch, the trial's job. The environment, never a command line.
STORAGE_ENV = "BEV360_SWEEPER_STORAGE"

#: ``<study name>:<trial number>``: the trial a sweep job reports to, set by the sweeper around each launch, so a
#: job in another process (a submitit job) finds its trial in the storage of :data:`STORAGE_ENV`.
TRIAL_ENV = "BEV360_SWEEPER_TRIAL"


class WorkerLease:
    """An exclusive ``flock`` on a lock file of this worker's own, held for as long as the worker runs trials.

    The kernel drops the lock when the process dies, however it dies (SIGKILL, OOM killer), so a RUNNING trial
    whose lease file is not locked has lost its worker; a pid alone cannot tell, since it may have been reused.
    ``directory`` None (a database server, shared by several machines) holds nothing: heartbeats cover those.
    """

    def __init__(self, directory: Path | None) -> None:
        self.path: Path | None = None
        self._fd: int | None = None
        if directory is None:
            return
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}.lock"
        self._fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o600)
        fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a fresh file: nobody else can hold it

    def attr(self) -> dict[str, Any]:
        """The value of :data:`LEASE_ATTR` for a trial this worker runs."""
        return {"host": socket.gethostname(), "worker": worker_tag(), "file": self.path and str(self.path)}

    def release(self) -> None:
        """Drop the lock and delete the file (the trials this worker ran are finished by now)."""
        if self._fd is None:
            return
        assert self.path is not None
        self.path.unlink(missing_ok=True)
        os.close(self._fd)  # closing the last descriptor releases the flock
        self._fd = None

    def __enter__(self) -> WorkerLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lease_is_held(path: str | Path) -> bool:
    """Whether some live process holds the lease file ``path`` (a missing file is held by nobody)."""
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


class RequeueTrial(RetryHeartbeatStaleTrialCallback):
    """Optuna's retry callback: a copy of the dead trial (same parameters) is queued, without the dead worker's
    lease, tag and error, at most ``max_retry`` times per original trial."""

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        trial = copy.copy(trial)
        trial.system_attrs = {k: v for k, v in trial.system_attrs.items() if k != LEASE_ATTR}
        trial.user_attrs = {k: v for k, v in trial.user_attrs.items() if k not in ("worker", "error")}
        super().__call__(study, trial)


def requeue_callback(max_retry: int) -> RequeueTrial:
    """The callback that re-queues a trial whose worker died (stale heartbeat or free lease)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return RequeueTrial(max_retry=max_retry)


def reclaim_orphaned_trials(
    study: optuna.Study,
    requeue: Callable[[optuna.Study, FrozenTrial], None],
    grace_period: float = DEFAULT_GRACE_S,
) -> list[int]:
    """Fail, and hand to ``requeue``, the RUNNING trials whose worker is gone; returns their numbers.

    Gone: on this host, the worker's lease file is held by nobody; anywhere, the trial has no lease at all and
    started more than ``grace_period`` seconds ago (its worker died between asking for the trial and recording
    its lease, the first thing a worker does, or the trial was asked for outside a sweep). No lease means no
    heartbeat either, so nothing else would ever end it: on a journal file the sweep would count it as running
    for good and run nothing. Trials with a lease but no lease file (a database server's) are left to heartbeats
    (``optuna.storages.fail_stale_trials``).
    """
    host = socket.gethostname()
    now = datetime.datetime.now()  # Optuna stamps trials with the local naive time
    reclaimed = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        lease = trial.system_attrs.get(LEASE_ATTR)
        if lease is None:
            started = trial.datetime_start
            if started is not None and (now - started).total_seconds() <= grace_period:
                continue  # its worker may be about to record its lease
            why = f"its worker left no lease within the {grace_period:g} s grace period"
        elif not isinstance(lease, dict) or not lease.get("file") or lease.get("host") != host:
            continue
        elif lease_is_held(lease["file"]):
            continue
        else:
            why = f"worker {lease.get('worker')} died (its lease {lease['file']} is free)"
        # Study has no public handle on its storage; optuna-integration's callbacks use `_storage` the same way.
        storage = study._storage
        try:
            storage.set_trial_user_attr(trial._trial_id, "error", why)
            if not storage.set_trial_state_values(trial._trial_id, TrialState.FAIL):
                continue
        except optuna.exceptions.UpdateFinishedTrialError:
            continue  # another worker got there first, or the trial just finished
        if isinstance(lease, dict) and lease.get("file"):
            Path(lease["file"]).unlink(missing_ok=True)
        requeue(study, copy.deepcopy(storage.get_trial(trial._trial_id)))
        reclaimed.append(trial.number)
    return reclaimed


def tracked_running_trials(study: optuna.Study) -> list[FrozenTrial]:
    """RUNNING trials whose worker's death would be noticed: a lease file, heartbeats on a database, or no lease at
    all (``reclaim_orphaned_trials`` takes it back once the grace period is over), so a sweep waits for them."""
    heartbeats = isinstance(study._storage, optuna.storages.RDBStorage) and bool(
        study._storage.get_heartbeat_interval()
    )
    out = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        lease = trial.system_attrs.get(LEASE_ATTR)
        if lease is None or (isinstance(lease, dict) and (lease.get("file") or heartbeats)):
            out.append(trial)
    return out


def trial_rows(study: optuna.Study) -> list[dict[str, Any]]:
    """One row per trial: number, state, parameters, objective value, IoUs, run dir and error."""
    trials = sorted(study.get_trials(deepcopy=False), key=lambda t: t.number)
    # A trial failed for its heartbeats cannot take an error attr any more; its queued copy names it.
    retried = {
        t.system_attrs["retry_history"][-1]: t.number for t in trials if t.system_attrs.get("retry_history")
    }
    rows = []
    for t in trials:
        row: dict[str, Any] = {"trial": t.number, "state": t.state.name, **t.params, "value": t.value}
        row.update({k: t.user_attrs.get(k) for k in ("iou_100", "iou_50", "iou_20", "run_dir", "error")})
        seeds = t.user_attrs.get("seed_results")
        # A trial run over several seeds (hydra.sweeper.seeds): its value and IoUs are means over n_seeds.
        row["n_seeds"] = len(seeds) if isinstance(seeds, list) else None
        row["iou_100_std"] = t.user_attrs.get("iou_100_std")
        if t.state == TrialState.FAIL and t.number in retried:
            row["error"] = (
                f"{row['error'] or 'worker stopped (no heartbeat)'}; queued again as trial {retried[t.number]}"
            )
        rows.append(row)
    return rows


def print_study(study: optuna.Study, storage: str, metric: str) -> None:
    """Print the trial table, the best trial and the dashboard command."""
    from rich.console import Console
    from rich.table import Table

    def fmt(v: Any) -> str:
        return "–" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v))

    rows = trial_rows(study)
    names = sorted({k for t in study.get_trials(deepcopy=False) for k in t.params})
    shown = display_url(storage)  # never a password (README "Sweeps and dashboards")
    seeded = any(row["n_seeds"] for row in rows)  # columns for the spread over seeds, when there is one
    table = Table(title=f"study {study.study_name} ({shown})")
    spread = ("seeds", "iou_100_std") if seeded else ()
    for col in ("trial", "state", *names, metric, "iou_100", *spread, "iou_50", "iou_20", "error"):
        table.add_column(col, justify="right" if col not in ("state", "error") else "left")
    for row in rows:
        cells = [row["trial"], row["state"], *(row.get(n) for n in names), row["value"], row["iou_100"]]
        cells += [row["n_seeds"], row["iou_100_std"]] if seeded else []
        cells += [row["iou_50"], row["iou_20"], (row["error"] or "")[:60] or None]
        table.add_row(*(fmt(c) for c in cells))
    console = Console()
    console.print(table)
    if study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        best = study.best_trial
        console.print(f"best: trial {best.number}, {metric} = {best.value:.4f}, params {best.params}")
    # the masked URL, with the password named as the environment variable the dashboard resolves in-process
    target = shown.replace(":***@", ":${oc.env:BEV360_STORAGE_PASSWORD}@") if shown != storage else storage
    console.print(f"dashboard: python -m bev360.study.dashboard --storage '{target}'", soft_wrap=True)
