"""The Optuna study behind ``hparams_search=...``: storage, search space, trials and pruning.

The Hydra Sweeper that drives it is ``hydra_plugins.bev360_optuna_sweeper.OptunaSweeper`` (Hydra only loads
sweepers from the ``hydra_plugins`` namespace); everything it does with Optuna lives here, so the report and
the tests use the same code. The pruning callback (``bev360.study.pruning``, which imports Lightning) is not
imported here, so reading a study stays light.
"""

from bev360.study.space import SearchSpace, SearchSpaceError, hydra_value
from bev360.study.storage import default_storage, open_storage
from bev360.study.trials import (
    FINISHED,
    enqueue_missing,
    fail_dead_local_trials,
    finished_trials,
    print_study,
    trial_rows,
    worker_tag,
)

__all__ = [
    "FINISHED",
    "SearchSpace",
    "SearchSpaceError",
    "default_storage",
    "enqueue_missing",
    "fail_dead_local_trials",
    "finished_trials",
    "hydra_value",
    "open_storage",
    "print_study",
    "trial_rows",
    "worker_tag",
]
