"""Optuna studies over train(cfg) (bev360.sweep) and the Hydra multirun γ grid (sweeps/gamma_grid.yaml)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from optuna.distributions import FloatDistribution
from optuna.trial import TrialState

from bev360 import sweep
from bev360.record import SCORE_FIELDS, RecordError, RunRecord, read_record, write_record
from bev360.runs import CONFIG_DIR, instantiate_callbacks
from postgres import postgres_url  # noqa: F401  (pytest fixture)

REPO = CONFIG_DIR.parent
TESTS_DIR = Path(__file__).resolve().parent
PAPER_GAMMAS = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 2.0, 5.0]

#: A real but tiny training run: 40×40 BEV grid, 64×128 frames, one train and one val batch, no test.
TINY_TRAIN = [
    "debug=smoke",
    "grid.rows=40",
    "grid.cols=40",
    "grid.resolution=2.5",
    "trainer.limit_train_batches=1",
    "trainer.limit_val_batches=1",
    "test=false",
    "~logger",
    "callbacks=none",
]


def fake_train(cfg):
    """A stand-in for train(cfg): a smooth function of γ, written to metrics.json like the real one."""
    gamma = float(cfg.model.loss.gamma)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "calls.txt", "a") as f:  # one line per call: a trial run twice shows two
        f.write(f"{os.getpid()}\n")
    time.sleep(float(os.environ.get("FAKE_TRAIN_SLEEP", "0")))
    iou = 0.5 - 0.02 * (gamma - 1.5) ** 2
    for callback in instantiate_callbacks(cfg.get("callbacks")):
        if isinstance(callback, sweep.TrialPruning):  # as Lightning would after the first validation epoch
            metrics = {"val/iou_100": torch.tensor(iou)}
            callback.on_validation_end(
                SimpleNamespace(sanity_checking=False, callback_metrics=metrics),
                SimpleNamespace(current_epoch=0),
            )
    record = RunRecord(
        iou_100=iou, iou_50=iou + 0.1, iou_20=iou + 0.2, params_m=2.0, eff_score=50 * iou, stage="val"
    )
    write_record(out / "metrics.json", record)
    return {"val/iou_100": iou, "val/iou_50": iou + 0.1}, {}


def flaky_train(cfg):
    """Fails on trial 0 (as an out-of-memory run would), works afterwards."""
    if cfg.hydra.job.num == 0:
        raise RuntimeError("CUDA out of memory (simulated)")
    return fake_train(cfg)


def spec_dict(**changes):
    data = {
        "study_name": "gamma_test",
        "metric": "val/iou_100",
        "n_trials": 3,
        "params": {"model.loss.gamma": {"type": "float", "low": 0.0, "high": 5.0}},
        "sampler": {"name": "TPESampler", "seed": 0, "n_startup_trials": 2},
        "pruner": None,
        "overrides": ["debug=smoke"],
    }
    data.update(changes)
    return data


def write_spec(tmp_path, **changes) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(spec_dict(**changes)))
    return path


def plan_for(tmp_path, spec=None, **kwargs) -> sweep.SweepPlan:
    spec = spec or sweep.spec_from_dict(spec_dict())
    overrides = [f"paths.log_dir={tmp_path / 'logs'}", *kwargs.pop("overrides", [])]
    return sweep.plan_sweep(spec, overrides=overrides, **kwargs)


@pytest.fixture
def tiny_data(tiny_dataset) -> list[str]:
    """Overrides that point a run at the session's tiny synthetic dataset (tests/conftest.py)."""
    return [f"data.root={tiny_dataset}", "data.synthetic=null"]


# ------------------------------------------------------------------------------------------------- spec


