"""Optuna studies over training runs: ``python -m bev360.sweep --spec sweeps/gamma_optuna.yaml [...] -- <overrides>``.

Optuna drives the Hydra Compose API and calls the same ``train(cfg)`` as ``python -m bev360.train``
(platform_notes.md §2.2; hydra-optuna-sweeper is not used, §2.1). Each trial composes ``conf/train.yaml`` with
the spec's overrides, the command-line overrides and the trial's parameters, runs in
``<paths.log_dir>/optuna/<study>/trial_<n>/`` and stores its headline numbers as user attributes.

Semantics:

- ``--n-trials N`` is the **total** number of finished (complete or pruned) trials the study should hold. A
  second call with the same study resumes it (``load_if_exists``) and runs only what is missing, so rerunning
  the same command after an interruption completes the study; raise N to extend it. Failed trials do not count
  (they are retried with new parameters) but the sweep gives up after ``--max-failures`` of them.
- A trial that raises is recorded FAIL with ``user_attrs["error"]`` and the sweep goes on.
- Storage: a SQLite file ``<log_dir>/optuna/<study>.db`` by default (one worker; what optuna-dashboard opens);
  ``journal:<path>`` for several workers on one machine (file-locked journal); any SQLAlchemy URL, e.g.
  ``postgresql+psycopg2://user@host/db``, for workers on several machines. SQLite with ``--workers`` > 1 is
  refused: concurrent writers hit "database is locked".
- The spec's ``enqueue`` list runs first, in order (Optuna's ``enqueue_trial``), so a short study still spans the
  range before the sampler takes over. A point is enqueued once per study; one whose trial failed is enqueued
  again when the study resumes.
- Trial ``n`` samples with ``seed + n``, so its parameters do not depend on how the study was split across
  calls or workers.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import optuna
import yaml
from omegaconf import DictConfig, OmegaConf, open_dict
from optuna.trial import FrozenTrial, TrialState
from optuna_integration import PyTorchLightningPruningCallback

from bev360.config import SWEEPS_DIR, compose_config
from bev360.record import METRICS_FILE, SCORE_FIELDS, RunRecord, read_record
from bev360.runs import resolved_config

log = logging.getLogger(__name__)

DEFAULT_SPEC = SWEEPS_DIR / "gamma_optuna.yaml"
DEFAULT_ENTRY = "bev360.train:train"
#: Numbers of a finished run copied into each trial's user attributes (from its run record, metrics.json).
TRIAL_ATTRS = SCORE_FIELDS
#: States that count towards ``n_trials``.
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)

TrainFn = Callable[[DictConfig], tuple[dict[str, Any], dict[str, Any]]]

_SAMPLERS = {
    "tpe": "TPESampler",
    "random": "RandomSampler",
    "gp": "GPSampler",
    "qmc": "QMCSampler",
    "cmaes": "CmaEsSampler",
}
_PRUNERS = {
    "median": "MedianPruner",
    "percentile": "PercentilePruner",
    "hyperband": "HyperbandPruner",
    "successive_halving": "SuccessiveHalvingPruner",
    "threshold": "ThresholdPruner",
    "patient": "PatientPruner",
    "nop": "NopPruner",
}
_SPEC_KEYS = {
    "study_name",
    "direction",
    "metric",
    "n_trials",
    "timeout",
    "max_failures",
    "storage",
    "overrides",
    "params",
    "sampler",
    "pruner",
    "enqueue",
}


class SweepSpecError(ValueError):
    """A study spec file that cannot be used; the message names the file, the key and the fix."""


# ---------------------------------------------------------------------------------------------------------
# Spec
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ParamSpec:
    """One searched parameter: a Hydra override key and its Optuna distribution."""

    name: str
    kind: str  # float | int | categorical
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: optuna.Trial) -> Any:
        """Draw this parameter for ``trial``."""
        if self.kind == "float":
            return trial.suggest_float(self.name, self.low, self.high, log=self.log, step=self.step)
        if self.kind == "int":
            return trial.suggest_int(
                self.name, int(self.low), int(self.high), log=self.log, step=int(self.step or 1)
            )
        return trial.suggest_categorical(self.name, list(self.choices))

    def override(self, value: Any) -> str:
        """The Hydra override that sets this parameter to ``value``."""
        return f"{self.name}={hydra_value(value)}"


@dataclass(frozen=True)
class SweepSpec:
    """An Optuna study over ``train(cfg)``: search space, sampler, pruner, objective and fixed overrides."""

    study_name: str
    params: tuple[ParamSpec, ...]
    direction: str = "maximize"
    metric: str = "val/iou_100"
    n_trials: int = 20
    timeout: float | None = None
    max_failures: int | None = None
    storage: str | None = None
    overrides: tuple[str, ...] = ()
    sampler: Mapping[str, Any] = field(default_factory=lambda: {"name": "TPESampler"})
    pruner: Mapping[str, Any] | None = None
    #: parameter sets the study runs first, in order (e.g. a spread of γ before TPE takes over)
    enqueue: tuple[Mapping[str, Any], ...] = ()
    source: str = "<spec>"


def hydra_value(value: Any) -> str:
    """``value`` written as a Hydra override value (floats keep full precision, None is null)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a study spec YAML (see sweeps/gamma_optuna.yaml for the keys)."""
    path = Path(path)
    if not path.is_file():
        raise SweepSpecError(
            f"{path}: no such study spec; pass --spec sweeps/gamma_optuna.yaml or a file of that form"
        )
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SweepSpecError(f"{path}: not valid YAML ({err})") from err
    return spec_from_dict(data, source=str(path))


def spec_from_dict(data: Any, source: str = "<spec>") -> SweepSpec:
    """Build a :class:`SweepSpec` from a parsed spec mapping, checking every key."""
    if not isinstance(data, Mapping):
        raise SweepSpecError(f"{source}: a study spec must be a mapping of keys {sorted(_SPEC_KEYS)}")
    unknown = sorted(set(data) - _SPEC_KEYS)
    if unknown:
        raise SweepSpecError(f"{source}: unknown key(s) {unknown}; valid keys are {sorted(_SPEC_KEYS)}")
    for key in ("study_name", "params"):
        if not data.get(key):
            raise SweepSpecError(f"{source}: `{key}` is required")
    direction = str(data.get("direction", "maximize"))
    if direction not in ("maximize", "minimize"):
        raise SweepSpecError(f"{source}: direction must be maximize or minimize, got {direction!r}")
    n_trials = data.get("n_trials", 20)
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise SweepSpecError(f"{source}: n_trials must be a positive integer, got {n_trials!r}")
    overrides = data.get("overrides") or []
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise SweepSpecError(
            f"{source}: overrides must be a list of Hydra override strings like `experiment=quickstart`"
        )
    params = data["params"]
    if not isinstance(params, Mapping):
        raise SweepSpecError(f"{source}: params must map an override key to {{type, low, high | choices}}")
    sampler = data.get("sampler") or {"name": "TPESampler"}
    pruner = data.get("pruner")
    for key, node in (("sampler", sampler), ("pruner", pruner)):
        if node is not None and (not isinstance(node, Mapping) or "name" not in node):
            raise SweepSpecError(f"{source}: `{key}` must be a mapping with a `name` (e.g. name: TPESampler)")
    param_specs = tuple(_param_from_dict(name, node, source) for name, node in params.items())
    spec = SweepSpec(
        study_name=str(data["study_name"]),
        params=param_specs,
        direction=direction,
        metric=str(data.get("metric", "val/iou_100")),
        n_trials=n_trials,
        timeout=None if data.get("timeout") is None else float(data["timeout"]),
        max_failures=None if data.get("max_failures") is None else int(data["max_failures"]),
        storage=data.get("storage"),
        overrides=tuple(overrides),
        sampler=dict(sampler),
        pruner=None if pruner is None else dict(pruner),
        enqueue=_enqueue_from_list(data.get("enqueue"), param_specs, source),
        source=source,
    )
    make_sampler(spec)  # fail now, naming the file, rather than in the first trial
    make_pruner(spec)
    return spec


def _param_from_dict(name: str, node: Any, source: str) -> ParamSpec:
    where = f"{source}: params.{name}"
    if not isinstance(node, Mapping) or "type" not in node:
        raise SweepSpecError(f"{where} must be a mapping with `type` (float, int or categorical)")
    kind = str(node["type"])
    allowed = {"float": {"type", "low", "high", "log", "step"}, "int": {"type", "low", "high", "log", "step"}}
    allowed["categorical"] = {"type", "choices"}
    if kind not in allowed:
        raise SweepSpecError(f"{where}: unknown type {kind!r}; use float, int or categorical")
    extra = sorted(set(node) - allowed[kind])
    if extra:
        raise SweepSpecError(
            f"{where}: key(s) {extra} do not apply to type {kind}; allowed: {sorted(allowed[kind])}"
        )
    if kind == "categorical":
        choices = node.get("choices")
        if not isinstance(choices, list) or not choices:
            raise SweepSpecError(f"{where}: categorical needs a non-empty `choices` list")
        if not all(c is None or isinstance(c, bool | int | float | str) for c in choices):
            raise SweepSpecError(
                f"{where}: choices must be null, booleans, numbers or strings, got {choices}"
            )
        return ParamSpec(name, kind, choices=tuple(choices))
    try:
        low, high = float(node["low"]), float(node["high"])
    except (KeyError, TypeError, ValueError) as err:
        raise SweepSpecError(f"{where}: {kind} needs numeric `low` and `high`") from err
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise SweepSpecError(f"{where}: need finite low <= high, got low={low}, high={high}")
    log_scale = bool(node.get("log", False))
    if log_scale and low <= 0:
        raise SweepSpecError(f"{where}: log scale needs low > 0, got {low}")
    step = node.get("step")
    if step is not None and log_scale:
        raise SweepSpecError(f"{where}: `step` and `log: true` cannot be combined (Optuna rule)")
    return ParamSpec(
        name, kind, low=low, high=high, log=log_scale, step=None if step is None else float(step)
    )


def _enqueue_from_list(node: Any, params: Sequence[ParamSpec], source: str) -> tuple[dict[str, Any], ...]:
    """Check the spec's ``enqueue`` list: each entry sets searched parameters to values inside their range."""
    if node is None:
        return ()
    by_name = {p.name: p for p in params}
    if not isinstance(node, list):
        raise SweepSpecError(
            f"{source}: enqueue must be a list of parameter mappings, e.g. [{{model.loss.gamma: 0.0}}]"
        )
    entries = []
    for index, entry in enumerate(node):
        where = f"{source}: enqueue[{index}]"
        if not isinstance(entry, Mapping) or not entry:
            raise SweepSpecError(f"{where} must be a non-empty mapping of searched parameters to values")
        unknown = sorted(set(entry) - set(by_name))
        if unknown:
            raise SweepSpecError(
                f"{where}: {unknown} are not searched parameters; params are {sorted(by_name)}"
            )
        for name, value in entry.items():
            param = by_name[name]
            if param.kind == "categorical":
                if value not in param.choices:
                    raise SweepSpecError(f"{where}: {name}={value!r} is not one of {list(param.choices)}")
            elif (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not param.low <= value <= param.high
            ):
                raise SweepSpecError(
                    f"{where}: {name}={value!r} must be a number in [{param.low}, {param.high}]"
                )
        entries.append({k: (float(v) if by_name[k].kind == "float" else v) for k, v in entry.items()})
    return tuple(entries)


