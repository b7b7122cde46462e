"""The Lightning pruning callback of a sweep job, bound to the trial the sweeper is running.

A job finds its trial in one of two ways. Under Hydra's basic launcher the job runs in the sweeper's own process,
inside :func:`active_trial`. Under hydra-submitit-launcher (``hydra/launcher=submitit_local`` or ``slurm``) the
job is another process: around each launch the sweeper also sets :data:`~bev360.study.trials.TRIAL_ENV`
(``<study name>:<trial number>``) and :data:`~bev360.study.trials.STORAGE_ENV` (the storage URL), which the job
inherits. The job then loads that trial from the storage (:func:`job_trial`), judged by the pruner of its own
``hydra.sweeper.pruner`` node. Its reports go to the storage, where the sweeper and the pruner read them.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import optuna
from optuna.trial import TrialState
from optuna_integration import PyTorchLightningPruningCallback

from bev360.registry import check_targets
from bev360.study.trials import STORAGE_ENV, TRIAL_ENV

_ACTIVE_TRIAL: list[optuna.Trial] = []


def build_pruner(node: Any, source: str = "hydra.sweeper.pruner") -> optuna.pruners.BasePruner:
    """The pruner a ``_target_`` node of ``optuna.pruners`` describes; null: ``NopPruner`` (no pruning).

    The node's targets are checked against the registry before anything is built (``source`` names the node in
    the error). Anything that builds, but not into an Optuna pruner, raises ``TypeError``.
    """
    from hydra.utils import instantiate

    if node is None:
        return optuna.pruners.NopPruner()
    check_targets(node, source=source)
    pruner = instantiate(node)
    if not isinstance(pruner, optuna.pruners.BasePruner):
        raise TypeError(f"{source} built a {type(pruner).__name__}, not an optuna pruner")
    return pruner


@contextmanager
def active_trial(trial: optuna.Trial, storage: str | None = None) -> Iterator[optuna.Trial]:
    """Make ``trial`` the one :class:`TrialPruning` callbacks built from config report to.

    In this process always. With ``storage`` (the study's URL), also in every process started meanwhile: the
    context sets :data:`~bev360.study.trials.TRIAL_ENV` and :data:`~bev360.study.trials.STORAGE_ENV` in this
    process's environment, which child processes inherit, and gives them back their earlier values (or unsets
    them) on exit. The URL goes through the environment because a command line is public (``ps``).
    """
    saved = {key: os.environ.get(key) for key in (STORAGE_ENV, TRIAL_ENV)}
    if storage is not None:
        os.environ[STORAGE_ENV] = storage
        os.environ[TRIAL_ENV] = f"{trial.study.study_name}:{trial.number}"
    _ACTIVE_TRIAL.append(trial)
    try:
        yield trial
    finally:
        _ACTIVE_TRIAL.pop()
        if storage is not None:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value


def current_trial() -> optuna.Trial:
    """The trial the sweeper is running right now.

    Inside :func:`active_trial`, that trial. Otherwise, in a job the sweeper launched into another process
    (:data:`~bev360.study.trials.TRIAL_ENV` set), the trial the variable names, loaded by :func:`job_trial`
    with the pruner of this Hydra job's ``hydra.sweeper.pruner``. Neither: ``RuntimeError``.
    """
    if _ACTIVE_TRIAL:
        return _ACTIVE_TRIAL[-1]
    if TRIAL_ENV in os.environ:
        return job_trial(os.environ)
    raise RuntimeError(
        "TrialPruning needs a running Optuna trial: it belongs to `hparams_search=...` runs of the Optuna "
        f"sweeper (whose jobs find their trial in this process or through ${TRIAL_ENV}); remove "
        "callbacks.optuna_pruning from the config otherwise"
    )


def job_trial(env: Mapping[str, str], pruner: optuna.pruners.BasePruner | None = None) -> optuna.Trial:
    """The RUNNING trial ``env[TRIAL_ENV]`` names, in the study stored at ``env[STORAGE_ENV]``, judged by ``pruner``.

    ``pruner`` None: the one this Hydra job's ``hydra.sweeper.pruner`` describes (outside a Hydra job,
    ``RuntimeError``), the node the sweeper built its own pruner from. ``trial.report`` and ``trial.should_prune`` on it read and write that storage, so the sweeper, which holds
    the trial, sees the job's reports. Raises ``ValueError`` naming the variable when its value is not
    ``<study name>:<trial number>``, when ``STORAGE_ENV`` is unset, when the storage holds no such study or trial,
    and when the trial is no longer RUNNING (the sweeper has ended it). A storage that cannot be read raises
    :class:`~bev360.study.StorageError`.
    """
    from bev360.study.storage import display_url, open_storage

    value = env[TRIAL_ENV]
    name, sep, number_text = value.rpartition(":")
    if not (sep and name and number_text.isascii() and number_text.isdigit()):
        raise ValueError(
            f"${TRIAL_ENV}={value!r} is not <study name>:<trial number>; the Optuna sweeper sets it for the jobs "
            "it launches: unset it to run outside a sweep"
        )
    number = int(number_text)
    url = env.get(STORAGE_ENV)
    if not url:
        raise ValueError(
            f"${TRIAL_ENV}={value!r} names a trial, but ${STORAGE_ENV} (the URL of its study's storage) is not "
            "set; the Optuna sweeper sets both for the jobs it launches: unset it to run outside a sweep"
        )
    if pruner is None:
        pruner = _job_pruner()
    storage = open_storage(url)
    where = f"{display_url(url)} (${STORAGE_ENV})"
    try:
        study_id = storage.get_study_id_from_name(name)
    except KeyError:
        raise ValueError(f"${TRIAL_ENV}={value!r}: {where} holds no study {name!r}") from None
    try:
        trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, number)
    except KeyError:
        raise ValueError(f"${TRIAL_ENV}={value!r}: study {name!r} in {where} has no trial {number}") from None
    state = storage.get_trial(trial_id).state
    if state != TrialState.RUNNING:
        raise ValueError(
            f"${TRIAL_ENV}={value!r}: trial {number} of study {name!r} is {state.name}, not RUNNING; only the "
            "job the sweeper launched for it, while the sweeper waits for it, reports to it"
        )
    study = optuna.load_study(study_name=name, storage=storage, pruner=pruner)
    return optuna.trial.Trial(study, trial_id)


def _job_pruner() -> optuna.pruners.BasePruner:
    """The pruner of this Hydra job's ``hydra.sweeper.pruner`` node: the one the sweeper built from it too."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        raise RuntimeError(
            f"${TRIAL_ENV}={os.environ[TRIAL_ENV]!r} names a sweep trial, but this process is not a Hydra job, "
            "whose hydra.sweeper.pruner would judge it; unset it to run outside a sweep"
        )
    node = HydraConfig.get().sweeper.get("pruner")
    return build_pruner(node, source="hydra.sweeper.pruner (in the trial's job)")


class TrialPruning(PyTorchLightningPruningCallback):
    """optuna-integration's Lightning pruning callback, bound to the running trial so config can build it.

    ``train(cfg)`` builds its callbacks from ``cfg.callbacks``, so an ``hparams_search`` config adds a
    ``callbacks.optuna_pruning`` node and this class picks the trial up from :func:`current_trial` (in the
    sweeper's process, or in a submitit job through the environment). After every (non-sanity) validation it
    reports ``monitor`` at step = epoch and raises ``optuna.TrialPruned`` when the pruner says so; the job
    returns that exception to the sweeper, which records the trial PRUNED.
    """

    def __init__(self, monitor: str = "val/iou_100") -> None:
        super().__init__(current_trial(), monitor=monitor)
