"""``python -m bev360.sweep [overrides]``: shorthand for ``python -m bev360.train hparams_search=gamma_optuna``.

The study itself is a Hydra sweeper (``conf/hparams_search/gamma_optuna.yaml``, keys under ``hydra.sweeper``);
another search is chosen with ``hparams_search=NAME`` as with ``bev360.train``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

DEFAULT_SEARCH = "gamma_optuna"


def study_argv(argv: Sequence[str]) -> list[str]:
    """``argv`` with ``hparams_search=gamma_optuna`` first unless it names a search already."""
    args = list(argv)
    if any(a.lstrip("+~").startswith("hparams_search=") for a in args):
        return args
    return [f"hparams_search={DEFAULT_SEARCH}", *args]


def main(argv: Sequence[str] | None = None) -> None:
    """Run (or resume) the study through ``bev360.train``'s Hydra entry point."""
    from bev360.cli import check_train_config, hydra_command
    from bev360.train import main as train_main

    args = study_argv(sys.argv[1:] if argv is None else argv)
    hydra_command(train_main, "train", checks=(check_train_config,), argv=args)


if __name__ == "__main__":
    main()