def _optuna_class(
    module: Any, aliases: Mapping[str, str], node: Mapping[str, Any], what: str, source: str
) -> Any:
    name = str(node["name"])
    cls = getattr(module, aliases.get(name.lower(), name), None)
    if cls is None or not isinstance(cls, type):
        valid = sorted(set(aliases) | set(aliases.values()))
        raise SweepSpecError(f"{source}: unknown {what} {name!r}; valid names: {valid}")
    return cls


def make_sampler(spec: SweepSpec, trial_number: int | None = None) -> optuna.samplers.BaseSampler:
    """The spec's sampler; with a seed, trial ``n`` gets ``seed + n`` (reproducible across resumes and workers)."""
    node = dict(spec.sampler)
    cls = _optuna_class(optuna.samplers, _SAMPLERS, node, "sampler", spec.source)
    if cls is optuna.samplers.GridSampler:
        raise SweepSpecError(f"{spec.source}: use the Hydra multirun grid (sweeps/gamma_grid.yaml) for grids")
    kwargs = {k: v for k, v in node.items() if k != "name"}
    if trial_number is not None and kwargs.get("seed") is not None:
        kwargs["seed"] = int(kwargs["seed"]) + trial_number
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise SweepSpecError(
            f"{spec.source}: sampler {cls.__name__} rejects its arguments {kwargs}: {err}"
        ) from err


