"""The Lightning pruning callback of a sweep job, bound to the trial the sweeper is running."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import optuna
from optuna_integration import PyTorchLightningPruningCallback

_ACTIVE_TRIAL: list[optuna.Trial] = []


@contextmanager
def active_trial(trial: optuna.Trial) -> Iterator[optuna.Trial]:
    """Make ``trial`` the one :class:`TrialPruning` callbacks built from config report to."""
    _ACTIVE_TRIAL.append(trial)
    try:
        yield trial
    finally:
        _ACTIVE_TRIAL.pop()


def current_trial() -> optuna.Trial:
    """The trial the sweeper is running right now (inside :func:`active_trial`)."""
    if not _ACTIVE_TRIAL:
        raise RuntimeError(
            "TrialPruning needs a running Optuna trial: it belongs to `hparams_search=...` runs of the Optuna "
            "sweeper with the local launcher; remove callbacks.optuna_pruning from the config otherwise"
        )
    return _ACTIVE_TRIAL[-1]


class TrialPruning(PyTorchLightningPruningCallback):
    """optuna-integration's Lightning pruning callback, bound to the running trial so config can build it.

    ``train(cfg)`` builds its callbacks from ``cfg.callbacks``, so an ``hparams_search`` config adds a
    ``callbacks.optuna_pruning`` node and this class picks the trial up from :func:`active_trial`. After every
    (non-sanity) validation it reports ``monitor`` at step = epoch and raises ``optuna.TrialPruned`` when the
    pruner says so.
    """

    def __init__(self, monitor: str = "val/iou_100") -> None:
        super().__init__(current_trial(), monitor=monitor)
