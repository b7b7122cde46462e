"""The Optuna study as a Hydra sweeper (``hparams_search=gamma_optuna``), run on a stand-in task and for real.

The plugin lives in src/hydra_plugins/bev360_optuna_sweeper; its tests sit with the study (bev360.study) it drives,
since a ``tests/hydra_plugins`` folder would put a second ``hydra_plugins`` package where Hydra scans for plugins.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from bev360.record import read_record
from bev360.study import open_storage
from helpers.sweeper_task import objective

TESTS_DIR = Path(__file__).resolve().parents[1]
REPO = TESTS_DIR.parent
ENQUEUED = [0.0, 5.0, 2.0, 1.0]  # conf/hparams_search/gamma_optuna.yaml


# ----------------------------------------------------------------------------- the sweeper, stand-in task
def run_study(tmp_path, *overrides, module="helpers.sweeper_task", env=None, study="s", storage=None):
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


def run_two_workers(tmp_path, storage, n_trials, sleep_s=2):
    """A study of ``n_trials`` stand-in trials (``sleep_s`` each) run by 2 worker processes on ``storage``."""
    proc = run_study(
        tmp_path,
        f"hydra.sweeper.n_trials={n_trials}",
        "hydra.sweeper.workers=2",
        *NO_PRUNING,
        storage=storage,
        env={"FAKE_TRAIN_SLEEP": str(sleep_s)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return check_each_trial_ran_once(load(tmp_path, storage=storage), n_trials)


@pytest.mark.slow
def test_two_workers_on_a_journal_file_run_every_trial_exactly_once(tmp_path):
    run_two_workers(tmp_path, f"journal:{tmp_path}/study.journal", 4)
    assert all((tmp_path / "logs" / "optuna" / "s" / f"worker_{i}.log").is_file() for i in range(2))


@pytest.mark.slow
def test_two_workers_on_postgresql_run_every_trial_exactly_once(tmp_path, postgres_url):
    # trials long enough that a worker which starts a few seconds late still gets some
    workers = run_two_workers(tmp_path, postgres_url, 6, sleep_s=5)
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