def make_pruner(spec: SweepSpec) -> optuna.pruners.BasePruner:
    """The spec's pruner (NopPruner when the spec has none)."""
    if spec.pruner is None:
        return optuna.pruners.NopPruner()
    node = dict(spec.pruner)
    cls = _optuna_class(optuna.pruners, _PRUNERS, node, "pruner", spec.source)
    kwargs = {k: v for k, v in node.items() if k != "name"}
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise SweepSpecError(
            f"{spec.source}: pruner {cls.__name__} rejects its arguments {kwargs}: {err}"
        ) from err


# ---------------------------------------------------------------------------------------------------------
# Storage and study
# ---------------------------------------------------------------------------------------------------------


def default_storage(log_dir: str | Path, study_name: str) -> str:
    """The default storage URL: a SQLite file ``<log_dir>/optuna/<study>.db``."""
    return f"sqlite:///{Path(log_dir).resolve() / 'optuna' / f'{study_name}.db'}"


def open_storage(url: str, workers: int = 1) -> optuna.storages.BaseStorage:
    """Open ``url``: ``sqlite:///``, ``journal:<file>`` or any SQLAlchemy database URL (PostgreSQL, MySQL)."""
    if url.startswith("journal:"):
        path = Path(url.removeprefix("journal:").removeprefix("//"))
        path.parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

        return optuna.storages.JournalStorage(
            JournalFileBackend(str(path), lock_obj=JournalFileOpenLock(str(path)))
        )
    if url.startswith("sqlite:"):
        if workers > 1:
            raise ValueError(
                f"--storage {url}: SQLite does not take {workers} concurrent writers reliably (database is locked); "
                "use --storage journal:logs/optuna/<study>.journal on one machine, or a PostgreSQL URL "
                "(postgresql+psycopg2://user@host/db) for several"
            )
        db = url.removeprefix("sqlite:///")
        if db and db != ":memory:":
            Path(db).parent.mkdir(parents=True, exist_ok=True)
        # a generous busy timeout: optuna-dashboard may read the file while a trial writes
        return _rdb_storage(url, {"connect_args": {"timeout": 60}})
    if "://" not in url:
        raise ValueError(
            f"--storage {url!r}: not a storage URL; use sqlite:///file.db, journal:file.journal or "
            "postgresql+psycopg2://user@host:port/db"
        )
    return _rdb_storage(url, {"pool_pre_ping": True})


