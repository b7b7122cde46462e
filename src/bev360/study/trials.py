"""Trials of a study: what counts as finished, enqueued points, trials whose worker died, the trial table."""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping, Sequence
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

#: States that count towards ``n_trials``.
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)


def finished_trials(study: optuna.Study) -> list[FrozenTrial]:
    """The trials that count towards ``n_trials`` (complete or pruned), by number."""
    return sorted(study.get_trials(deepcopy=False, states=FINISHED), key=lambda t: t.number)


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


def fail_dead_local_trials(study: optuna.Study) -> list[int]:
    """Mark FAIL the RUNNING trials whose worker process on this host is gone; returns their numbers.

    Heartbeats do the same for database storages after their grace period; the journal file has no heartbeat,
    and a killed process would otherwise leave a trial RUNNING for ever (and counted as running).
    """
    host = socket.gethostname()
    failed = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        tag = str(trial.user_attrs.get("worker", ""))
        trial_host, _, pid = tag.rpartition(":")
        if trial_host != host or not pid.isdigit() or _pid_alive(int(pid)):
            continue
        # Study has no public handle on its storage; optuna-integration's callbacks use `_storage` the same way.
        try:
            study._storage.set_trial_user_attr(trial._trial_id, "error", f"worker process {tag} died")
            study._storage.set_trial_state_values(trial._trial_id, TrialState.FAIL)
        except optuna.exceptions.UpdateFinishedTrialError:
            continue  # another worker of this host got there first
        failed.append(trial.number)
    return failed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def trial_rows(study: optuna.Study) -> list[dict[str, Any]]:
    """One row per trial: number, state, parameters, objective value, IoUs, run dir and error."""
    rows = []
    for t in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        row: dict[str, Any] = {"trial": t.number, "state": t.state.name, **t.params, "value": t.value}
        row.update({k: t.user_attrs.get(k) for k in ("iou_100", "iou_50", "iou_20", "run_dir", "error")})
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
    table = Table(title=f"study {study.study_name} ({storage})")
    for col in ("trial", "state", *names, metric, "iou_100", "iou_50", "iou_20", "error"):
        table.add_column(col, justify="right" if col not in ("state", "error") else "left")
    for row in rows:
        cells = [row["trial"], row["state"], *(row.get(n) for n in names), row["value"]]
        cells += [row["iou_100"], row["iou_50"], row["iou_20"], (row["error"] or "")[:60] or None]
        table.add_row(*(fmt(c) for c in cells))
    console = Console()
    console.print(table)
    if study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        best = study.best_trial
        console.print(f"best: trial {best.number}, {metric} = {best.value:.4f}, params {best.params}")
    console.print(f"dashboard: optuna-dashboard {storage.removeprefix('journal:')}", soft_wrap=True)
