"""The schema of ``hydra.sweeper`` for the ``bev360_optuna`` sweeper, registered with Hydra's ConfigStore.

No ``from __future__ import annotations`` here: Hydra imports plugin modules outside ``sys.modules`` while it scans
them, and dataclasses then cannot resolve string annotations.
"""

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore


@dataclass
class OptunaSweeperConf:
    """Schema of ``hydra.sweeper`` (typed: a misspelt key or a wrong type fails at composition)."""

    _target_: str = "hydra_plugins.bev360_optuna_sweeper.sweeper.OptunaSweeper"
    # the sampler and pruner nodes reach the sweeper as config: it builds them (a sampler once per trial)
    _recursive_: bool = False
    study_name: str = "study"
    storage: str | None = None
    direction: str = "maximize"
    n_trials: int = 20
    sampler: Any = field(default_factory=lambda: {"_target_": "optuna.samplers.TPESampler"})
    pruner: Any = None
    params: dict[str, Any] | None = None
    enqueue: list[Any] = field(default_factory=list)
    workers: int = 1
    timeout: float | None = None
    max_failures: int | None = None
    #: null: one job per trial at the config's ``seed``. A list: each trial runs one job per seed (``seed=<s>``,
    #: in ``<subdir>/seed_<s>``), Optuna is told the mean objective, and each seed's result is kept in the trial's
    #: ``seed_results`` attribute. With several seeds the pruner sees the first seed's job only.
    seeds: list[int] | None = None
    #: database storages: seconds between a running trial's heartbeats, and the silence after which it is failed
    heartbeat_interval: int = 30
    grace_period: int = 120
    #: times a trial whose worker died (stale heartbeat, free lease) is queued again with the same parameters
    max_retry: int = 3
    #: seconds to wait for a SQLite file another process holds locked before the sweep stops (exit status 2)
    storage_timeout: float = 60.0
    #: set on the processes that ``workers`` starts; not for users
    worker: bool = False


ConfigStore.instance().store(
    group="hydra/sweeper", name="bev360_optuna", node=OptunaSweeperConf, provider="bev360"
)