def _rdb_storage(url: str, engine_kwargs: dict[str, Any]) -> optuna.storages.RDBStorage:
    # Heartbeats let a worker mark trials of a crashed machine FAIL so that they stop counting as running.
    # heartbeat_interval has been "experimental" since optuna 2.9; silence the warning on every open
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            url, engine_kwargs=engine_kwargs, heartbeat_interval=30, grace_period=120
        )


@dataclass(frozen=True)
class SweepPlan:
    """One sweep invocation: the spec plus what the command line resolved (study, storage, target, paths)."""

    spec: SweepSpec
    study_name: str
    storage: str
    n_trials: int
    overrides: tuple[str, ...]
    log_dir: Path
    timeout: float | None = None
    max_failures: int = 20
    workers: int = 1
    entry: str = DEFAULT_ENTRY

    @property
    def study_dir(self) -> Path:
        """``<log_dir>/optuna/<study>``: the trials' run dirs and the workers' logs."""
        return self.log_dir / "optuna" / self.study_name

    def run_dir(self, trial_number: int) -> Path:
        """The output dir of trial ``trial_number``."""
        return self.study_dir / f"trial_{trial_number}"


def plan_sweep(
    spec: SweepSpec,
    *,
    n_trials: int | None = None,
    storage: str | None = None,
    study_name: str | None = None,
    workers: int = 1,
    timeout: float | None = None,
    max_failures: int | None = None,
    overrides: Sequence[str] = (),
    entry: str = DEFAULT_ENTRY,
) -> SweepPlan:
    """Resolve a sweep: compose the base config once (bad overrides fail here) and pick the storage."""
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    base = (*spec.overrides, *overrides)
    cfg = compose_config("train", base, job_num=0)
    log_dir = Path(str(cfg.paths.log_dir)).resolve()
    name = study_name or spec.study_name
    n = spec.n_trials if n_trials is None else n_trials
    if n < 1:
        raise ValueError(f"--n-trials must be >= 1, got {n}")
    return SweepPlan(
        spec=spec,
        study_name=name,
        storage=storage or spec.storage or default_storage(log_dir, name),
        n_trials=n,
        overrides=base,
        log_dir=log_dir,
        timeout=spec.timeout if timeout is None else timeout,
        max_failures=max_failures if max_failures is not None else (spec.max_failures or n),
        workers=workers,
        entry=entry,
    )


