"""The Optuna study behind ``hparams_search=...``: storage, search space, trials and pruning.

The Hydra Sweeper that drives it is ``hydra_plugins.bev360_optuna_sweeper.OptunaSweeper`` (Hydra only loads
sweepers from the ``hydra_plugins`` namespace); everything it does with Optuna lives here, so the report and
the tests use the same code. The pruning callback (``bev360.study.pruning``, which imports Lightning) is not
imported here, so reading a study stays light.
"""

from bev360.study.space import SearchSpace, SearchSpaceError, UnknownParamError, check_keys, hydra_value
from bev360.study.storage import (
    StorageError,
    default_storage,
    display_url,
    lease_dir,
    open_storage,
    storage_errors,
)
from bev360.study.trials import (
    FINISHED,
    LEASE_ATTR,
    RequeueTrial,
    WorkerLease,
    enqueue_missing,
    finished_trials,
    lease_is_held,
    print_study,
    reclaim_orphaned_trials,
    requeue_callback,
    tracked_running_trials,
    trial_rows,
    worker_tag,
)

__all__ = [
    "FINISHED",
    "LEASE_ATTR",
    "RequeueTrial",
    "SearchSpace",
    "SearchSpaceError",
    "StorageError",
    "UnknownParamError",
    "WorkerLease",
    "check_keys",
    "default_storage",
    "display_url",
    "enqueue_missing",
    "finished_trials",
    "hydra_value",
    "lease_dir",
    "lease_is_held",
    "open_storage",
    "print_study",
    "reclaim_orphaned_trials",
    "requeue_callback",
    "storage_errors",
    "tracked_running_trials",
    "trial_rows",
    "worker_tag",
]