def test_repository_spec_searches_gamma_with_tpe_and_median_pruning():
    spec = sweep.load_spec(sweep.DEFAULT_SPEC)
    assert spec.direction == "maximize" and spec.metric == "val/iou_100"
    (gamma,) = spec.params
    assert (gamma.name, gamma.kind, gamma.low, gamma.high) == ("model.loss.gamma", "float", 0.0, 5.0)
    assert isinstance(sweep.make_sampler(spec), optuna.samplers.TPESampler)
    assert isinstance(sweep.make_pruner(spec), optuna.pruners.MedianPruner)
    assert "experiment=quickstart" in spec.overrides
    # the first trials spread over γ's range before TPE takes over
    gammas = [e["model.loss.gamma"] for e in spec.enqueue]
    assert min(gammas) == 0.0 and max(gammas) == 5.0 and len(set(gammas)) == len(gammas) >= 3


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"gamma_range": [0, 5]}, "unknown key(s) ['gamma_range']"),
        ({"params": {}}, "`params` is required"),
        (
            {"params": {"model.loss.gamma": {"type": "uniform", "low": 0, "high": 5}}},
            "unknown type 'uniform'",
        ),
        ({"params": {"model.loss.gamma": {"type": "float", "low": 5, "high": 0}}}, "params.model.loss.gamma"),
        ({"params": {"model.optimizer.lr": {"type": "float", "low": 0, "high": 1, "log": True}}}, "low > 0"),
        ({"params": {"backbone": {"type": "categorical", "choices": []}}}, "non-empty `choices`"),
        ({"sampler": {"name": "FancySampler"}}, "unknown sampler 'FancySampler'"),
        ({"pruner": {"name": "median", "warmup": 3}}, "MedianPruner rejects"),
        ({"direction": "up"}, "maximize or minimize"),
        ({"n_trials": 0}, "positive integer"),
        ({"enqueue": {"model.loss.gamma": 1.0}}, "enqueue must be a list"),
        ({"enqueue": [{"model.loss.alpha": 1.0}]}, "enqueue[0]: ['model.loss.alpha'] are not searched"),
        (
            {"enqueue": [{"model.loss.gamma": 1.0}, {"model.loss.gamma": 7.0}]},
            "enqueue[1]: model.loss.gamma=7.0",
        ),
        ({"enqueue": [{}]}, "enqueue[0] must be a non-empty mapping"),
    ],
)
def test_bad_spec_names_the_file_and_key(tmp_path, changes, needle):
    path = write_spec(tmp_path, **changes)
    with pytest.raises(sweep.SweepSpecError) as err:
        sweep.load_spec(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_params_become_hydra_overrides_and_sampler_seed_follows_trial_number():
    spec = sweep.spec_from_dict(
        spec_dict(
            params={
                "model.loss.gamma": {"type": "float", "low": 0, "high": 5},
                "data.batch_size": {"type": "int", "low": 1, "high": 8, "step": 1},
                "backbone": {"type": "categorical", "choices": ["resnet18", "efficientnet_b0"]},
            }
        )
    )
    gamma, batch, backbone = spec.params
    assert gamma.override(0.1 + 0.2) == "model.loss.gamma=0.30000000000000004"  # full precision survives
    assert batch.override(4) == "data.batch_size=4" and backbone.override("resnet18") == "backbone=resnet18"
    assert sweep.hydra_value(None) == "null" and sweep.hydra_value(True) == "true"


def test_sqlite_refuses_several_workers_and_unknown_urls_are_explained(tmp_path):
    with pytest.raises(ValueError, match="journal:"):
        sweep.open_storage(f"sqlite:///{tmp_path}/s.db", workers=2)
    with pytest.raises(ValueError, match="not a storage URL"):
        sweep.open_storage("logs/optuna/study.db")
    journal = sweep.open_storage(f"journal:{tmp_path}/j/s.journal", workers=2)
    assert isinstance(journal, optuna.storages.JournalStorage)


# ------------------------------------------------------------------------------- studies (fast stand-in)


def test_resumed_study_completes_to_the_target_with_the_same_draws(tmp_path):
    plan2 = plan_for(tmp_path / "a", n_trials=2)
    first = sweep.run_sweep(plan2, train_fn=fake_train)
    before = {t.number: (t.params, t.value, t.datetime_complete) for t in first.trials}
    assert len(before) == 2
    resumed = sweep.run_sweep(plan_for(tmp_path / "a", n_trials=3), train_fn=fake_train)
    complete = resumed.get_trials(states=(TrialState.COMPLETE,))
    assert [t.number for t in complete] == [0, 1, 2]
    assert {n: (t.params, t.value, t.datetime_complete) for n, t in enumerate(complete[:2])} == before
    # rerunning a finished study runs nothing
    again = sweep.run_sweep(plan_for(tmp_path / "a", n_trials=3), train_fn=fake_train)
    assert len(again.trials) == 3
    # the same study in one go draws the same γ for each trial number
    straight = sweep.run_sweep(plan_for(tmp_path / "b", n_trials=3), train_fn=fake_train)
    assert [t.params for t in straight.trials] == [t.params for t in complete]
    for t in complete:
        run_dir = Path(t.user_attrs["run_dir"])
        assert run_dir == tmp_path / "a" / "logs" / "optuna" / "gamma_test" / f"trial_{t.number}"
        assert (run_dir / "calls.txt").read_text().count("\n") == 1
        assert t.user_attrs["iou_100"] == pytest.approx(t.value)
        assert set(sweep.TRIAL_ATTRS) <= set(t.user_attrs)
        snapshot = yaml.safe_load((run_dir / "config.yaml").read_text())
        assert snapshot["model"]["loss"]["gamma"] == pytest.approx(t.params["model.loss.gamma"])
        assert snapshot["paths"]["output_dir"] == str(run_dir)
        assert (
            "model.loss.gamma=" + repr(t.params["model.loss.gamma"])
            in (run_dir / ".hydra/overrides.yaml").read_text()
        )


def test_enqueued_parameters_run_first_once_even_across_resumes_and_extensions(tmp_path):
    spread = [{"model.loss.gamma": g} for g in (0.0, 5.0, 2.0)]
    spec = sweep.spec_from_dict(spec_dict(enqueue=spread))
    first = sweep.run_sweep(plan_for(tmp_path, spec=spec, n_trials=2), train_fn=fake_train)
    done = first.get_trials(states=(TrialState.COMPLETE,))
    assert [t.params["model.loss.gamma"] for t in done] == [0.0, 5.0]
    # the third enqueued point waits for the next call, which runs it before any sampled trial
    resumed = sweep.run_sweep(plan_for(tmp_path, spec=spec, n_trials=4), train_fn=fake_train)
    gammas = [t.params["model.loss.gamma"] for t in resumed.get_trials(states=(TrialState.COMPLETE,))]
    assert gammas[:3] == [0.0, 5.0, 2.0] and len(gammas) == 4
    assert gammas[3] not in (0.0, 5.0, 2.0)  # drawn by the sampler, not enqueued again
    assert not resumed.get_trials(states=(TrialState.WAITING,))
    # yet another call with the same spec enqueues nothing new and runs nothing
    again = sweep.run_sweep(plan_for(tmp_path, spec=spec, n_trials=4), train_fn=fake_train)
    assert len(again.trials) == 4


def test_an_enqueued_point_whose_trial_failed_is_retried_on_resume(tmp_path):
    spec = sweep.spec_from_dict(spec_dict(enqueue=[{"model.loss.gamma": 0.5}, {"model.loss.gamma": 4.0}]))
    plan = plan_for(tmp_path, spec=spec, n_trials=2)
    # trial 0 (γ = 0.5) fails, as a crash or a bad config would; the sweep goes on with γ = 4 and a draw
    first = sweep.run_sweep(plan, train_fn=flaky_train)
    assert [(t.state, t.params["model.loss.gamma"]) for t in first.trials[:2]] == [
        (TrialState.FAIL, 0.5),
        (TrialState.COMPLETE, 4.0),
    ]
    resumed = sweep.run_sweep(plan_for(tmp_path, spec=spec, n_trials=3), train_fn=fake_train)
    done = [t.params["model.loss.gamma"] for t in resumed.get_trials(states=(TrialState.COMPLETE,))]
    assert 0.5 in done and done.count(4.0) == 1 and len(done) == 3


def test_failed_trial_is_recorded_with_its_error_and_the_study_goes_on(tmp_path):
    study = sweep.run_sweep(plan_for(tmp_path, n_trials=2), train_fn=flaky_train)
    states = [t.state for t in study.trials]
    assert states == [TrialState.FAIL, TrialState.COMPLETE, TrialState.COMPLETE]
    assert study.trials[0].user_attrs["error"] == "RuntimeError: CUDA out of memory (simulated)"
    assert "error" not in study.trials[1].user_attrs


def test_trial_attrs_come_from_the_run_record_else_from_what_train_returned(tmp_path):
    run_dir = tmp_path / "trial_0"
    returned = {
        "val/iou_100": 0.25,
        "iou_100": 0.25,
        "iou_50": 0.3,
        "params_m": 2.0,
        "stage": "val",
        "steps": 9,
    }
    # No record written: the returned summary keys, checked like a record.
    assert sweep._run_record(run_dir, returned) == {
        "iou_100": 0.25,
        "iou_50": 0.3,
        "params_m": 2.0,
        "stage": "val",
    }
    with pytest.raises(RecordError, match="outside"):
        sweep._run_record(run_dir, {"iou_100": 25.0})
    # A record written before schema versions still gives the attributes; the file wins over the returned dict.
    run_dir.mkdir()
    (run_dir / "metrics.json").write_text(json.dumps({"iou_100": 0.4, "eff_score": 20.0, "stage": "test"}))
    assert sweep._run_record(run_dir, returned) == {"iou_100": 0.4, "eff_score": 20.0, "stage": "test"}
    assert sweep.TRIAL_ATTRS == SCORE_FIELDS


def test_a_broken_run_record_fails_the_trial_naming_the_file(tmp_path):
    def writes_half(cfg):
        path = Path(cfg.paths.output_dir) / "metrics.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text('{"iou_100": 0.3, ')  # cut short, as a full disk or an interrupted copy leaves a file
        return {"val/iou_100": 0.3}, {}

    study = sweep.run_sweep(plan_for(tmp_path, n_trials=1, max_failures=1), train_fn=writes_half)
    (trial,) = study.trials
    assert trial.state == TrialState.FAIL
    error = trial.user_attrs["error"]
    assert error.startswith("RecordError: ") and "malformed JSON" in error
    assert str(Path(trial.user_attrs["run_dir"]) / "metrics.json") in error


def test_sweep_stops_after_max_failures(tmp_path):
    def always_fails(cfg):
        raise ValueError("broken config")

    study = sweep.run_sweep(plan_for(tmp_path, n_trials=5, max_failures=2), train_fn=always_fails)
    assert [t.state for t in study.trials] == [TrialState.FAIL, TrialState.FAIL]


def test_trial_config_gets_pruning_callback_and_wandb_study_group(tmp_path):
    spec = sweep.spec_from_dict(spec_dict(pruner={"name": "median", "n_startup_trials": 1}))
    plan = plan_for(tmp_path, spec=spec, overrides=["logger=wandb"])
    cfg = sweep.compose_config("train", plan.overrides, run_dir=plan.run_dir(7), job_num=7)
    sweep._sweep_config(cfg, plan, 7)
    assert cfg.logger.wandb.group == "gamma_test" and cfg.logger.wandb.job_type == "sweep"
    assert cfg.callbacks.optuna_pruning == {"_target_": "bev360.sweep.TrialPruning", "monitor": "val/iou_100"}
    assert cfg.paths.output_dir == str(plan.run_dir(7)) and cfg.hydra.job.num == 7


def test_dead_worker_trial_is_failed_so_it_does_not_count(tmp_path):
    plan = plan_for(tmp_path, n_trials=1)
    study = sweep.open_study(plan)
    orphan = study.ask()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    orphan.set_user_attr("worker", f"{sweep.socket.gethostname()}:{int(dead.stdout)}")
    study = sweep.run_sweep(plan, train_fn=fake_train)
    assert [t.state for t in study.trials] == [TrialState.FAIL, TrialState.COMPLETE]
    assert "died" in study.trials[0].user_attrs["error"]


# ---------------------------------------------------------------------------------------------- pruning


def test_pruning_callback_prunes_a_trial_far_below_the_median(tmp_path):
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
        sweep.TrialPruning()
    good, bad = study.ask(), study.ask()
    with sweep.active_trial(good):
        sweep.TrialPruning("val/iou_100").on_validation_end(trainer, module)  # at the median: goes on
    trainer.callback_metrics["val/iou_100"] = torch.tensor(0.01)
    with sweep.active_trial(bad):
        callback = sweep.TrialPruning("val/iou_100")
        trainer.sanity_checking = True
        callback.on_validation_end(trainer, module)  # sanity checks are not reported
        assert study.trials[-1].intermediate_values == {}
        trainer.sanity_checking = False
        with pytest.raises(optuna.TrialPruned):
            callback.on_validation_end(trainer, module)
    assert study.trials[-1].intermediate_values == {0: pytest.approx(0.01)}


# ------------------------------------------------------------------------------------ real train(cfg)


def real_spec(**changes):
    return sweep.spec_from_dict(spec_dict(overrides=list(TINY_TRAIN), **changes))


def test_real_train_failure_is_recorded_failed_with_its_message(tmp_path, tiny_data):
    plan = plan_for(tmp_path, spec=real_spec(), n_trials=1, max_failures=1, overrides=tiny_data)
    study = sweep.open_study(plan)
    study.enqueue_trial({"model.loss.gamma": -1.0}, skip_if_exists=False)  # BEVLoss refuses γ < 0
    with pytest.warns(UserWarning, match="out of range"):
        study = sweep.run_sweep(plan)
    (trial,) = study.trials
    assert trial.state == TrialState.FAIL
    assert "gamma must be a finite number >= 0" in trial.user_attrs["error"]
    assert (Path(trial.user_attrs["run_dir"]) / "config.yaml").is_file()


@pytest.mark.slow
def test_real_study_of_two_trials_resumes_to_three(tmp_path, tiny_data):
    overrides = tiny_data
    first = sweep.run_sweep(plan_for(tmp_path, spec=real_spec(), n_trials=2, overrides=overrides))
    before = [(t.number, t.params, t.value, t.datetime_complete, t.user_attrs) for t in first.trials]
    assert [t.state for t in first.trials] == [TrialState.COMPLETE] * 2
    study = sweep.run_sweep(plan_for(tmp_path, spec=real_spec(), n_trials=3, overrides=overrides))
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(study.trials) == len(complete) == 3
    assert [(t.number, t.params, t.value, t.datetime_complete, t.user_attrs) for t in complete[:2]] == before
    for t in complete:
        metrics = read_record(Path(t.user_attrs["run_dir"]) / "metrics.json", legacy=False).to_dict()
        assert metrics["gamma"] == pytest.approx(t.params["model.loss.gamma"])
        assert 0.0 <= t.value <= 1.0 and t.user_attrs["iou_100"] == pytest.approx(metrics["iou_100"])
        assert (
            t.user_attrs["params_m"] == pytest.approx(metrics["params_m"]) and t.user_attrs["stage"] == "val"
        )


@pytest.mark.slow
def test_real_training_far_below_the_median_is_pruned_after_its_first_epoch(tmp_path, tiny_data):
    spec = real_spec(pruner={"name": "MedianPruner", "n_startup_trials": 1, "n_warmup_steps": 0})
    overrides = [*tiny_data, "trainer.max_epochs=3"]
    plan = plan_for(tmp_path, spec=spec, n_trials=2, overrides=overrides)
    study = sweep.open_study(plan)
    study.add_trial(
        optuna.trial.create_trial(
            params={"model.loss.gamma": 2.0},
            distributions={"model.loss.gamma": FloatDistribution(0, 5)},
            value=0.99,
            intermediate_values={0: 0.99, 1: 0.99, 2: 0.99},
        )
    )
    study = sweep.run_sweep(plan)
    trial = study.trials[1]
    assert trial.state == TrialState.PRUNED
    assert list(trial.intermediate_values) == [0]  # stopped after epoch 0 of 3
    assert not (Path(trial.user_attrs["run_dir"]) / "metrics.json").exists()


# ----------------------------------------------------------------------------------------- workers


def check_each_trial_ran_once(study, n_trials):
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == n_trials
    numbers = [t.number for t in complete]
    assert len(set(numbers)) == n_trials
    run_dirs = [t.user_attrs["run_dir"] for t in complete]
    assert len(set(run_dirs)) == n_trials
    for t in complete:
        assert t.intermediate_values == {0: pytest.approx(t.value)}
        assert Path(t.user_attrs["run_dir"]).name == f"trial_{t.number}"
        assert (Path(t.user_attrs["run_dir"]) / "calls.txt").read_text().count("\n") == 1
    for t in study.trials:
        if t.state != TrialState.COMPLETE:  # only a surplus start may be left over, and it never ran
            assert t.state == TrialState.FAIL and t.user_attrs["error"].startswith("surplus")
            assert "run_dir" not in t.user_attrs
    return {t.user_attrs["worker"] for t in complete}


def run_workers(tmp_path, monkeypatch, tiny_data, storage, n_trials, workers=2):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("FAKE_TRAIN_SLEEP", "2")
    # a pruner that never prunes: the workers' callbacks must report to their own running trial
    pruner = {"name": "MedianPruner", "n_startup_trials": 100}
    spec = sweep.load_spec(write_spec(tmp_path, n_trials=n_trials, pruner=pruner))
    overrides = tiny_data
    plan = plan_for(
        tmp_path,
        spec=spec,
        storage=storage,
        workers=workers,
        entry="test_sweep:fake_train",
        overrides=overrides,
    )
    return sweep.run_sweep(plan), plan


@pytest.mark.slow
def test_two_workers_on_postgresql_run_every_trial_exactly_once(
    tmp_path,
    monkeypatch,
    tiny_data,
    postgres_url,  # noqa: F811  (the fixture imported above)
):
    study, plan = run_workers(tmp_path, monkeypatch, tiny_data, postgres_url, n_trials=6)
    workers = check_each_trial_ran_once(study, 6)
    assert len(workers) == 2, f"both workers should have run trials, got {workers}"
    assert all((plan.study_dir / f"worker_{i}.log").is_file() for i in range(2))
    # the same command again (another machine joining late, or a rerun) finds the study complete
    rerun = sweep.run_sweep(replace(plan, workers=1), train_fn=fake_train)
    assert len(rerun.trials) == len(study.trials)


@pytest.mark.slow
def test_two_workers_on_a_journal_file_run_every_trial_exactly_once(tmp_path, monkeypatch, tiny_data):
    study, _ = run_workers(tmp_path, monkeypatch, tiny_data, f"journal:{tmp_path}/study.journal", n_trials=4)
    check_each_trial_ran_once(study, 4)


def test_command_line_runs_and_resumes_a_study(tmp_path, capsys):
    spec = write_spec(tmp_path, n_trials=2)
    storage = f"sqlite:///{tmp_path}/cli.db"
    argv = ["--spec", str(spec), "--storage", storage, "--study", "cli", "--entry", "test_sweep:fake_train"]
    assert sweep.main([*argv, "--", f"paths.log_dir={tmp_path}/logs"]) == 0
    assert sweep.main([*argv, "--n-trials", "3", "--", f"paths.log_dir={tmp_path}/logs"]) == 0
    study = optuna.load_study(study_name="cli", storage=storage)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 3
    out = capsys.readouterr().out
    assert "study cli" in out and "best: trial" in out and f"optuna-dashboard {storage}" in out
    assert sweep.main([*argv, "--", "no_such_group=oops"]) == 2  # bad overrides fail before any trial
    assert len(optuna.load_study(study_name="cli", storage=storage).trials) == 3


# -------------------------------------------------------------------------------------- Hydra grid


def grid_jobs(*cli_overrides):
    """The job override lists Hydra's BasicSweeper makes from sweeps/gamma_grid.yaml plus CLI overrides."""
    with initialize_config_dir(config_dir=str(REPO / "sweeps"), version_base="1.3"):
        cfg = compose(
            "gamma_grid", overrides=[f"hydra.searchpath=[file://{CONFIG_DIR}]"], return_hydra_config=True
        )
    assert cfg.hydra.mode.name == "MULTIRUN" and cfg.task_name == "gamma_grid"
    params = [f"{key}={value}" for key, value in cfg.hydra.sweeper.params.items()]
    parsed = OverridesParser.create().parse_overrides([*params, *cli_overrides])
    return [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


def test_gamma_grid_is_the_papers_eight_values_and_multiplies_with_cli_lists():
    jobs = grid_jobs("sampler=coarse_fine", "backbone=efficientnet_b0")
    assert len(jobs) == 8
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        gammas = [compose("train", overrides=job).model.loss.gamma for job in jobs]
        first = compose("train", overrides=jobs[0])
    assert gammas == PAPER_GAMMAS
    assert (
        first.model.sampler._target_.endswith("CoarseFineSampler")
        and first.model.backbone.name == "efficientnet_b0"
    )
    assert len(grid_jobs("seed=0,1")) == 16


@pytest.mark.slow
def test_gamma_grid_multirun_writes_one_metrics_json_per_gamma(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "bev360.train",
        "--config-dir",
        str(REPO / "sweeps"),
        "--config-name",
        "gamma_grid",
    ]
    cmd += ["sampler=dense", "backbone=resnet18", f"paths.log_dir={tmp_path}", "train=false", "test=false"]
    cmd += ["~logger", "callbacks=none", "optimized_metric=null"]  # compose and build every job, train none
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = sorted(
        (tmp_path / "gamma_grid" / "multiruns").glob("*/*/metrics.json"), key=lambda p: int(p.parent.name)
    )
    records = [read_record(p, legacy=False).to_dict() for p in files]
    assert [r["gamma"] for r in records] == PAPER_GAMMAS
    assert {(r["sampler"], r["backbone"], r["task_name"]) for r in records} == {
        ("dense", "resnet18", "gamma_grid")
    }