def open_study(plan: SweepPlan, create: bool = True) -> optuna.Study:
    """Create or load the plan's study (``load_if_exists``); refuses a stored study of the other direction."""
    storage = open_storage(plan.storage, workers=plan.workers)
    sampler, pruner = make_sampler(plan.spec), make_pruner(plan.spec)
    if create:
        study = optuna.create_study(
            study_name=plan.study_name,
            storage=storage,
            sampler=sampler,
            pruner=pruner,
            direction=plan.spec.direction,
            load_if_exists=True,
        )
    else:
        study = optuna.load_study(study_name=plan.study_name, storage=storage, sampler=sampler, pruner=pruner)
    if study.direction.name.lower() != plan.spec.direction:
        raise ValueError(
            f"study {plan.study_name!r} in {plan.storage} was created to {study.direction.name.lower()}, the spec "
            f"{plan.spec.source} says {plan.spec.direction}; use another --study name"
        )
    if create:
        enqueue_missing(study, plan.spec.enqueue)
    if "overrides" not in study.user_attrs:
        study.set_user_attr("overrides", list(plan.overrides))
        study.set_user_attr("metric", plan.spec.metric)
    elif list(study.user_attrs["overrides"]) != list(plan.overrides):
        log.warning(
            f"study {plan.study_name!r} was started with overrides {study.user_attrs['overrides']}, "
            f"this call uses {list(plan.overrides)}: its trials are not comparable"
        )
    return study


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


def finished_trials(study: optuna.Study) -> list[FrozenTrial]:
    """The trials that count towards ``n_trials`` (complete or pruned), by number."""
    return sorted(study.get_trials(deepcopy=False, states=FINISHED), key=lambda t: t.number)


def _worker_tag() -> str:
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


# ---------------------------------------------------------------------------------------------------------
# Configs and the pruning callback
# ---------------------------------------------------------------------------------------------------------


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
    """The trial the sweep is running right now (inside :func:`active_trial`)."""
    if not _ACTIVE_TRIAL:
        raise RuntimeError(
            "TrialPruning needs a running Optuna trial: it is added by `python -m bev360.sweep`, "
            "not by `python -m bev360.train`; remove callbacks.optuna_pruning from the config"
        )
    return _ACTIVE_TRIAL[-1]


class TrialPruning(PyTorchLightningPruningCallback):
    """optuna-integration's Lightning pruning callback, bound to the running trial so config can build it.

    ``train(cfg)`` builds callbacks from ``cfg.callbacks`` and takes no callback objects, so the sweep adds a
    ``callbacks.optuna_pruning`` node and this class picks the trial up from :func:`active_trial`. After every
    (non-sanity) validation it reports ``monitor`` at step = epoch and raises ``optuna.TrialPruned`` when the
    pruner says so. optuna-integration 5.0 imports ``lightning.pytorch``, so it is a real ``lightning`` callback.
    """

    def __init__(self, monitor: str = "val/iou_100") -> None:
        super().__init__(current_trial(), monitor=monitor)


def _sweep_config(cfg: DictConfig, plan: SweepPlan, trial_number: int) -> None:
    """Add the pruning callback and the W&B grouping to a composed trial config (in place)."""
    with open_dict(cfg):
        if plan.spec.pruner is not None:
            if cfg.get("callbacks") is None:
                cfg.callbacks = {}
            cfg.callbacks.optuna_pruning = {
                "_target_": "bev360.sweep.TrialPruning",
                "monitor": plan.spec.metric,
            }
        wandb = OmegaConf.select(cfg, "logger.wandb", default=None)
        if isinstance(wandb, DictConfig):
            # one W&B group per study, so a workspace shows the study's trials together
            wandb.group = plan.study_name
            wandb.job_type = "sweep"
            wandb.name = f"{plan.study_name}/trial_{trial_number}"


