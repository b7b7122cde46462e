"""bev360's Optuna sweeper for Hydra: ``python -m bev360.train hparams_search=gamma_optuna``.

Hydra loads sweepers only from the ``hydra_plugins`` namespace, so the Sweeper class lives here; the study
logic it drives is ``bev360.study``.
"""
