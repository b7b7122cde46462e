"""TrialPruning: the Lightning callback reports to the running trial and prunes one far below the median."""

from __future__ import annotations

from types import SimpleNamespace

import optuna
import pytest
import torch
from optuna.distributions import FloatDistribution

from bev360.study.pruning import TrialPruning, active_trial


def test_pruning_callback_prunes_a_trial_far_below_the_median():
    study = optuna.create_study(direction="maximize", pruner=optuna.pruners.MedianPruner(1, 0))
    dist = {"model.loss.gamma": FloatDistribution(0, 5)}
    for value in (0.8, 0.9):
        study.add_trial(
            optuna.trial.create_trial(
                params={"model.loss.gamma": 1.0},
                distributions=dist,
                value=value,
                intermediate_values={0: value},
            )
        )
    trainer = SimpleNamespace(sanity_checking=False, callback_metrics={"val/iou_100": torch.tensor(0.85)})
    module = SimpleNamespace(current_epoch=0)
    with pytest.raises(RuntimeError, match="running Optuna trial"):
        TrialPruning()
    good, bad = study.ask(), study.ask()
    with active_trial(good):
        TrialPruning("val/iou_100").on_validation_end(trainer, module)  # at the median: goes on
    trainer.callback_metrics["val/iou_100"] = torch.tensor(0.01)
    with active_trial(bad):
        callback = TrialPruning("val/iou_100")
        trainer.sanity_checking = True
        callback.on_validation_end(trainer, module)  # sanity checks are not reported
        assert study.trials[-1].intermediate_values == {}
        trainer.sanity_checking = False
        with pytest.raises(optuna.TrialPruned, match="pruned at epoch 0"):
            callback.on_validation_end(trainer, module)
    assert study.trials[-1].intermediate_values == {0: pytest.approx(0.01)}