def write_config_snapshot(cfg: DictConfig, run_dir: Path, overrides: Sequence[str]) -> Path:
    """Write ``config.yaml`` (resolved) and Hydra's ``.hydra/{config,overrides}.yaml`` into ``run_dir``."""
    hydra_dir = run_dir / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    unresolved = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    (hydra_dir / "config.yaml").write_text(OmegaConf.to_yaml(unresolved))
    (hydra_dir / "overrides.yaml").write_text(yaml.safe_dump(list(overrides)))
    path = run_dir / "config.yaml"
    path.write_text(yaml.safe_dump(resolved_config(cfg), sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------------------
# Trials and workers
# ---------------------------------------------------------------------------------------------------------


class SurplusTrialError(RuntimeError):
    """Another worker started the last trial the study needed first; this trial is not run."""


def load_entry(entry: str) -> TrainFn:
    """The function ``module:attr`` each trial calls with its config (default ``bev360.train:train``)."""
    module, sep, attr = entry.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"--entry {entry!r}: expected module:function, e.g. {DEFAULT_ENTRY}")
    fn = getattr(importlib.import_module(module), attr, None)
    if not callable(fn):
        raise ValueError(f"--entry {entry!r}: {module} has no function {attr!r}")
    return fn


class TrialObjective:
    """The objective of one trial: compose, snapshot, ``train(cfg)``, return the metric, record the run."""

    def __init__(self, plan: SweepPlan, train_fn: TrainFn) -> None:
        self.plan = plan
        self.train_fn = train_fn
        self.surplus = False
        self.failed = False

    def __call__(self, trial: optuna.Trial) -> float:
        """Run trial ``trial`` and return its objective value."""
        plan = self.plan
        trial.set_user_attr("worker", _worker_tag())
        ahead = [
            t
            for t in trial.study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING))
            if t.number < trial.number
        ]
        if len(ahead) >= plan.n_trials:
            self.surplus = True
            message = f"surplus: the study already had {len(ahead)} finished or running trials (target {plan.n_trials})"
            trial.set_user_attr("error", message)
            raise SurplusTrialError(message)
        # Reseeding per trial number makes trial n's draw independent of resumes and worker interleaving.
        trial.study.sampler = make_sampler(plan.spec, trial_number=trial.number)
        params = {p.name: p.suggest(trial) for p in plan.spec.params}
        run_dir = plan.run_dir(trial.number)
        trial.set_user_attr("run_dir", str(run_dir))
        try:
            overrides = [*plan.overrides, *(p.override(params[p.name]) for p in plan.spec.params)]
            cfg = compose_config("train", overrides, run_dir=run_dir, job_num=trial.number)
            _sweep_config(cfg, plan, trial.number)
            write_config_snapshot(cfg, run_dir, overrides)
            with active_trial(trial):
                metrics, _ = self.train_fn(cfg)
            value = _objective_value(metrics, plan.spec.metric)
            for key, val in _run_record(run_dir, metrics).items():
                trial.set_user_attr(key, val)
            return value
        except optuna.TrialPruned:
            raise
        except SystemExit as err:
            # Lightning answers Ctrl-C with exit(1); Optuna records only exceptions and KeyboardInterrupt as FAIL
            # and would leave this trial RUNNING (counted as running) for good.
            trial.set_user_attr("error", f"interrupted (SystemExit {err.code})")
            raise KeyboardInterrupt from err
        except Exception as err:
            self.failed = True
            trial.set_user_attr("error", f"{type(err).__name__}: {err}"[:2000])
            raise


def _objective_value(metrics: Mapping[str, Any], name: str) -> float:
    if name not in metrics:
        raise KeyError(
            f"objective metric {name!r} was not returned by train(cfg); returned keys: {sorted(metrics)}"
        )
    return float(metrics[name])


