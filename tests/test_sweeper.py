"""The Optuna study as a Hydra sweeper (``hparams_search=gamma_optuna``) and the study helpers it drives."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest
import torch
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState

from bev360.record import read_record
from bev360.study import SearchSpace, SearchSpaceError, fail_dead_local_trials, open_storage, worker_tag
from bev360.study.pruning import TrialPruning, active_trial
from postgres import postgres_url  # noqa: F401  (pytest fixture)
from sweeper_task import objective

TESTS_DIR = Path(__file__).resolve().parent
REPO = TESTS_DIR.parent
ENQUEUED = [0.0, 5.0, 2.0, 1.0]  # conf/hparams_search/gamma_optuna.yaml


# ------------------------------------------------------------------------------------------ search space
def test_search_space_reads_hydra_sweep_syntax():
    space = SearchSpace.parse(
        {
            "model.loss.gamma": "interval(0.0, 5.0)",
            "model.optimizer.lr": "tag(log, interval(1e-5, 1e-2))",
            "data.batch_size": "range(2, 8, 2)",
            "backbone": "choice(resnet18, efficientnet_b0)",
            "seed": "0,1,2",
        },
        ["debug=smoke", "model.loss.alpha=interval(0.25, 1.0)", "seed=7"],
    )
    d = space.distributions
    assert d["model.loss.gamma"] == FloatDistribution(0.0, 5.0)
    assert d["model.optimizer.lr"] == FloatDistribution(1e-5, 1e-2, log=True)
    assert d["data.batch_size"] == IntDistribution(2, 8, step=2)
    assert d["backbone"] == CategoricalDistribution(("resnet18", "efficientnet_b0"))
    assert d["model.loss.alpha"] == FloatDistribution(0.25, 1.0)  # a sweep on the command line is searched
    assert "seed" not in d and space.fixed == ("debug=smoke", "seed=7")  # a plain value fixes a searched key
    assert space.overrides({**{k: 1 for k in d}, "model.loss.gamma": 0.1}) == [
        "model.loss.gamma=0.1",
        *(f"{k}=1" for k in d if k != "model.loss.gamma"),
    ]
    assert space.check_point({"model.loss.gamma": 2}, "enqueue[0]") == {"model.loss.gamma": 2.0}


@pytest.mark.parametrize(
    ("params", "arguments", "needle"),
    [
        ({}, ["debug=smoke"], "searches nothing"),
        ({"x": "tag(exp, interval(0, 1))"}, [], "unknown tag"),
        ({"x": "tag(log, interval(0.0, 1.0))"}, [], "low > 0"),
        ({"x": "interval(0.0"}, [], "hydra.sweeper.params"),
        ({"x": {"low": 0}}, [], "not a sweep expression"),
    ],
)
def test_bad_search_space_names_the_key_and_the_fix(params, arguments, needle):
    with pytest.raises(SearchSpaceError, match=needle):
        SearchSpace.parse(params, arguments)


def test_enqueued_points_are_checked_against_the_space():
    space = SearchSpace.parse({"model.loss.gamma": "interval(0.0, 5.0)", "sampler": "dense,coarse_fine"})
    with pytest.raises(SearchSpaceError, match=r"enqueue\[1\].*\[0.0, 5.0\]"):
        space.check_point({"model.loss.gamma": 9.0}, "enqueue[1]")
    with pytest.raises(SearchSpaceError, match="not searched"):
        space.check_point({"model.loss.alpha": 1.0}, "enqueue[0]")
    with pytest.raises(SearchSpaceError, match="not one of"):
        space.check_point({"sampler": "sparse"}, "enqueue[0]")


# ---------------------------------------------------------------------------------------- storage, trials
def test_sqlite_refuses_several_workers_and_unknown_urls_are_explained(tmp_path):
    with pytest.raises(ValueError, match="journal:"):
        open_storage(f"sqlite:///{tmp_path}/s.db", workers=2)
    with pytest.raises(ValueError, match="not a storage URL"):
        open_storage("study.db")
    assert isinstance(
        open_storage(f"journal:{tmp_path}/j.journal", workers=2), optuna.storages.JournalStorage
    )


def test_dead_worker_trial_is_failed_so_it_does_not_count(tmp_path):
    study = optuna.create_study(storage=f"sqlite:///{tmp_path}/s.db")
    orphan, alive = study.ask(), study.ask()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    host = worker_tag().rpartition(":")[0]
    orphan.set_user_attr("worker", f"{host}:{int(dead.stdout)}")
    alive.set_user_attr("worker", worker_tag())
    assert fail_dead_local_trials(study) == [orphan.number]
    states = {t.number: t.state for t in study.trials}
    assert states == {orphan.number: TrialState.FAIL, alive.number: TrialState.RUNNING}
    assert "died" in study.trials[0].user_attrs["error"]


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
        with pytest.raises(optuna.TrialPruned):
            callback.on_validation_end(trainer, module)
    assert study.trials[-1].intermediate_values == {0: pytest.approx(0.01)}


# ----------------------------------------------------------------------------- the sweeper, stand-in task
def run_study(tmp_path, *overrides, module="sweeper_task", env=None, study="s", storage=None):
    """Run ``python -m <module> hparams_search=gamma_optuna`` on a study in tmp_path; returns the process."""
    storage = storage or f"sqlite:///{tmp_path}/study.db"
    cmd = [sys.executable, "-m", module, "hparams_search=gamma_optuna", f"paths.log_dir={tmp_path}/logs"]
    cmd += [f"hydra.sweeper.storage={storage}", f"hydra.sweeper.study_name={study}", *overrides]
    full_env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")]),
    }
    full_env.update(env or {})
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900, env=full_env)


def load(tmp_path, study="s", storage=None):
    return optuna.load_study(
        study_name=study, storage=open_storage(storage or f"sqlite:///{tmp_path}/study.db")
    )


def finished(study):
    return [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]


NO_PRUNING = ["hydra.sweeper.pruner=null"]


def test_study_resumes_to_n_trials_enqueued_points_first_once_each(tmp_path):
    first = run_study(tmp_path, "hydra.sweeper.n_trials=2", *NO_PRUNING)
    assert first.returncode == 0, first.stderr[-3000:]
    before = [(t.number, t.params, t.value) for t in load(tmp_path).trials if t.state == TrialState.COMPLETE]
    second = run_study(tmp_path, "hydra.sweeper.n_trials=6", *NO_PRUNING)
    assert second.returncode == 0, second.stderr[-3000:]
    study = load(tmp_path)
    done = finished(study)
    assert len(done) == 6 and all(t.state == TrialState.COMPLETE for t in done)
    assert [(t.number, t.params, t.value) for t in done[:2]] == before  # the first call's trials untouched
    gammas = [t.params["model.loss.gamma"] for t in done]
    assert gammas[:4] == ENQUEUED  # the spread runs first, each once across both calls
    assert len(set(gammas)) == 6  # then the sampler draws
    for t in done:
        run_dir = Path(t.user_attrs["run_dir"])
        assert run_dir == tmp_path / "logs" / "optuna" / "s" / f"trial_{t.number}"
        assert (run_dir / "calls.txt").read_text().count("\n") == 1  # no trial ran twice
        assert t.value == pytest.approx(objective(t.params["model.loss.gamma"]))
        record = read_record(run_dir / "metrics.json")
        assert t.user_attrs["iou_100"] == record.iou_100 and t.user_attrs["params_m"] == 2.0
        assert {"iou_50", "iou_20", "eff_score", "stage"} <= set(t.user_attrs)
    assert "best: trial" in second.stdout and "optuna-dashboard" in second.stdout


def test_sampler_draw_of_trial_n_does_not_depend_on_how_the_study_was_split(tmp_path):
    common = ["hydra.sweeper.enqueue=[]", *NO_PRUNING, "hydra.sweeper.sampler.n_startup_trials=10"]
    assert run_study(tmp_path, "hydra.sweeper.n_trials=2", *common, study="split").returncode == 0
    assert run_study(tmp_path, "hydra.sweeper.n_trials=3", *common, study="split").returncode == 0
    assert run_study(tmp_path, "hydra.sweeper.n_trials=3", *common, study="whole").returncode == 0
    split = [t.params for t in load(tmp_path, "split").trials]
    assert split == [t.params for t in load(tmp_path, "whole").trials] and len(split) == 3


def test_failed_trial_is_recorded_with_its_error_and_the_study_goes_on(tmp_path):
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=3", *NO_PRUNING, env={"FAIL_GAMMAS": "5"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    study = load(tmp_path)
    assert [t.state for t in study.trials[:4]] == [TrialState.COMPLETE, TrialState.FAIL] + [
        TrialState.COMPLETE
    ] * 2
    assert study.trials[1].user_attrs["error"] == "RuntimeError: CUDA out of memory (simulated) at gamma 5"
    assert len(finished(study)) == 3


def test_sweep_stops_with_an_error_after_max_failures(tmp_path):
    proc = run_study(
        tmp_path, "hydra.sweeper.n_trials=5", "hydra.sweeper.max_failures=2", env={"FAIL_GAMMAS": "0,5,2,1"}
    )
    assert proc.returncode != 0
    assert "holds 0 of 5 finished trials" in proc.stderr and "rerun the same command" in proc.stderr
    assert [t.state for t in load(tmp_path).trials][:2] == [TrialState.FAIL, TrialState.FAIL]


def test_trial_below_the_median_is_pruned(tmp_path):
    pruner = ["hydra.sweeper.pruner.n_startup_trials=1", "hydra.sweeper.pruner.n_warmup_steps=0"]
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=2", *pruner)
    assert proc.returncode == 0, proc.stderr[-3000:]
    first, second = load(tmp_path).trials[:2]
    # γ = 5 scores 0.255 at epoch 0 against γ = 0's 0.455
    assert (first.state, second.state) == (TrialState.COMPLETE, TrialState.PRUNED)
    assert second.intermediate_values == {0: pytest.approx(objective(5.0))}


def test_unreadable_run_record_keeps_a_finished_trial_and_says_why(tmp_path):
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=1", *NO_PRUNING, env={"CORRUPT_RECORD": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    (trial,) = [t for t in load(tmp_path).trials if t.state != TrialState.WAITING]
    assert trial.state == TrialState.COMPLETE and trial.value == pytest.approx(objective(0.0))
    assert "metrics.json" in trial.user_attrs["record_error"] and "iou_100" not in trial.user_attrs


def test_bad_override_fails_before_any_trial(tmp_path):
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=2", "no_such_group=oops")
    assert proc.returncode != 0 and "no_such_group" in proc.stderr
    assert not (tmp_path / "study.db").exists() or not load(tmp_path).trials
    proc = run_study(tmp_path, "hydra.sweeper.n_trails=2")
    assert proc.returncode != 0 and "n_trails" in proc.stderr  # the sweeper's keys are typed


def check_each_trial_ran_once(study, n_trials):
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == n_trials
    assert len({t.user_attrs["run_dir"] for t in complete}) == n_trials
    for t in complete:
        assert Path(t.user_attrs["run_dir"]).name == f"trial_{t.number}"
        assert (Path(t.user_attrs["run_dir"]) / "calls.txt").read_text().count("\n") == 1
    for t in study.trials:
        if t.state not in (TrialState.COMPLETE, TrialState.WAITING):  # only a surplus start is left over
            assert t.state == TrialState.FAIL and t.user_attrs["error"].startswith("surplus")
    return {t.user_attrs["worker"] for t in complete}


@pytest.mark.slow
def test_two_workers_on_a_journal_file_run_every_trial_exactly_once(tmp_path):
    storage = f"journal:{tmp_path}/study.journal"
    proc = run_study(
        tmp_path,
        "hydra.sweeper.n_trials=4",
        "hydra.sweeper.workers=2",
        *NO_PRUNING,
        storage=storage,
        env={"FAKE_TRAIN_SLEEP": "2"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    check_each_trial_ran_once(load(tmp_path, storage=storage), 4)
    assert all((tmp_path / "logs" / "optuna" / "s" / f"worker_{i}.log").is_file() for i in range(2))


@pytest.mark.slow
def test_two_workers_on_postgresql_run_every_trial_exactly_once(tmp_path, postgres_url):  # noqa: F811
    proc = run_study(
        tmp_path,
        "hydra.sweeper.n_trials=6",
        "hydra.sweeper.workers=2",
        *NO_PRUNING,
        storage=postgres_url,
        env={"FAKE_TRAIN_SLEEP": "2"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    workers = check_each_trial_ran_once(load(tmp_path, storage=postgres_url), 6)
    assert len(workers) == 2, f"both workers should have run trials, got {workers}"


# ------------------------------------------------------------------------------------- real training
@pytest.mark.slow
def test_real_study_of_two_smoke_trials_resumes_to_three(tmp_path, tiny_dataset):
    """The acceptance command: `bev360.train hparams_search=gamma_optuna debug=smoke`, 2 trials, then 3."""
    data = [f"data.root={tiny_dataset}", "data.synthetic=null", "data.image_size=[64,128]"]
    grid = ["grid.rows=40", "grid.cols=40", "grid.resolution=2.5", "model.sampler.bev_channels=32"]
    for n in (2, 3):
        proc = run_study(
            tmp_path, "debug=smoke", *data, *grid, f"hydra.sweeper.n_trials={n}", module="bev360.train"
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
    done = finished(load(tmp_path))
    assert [t.state for t in done] == [TrialState.COMPLETE] * 3
    for t in done:
        record = read_record(Path(t.user_attrs["run_dir"]) / "metrics.json", legacy=False)
        assert record.gamma == pytest.approx(t.params["model.loss.gamma"])
        for key in ("iou_100", "iou_50", "iou_20", "eff_score", "params_m"):
            assert t.user_attrs[key] == pytest.approx(getattr(record, key))