def _run_record(run_dir: Path, metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The run's headline numbers and stage: its run record when train wrote one, else the returned metrics."""
    path = run_dir / METRICS_FILE
    if path.is_file():
        record = read_record(path)  # a bad file fails the trial, with the file and the fix in its error
    else:
        returned = {key: metrics[key] for key in (*TRIAL_ATTRS, "stage") if key in metrics}
        record = RunRecord.from_dict(returned, source="the metrics train(cfg) returned")
    return record.headline((*TRIAL_ATTRS, "stage"))


def run_worker(plan: SweepPlan, train_fn: TrainFn | None = None) -> optuna.Study:
    """Run trials until the study holds ``plan.n_trials`` finished ones (or timeout / too many failures)."""
    train_fn = train_fn or load_entry(plan.entry)
    study = open_study(plan)
    start, failures = time.monotonic(), 0
    while True:
        fail_dead_local_trials(study)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)
        busy = len(study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING)))
        if busy >= plan.n_trials:
            break
        if plan.timeout is not None and time.monotonic() - start >= plan.timeout:
            log.info(f"timeout of {plan.timeout:.0f} s reached; rerun the same command to continue the study")
            break
        if failures >= plan.max_failures:
            log.error(f"{failures} trials failed in this call (--max-failures {plan.max_failures}); stopping")
            break
        objective = TrialObjective(plan, train_fn)
        study.optimize(objective, n_trials=1, catch=(Exception,), gc_after_trial=True)
        if objective.surplus:
            break
        failures += objective.failed
    return study


def run_sweep(plan: SweepPlan, train_fn: TrainFn | None = None) -> optuna.Study:
    """Run the plan in this process (one worker) or in ``plan.workers`` processes sharing the storage."""
    if plan.workers == 1:
        return run_worker(plan, train_fn)
    if not Path(plan.spec.source).is_file():
        raise ValueError(
            f"--workers {plan.workers}: the workers re-read the spec, but {plan.spec.source} is no file"
        )
    open_study(plan)  # create the study (and the database schema) once, before the workers race for it
    _prepare_data(plan)
    plan.study_dir.mkdir(parents=True, exist_ok=True)
    procs = []
    for index in range(plan.workers):
        log_path = plan.study_dir / f"worker_{index}.log"
        with open(log_path, "ab") as out:
            procs.append(
                (
                    index,
                    log_path,
                    subprocess.Popen(
                        _worker_command(plan),
                        stdout=out,
                        stderr=subprocess.STDOUT,
                        env=_worker_env(plan, index),
                    ),
                )
            )
    log.info(f"{plan.workers} workers started; logs: {plan.study_dir}/worker_<i>.log")
    crashed = [(i, p) for i, p, proc in procs if proc.wait() != 0]
    if crashed:
        raise RuntimeError(
            f"sweep worker(s) {[i for i, _ in crashed]} exited with an error; see {[str(p) for _, p in crashed]}"
        )
    return open_study(plan, create=False)


def _worker_command(plan: SweepPlan) -> list[str]:
    cmd = [sys.executable, "-m", "bev360.sweep", "--spec", plan.spec.source, "--study", plan.study_name]
    cmd += ["--storage", plan.storage, "--n-trials", str(plan.n_trials), "--workers", "1", "--child"]
    cmd += ["--max-failures", str(plan.max_failures), "--entry", plan.entry]
    if plan.timeout is not None:
        cmd += ["--timeout", str(plan.timeout)]
    # the spec's overrides are read again from --spec; pass only the command line's
    return [*cmd, "--", *plan.overrides[len(plan.spec.overrides) :]]


def _worker_env(plan: SweepPlan, index: int) -> dict[str, str]:
    env = dict(os.environ)
    # Share the CPU instead of oversubscribing it K times over.
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // plan.workers)))
    gpus = _cuda_device_count()
    if gpus > 1 and "CUDA_VISIBLE_DEVICES" not in os.environ:
        env["CUDA_VISIBLE_DEVICES"] = str(index % gpus)
    return env


def _cuda_device_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _prepare_data(plan: SweepPlan) -> None:
    """Generate the synthetic dataset once, so K workers' first trials do not all write it at the same time."""
    from hydra.utils import instantiate

    cfg = compose_config("train", plan.overrides, job_num=0)
    datamodule = instantiate(cfg.data)
    if hasattr(datamodule, "prepare_data"):
        datamodule.prepare_data()


# ---------------------------------------------------------------------------------------------------------
# Report and command line
# ---------------------------------------------------------------------------------------------------------


def trial_rows(study: optuna.Study) -> list[dict[str, Any]]:
    """One row per trial: number, state, parameters, objective value, IoUs, run dir and error."""
    rows = []
    for t in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        row: dict[str, Any] = {"trial": t.number, "state": t.state.name, **t.params, "value": t.value}
        row.update({k: t.user_attrs.get(k) for k in ("iou_100", "iou_50", "iou_20", "run_dir", "error")})
        rows.append(row)
    return rows


def print_study(study: optuna.Study, plan: SweepPlan) -> None:
    """Print the trial table and the best trial."""
    from rich.console import Console
    from rich.table import Table

    def fmt(v: Any) -> str:
        return "–" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v))

    names = [p.name for p in plan.spec.params]
    table = Table(title=f"study {plan.study_name} ({plan.storage})")
    for col in ("trial", "state", *names, plan.spec.metric, "iou_100", "iou_50", "iou_20", "error"):
        table.add_column(col, justify="right" if col not in ("state", "error") else "left")
    for row in trial_rows(study):
        cells = [row["trial"], row["state"], *(row.get(n) for n in names), row["value"]]
        cells += [row["iou_100"], row["iou_50"], row["iou_20"], (row["error"] or "")[:60] or None]
        table.add_row(*(fmt(c) for c in cells))
    console = Console()
    console.print(table)
    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if done:
        best = study.best_trial
        console.print(
            f"best: trial {best.number}, {plan.spec.metric} = {best.value:.4f}, params {best.params}"
        )
    console.print(f"dashboard: optuna-dashboard {plan.storage.removeprefix('journal:')}", soft_wrap=True)


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m bev360.sweep`` argument parser."""
    p = argparse.ArgumentParser(
        prog="python -m bev360.sweep",
        description="Run or resume an Optuna study of train(cfg); arguments after `--` are Hydra overrides.",
    )
    p.add_argument(
        "--spec", default=str(DEFAULT_SPEC), help="study spec YAML (default: sweeps/gamma_optuna.yaml)"
    )
    p.add_argument("--n-trials", type=int, default=None, help="total finished trials the study should hold")
    p.add_argument(
        "--storage", default=None, help="sqlite:///f.db | journal:f.journal | postgresql+psycopg2://..."
    )
    p.add_argument("--study", default=None, help="study name (default: the spec's study_name)")
    p.add_argument(
        "--workers", type=int, default=1, help="worker processes on this machine sharing the storage"
    )
    p.add_argument("--timeout", type=float, default=None, help="start no new trial after this many seconds")
    p.add_argument(
        "--max-failures", type=int, default=None, help="stop after this many failed trials (default N)"
    )
    p.add_argument("--entry", default=DEFAULT_ENTRY, help="module:function each trial calls with its config")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)  # a worker started by --workers
    p.add_argument("overrides", nargs="*", help="Hydra overrides for every trial, after `--`")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    from hydra.errors import HydraException

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] %(message)s")
    try:
        plan = plan_sweep(
            load_spec(args.spec),
            n_trials=args.n_trials,
            storage=args.storage,
            study_name=args.study,
            workers=args.workers,
            timeout=args.timeout,
            max_failures=args.max_failures,
            overrides=args.overrides,
            entry=args.entry,
        )
        if args.child:
            plan = replace(plan, workers=1)
        open_storage(
            plan.storage, workers=plan.workers
        )  # refuse SQLite for several workers before anything runs
        load_entry(plan.entry)
    except (ValueError, HydraException) as err:
        # bad spec, overrides, storage or entry: say what is wrong, no traceback
        print(f"bev360.sweep: {err}", file=sys.stderr)
        return 2
    try:
        study = run_sweep(plan)
    except KeyboardInterrupt:
        print("bev360.sweep: interrupted; run the same command again to resume the study", file=sys.stderr)
        return 130
    if not args.child:
        print_study(study, plan)
    done = len(finished_trials(study))
    running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
    if done < plan.n_trials and running:
        log.info(f"{done} of {plan.n_trials} trials finished, {running} still running in other workers")
    if done + running >= plan.n_trials or plan.timeout is not None:
        return 0
    log.error(
        f"the study holds {done} of {plan.n_trials} finished trials; rerun the same command to continue"
    )
    return 1


if __name__ == "__main__":
    # Run the imported module, not this `__main__` copy: the pruning callback that `train` instantiates from
    # `bev360.sweep.TrialPruning` must see the trial registered by the same module object.
    from bev360 import sweep as _module

    sys.exit(_module.main())
