"""The Optuna study as a Hydra sweeper (``hparams_search=gamma_optuna``), run on a stand-in task and for real.

The plugin lives in src/hydra_plugins/bev360_optuna_sweeper; its tests sit with the study (bev360.study) it drives,
since a ``tests/hydra_plugins`` folder would put a second ``hydra_plugins`` package where Hydra scans for plugins.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from bev360.record import read_record
from bev360.study import open_storage, trial_rows
from helpers.sweeper_task import objective

TESTS_DIR = Path(__file__).resolve().parents[1]
REPO = TESTS_DIR.parent
ENQUEUED = [0.0, 5.0, 2.0, 1.0]  # conf/hparams_search/gamma_optuna.yaml


# ----------------------------------------------------------------------------- the sweeper, stand-in task
def run_study(tmp_path, *overrides, **kwargs):
    """Run ``python -m <module> hparams_search=<spec>`` on a study in tmp_path (options: ``study_command``);
    returns the process."""
    cmd, full_env = study_command(tmp_path, *overrides, **kwargs)
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900, env=full_env)


def start_study(tmp_path, *overrides, **kwargs):
    """``run_study`` without waiting: the running process (output piped), for studies that may run side by side."""
    cmd, full_env = study_command(tmp_path, *overrides, **kwargs)
    return subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=full_env
    )


def study_command(
    tmp_path,
    *overrides,
    module="helpers.sweeper_task",
    env=None,
    study="s",
    storage=None,
    spec="gamma_optuna",
):
    """The command line and environment of ``run_study``."""
    storage = storage or f"sqlite:///{tmp_path}/study.db"
    cmd = [sys.executable, "-m", module, f"hparams_search={spec}", f"paths.log_dir={tmp_path}/logs"]
    cmd += [f"hydra.sweeper.storage={storage}", f"hydra.sweeper.study_name={study}", *overrides]
    full_env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")]),
    }
    full_env.update(env or {})
    return cmd, full_env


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
    assert "best: trial" in second.stdout and "python -m bev360.study.dashboard --storage" in second.stdout


def test_sampler_draw_of_trial_n_does_not_depend_on_how_the_study_was_split(tmp_path):
    common = ["hydra.sweeper.enqueue=[]", *NO_PRUNING, "hydra.sweeper.sampler.n_startup_trials=10"]
    # the whole study runs beside the split one, in a file of its own (two writers on one SQLite file would wait)
    whole_db = f"sqlite:///{tmp_path}/whole.db"
    whole = start_study(tmp_path, "hydra.sweeper.n_trials=3", *common, study="whole", storage=whole_db)
    try:
        assert run_study(tmp_path, "hydra.sweeper.n_trials=2", *common, study="split").returncode == 0
        assert run_study(tmp_path, "hydra.sweeper.n_trials=3", *common, study="split").returncode == 0
        _, whole_err = whole.communicate(timeout=900)
    finally:
        whole.kill()
        whole.wait()
    assert whole.returncode == 0, whole_err[-3000:]
    split = [t.params for t in load(tmp_path, "split").trials]
    assert split == [t.params for t in load(tmp_path, "whole", storage=whole_db).trials] and len(split) == 3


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


@pytest.mark.parametrize("fault", ["1", "directory"], ids=["corrupt", "unreadable"])
def test_unreadable_run_record_keeps_a_finished_trial_and_says_why(tmp_path, fault):
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=1", *NO_PRUNING, env={"CORRUPT_RECORD": fault})
    assert proc.returncode == 0, proc.stderr[-3000:]
    (trial,) = [t for t in load(tmp_path).trials if t.state != TrialState.WAITING]
    assert trial.state == TrialState.COMPLETE and trial.value == pytest.approx(objective(0.0))
    assert "metrics.json" in trial.user_attrs["record_error"] and "iou_100" not in trial.user_attrs
    reason = "malformed JSON" if fault == "1" else "cannot read the file"
    assert reason in trial.user_attrs["record_error"]
    assert "trial 0 is complete" in proc.stdout + proc.stderr  # and the sweep's log says so


# ------------------------------------------------------------------------------------ seeds per trial
SEEDS = ["hydra.sweeper.seeds=[0,1]"]


def test_seeded_trials_tell_the_mean_keep_each_seed_and_resume_to_n_trials(tmp_path):
    first = run_study(tmp_path, "hydra.sweeper.n_trials=2", *SEEDS, *NO_PRUNING)
    assert first.returncode == 0, first.stderr[-3000:]
    second = run_study(tmp_path, "hydra.sweeper.n_trials=3", *SEEDS, *NO_PRUNING)
    assert second.returncode == 0, second.stderr[-3000:]
    study = load(tmp_path)
    done = finished(study)
    assert [t.params["model.loss.gamma"] for t in done] == ENQUEUED[:3]  # the second call ran one more trial
    assert study.user_attrs["seeds"] == [0, 1]
    for t in done:
        gamma, trial_dir = (
            t.params["model.loss.gamma"],
            tmp_path / "logs" / "optuna" / "s" / f"trial_{t.number}",
        )
        assert t.state == TrialState.COMPLETE and t.user_attrs["run_dir"] == str(trial_dir)
        results = t.user_attrs["seed_results"]
        assert [r["seed"] for r in results] == [0, 1]
        records = {}
        for r in results:
            # each seed is its own job, run once, with its own record in trial_<n>/seed_<s>/
            assert r["run_dir"] == str(trial_dir / f"seed_{r['seed']}")
            assert (trial_dir / f"seed_{r['seed']}" / "calls.txt").read_text().count("\n") == 1
            records[r["seed"]] = read_record(Path(r["run_dir"]) / "metrics.json")
            assert records[r["seed"]].seed == r["seed"]
            assert r["value"] == pytest.approx(objective(gamma, r["seed"]))
            for key in ("iou_100", "iou_50", "iou_20", "eff_score", "params_m"):
                assert r[key] == getattr(records[r["seed"]], key)
        # Optuna's value is the mean objective; the attributes hold the means and the spread over the seeds
        assert t.value == pytest.approx((objective(gamma, 0) + objective(gamma, 1)) / 2)
        ious = [records[s].iou_100 for s in (0, 1)]
        assert t.user_attrs["iou_100"] == pytest.approx(statistics.fmean(ious))
        assert t.user_attrs["iou_100_std"] == pytest.approx(statistics.stdev(ious))
        assert t.user_attrs["value_std"] == pytest.approx(statistics.stdev(r["value"] for r in results))
        assert t.user_attrs["iou_100_std"] == pytest.approx(0.01 / 2**0.5)  # two seeds 0.01 apart
    row = trial_rows(study)[0]
    # the trial table's row: the mean, over how many seeds, and the spread
    assert row["n_seeds"] == 2 and row["value"] == pytest.approx(done[0].value)
    assert row["iou_100_std"] == pytest.approx(done[0].user_attrs["iou_100_std"])


def test_a_failed_seed_fails_its_trial_with_the_seeds_error_and_keeps_the_others(tmp_path):
    proc = run_study(
        tmp_path, "hydra.sweeper.n_trials=1", "hydra.sweeper.max_failures=1", *SEEDS, *NO_PRUNING,
        env={"FAIL_SEEDS": "1"},
    )  # fmt: skip
    assert proc.returncode != 0 and "holds 0 of 1 finished trials" in proc.stderr
    trial = load(tmp_path).trials[0]
    assert trial.state == TrialState.FAIL
    assert trial.user_attrs["error"] == "seed 1: RuntimeError: CUDA out of memory (simulated) at gamma 0"
    (kept,) = trial.user_attrs["seed_results"]  # seed 0 finished before seed 1 failed
    assert kept["seed"] == 0 and kept["value"] == pytest.approx(objective(0.0, 0))
    assert "iou_100_std" not in trial.user_attrs


def test_a_pruned_first_seed_prunes_the_trial_and_runs_no_other_seed(tmp_path):
    pruner = ["hydra.sweeper.pruner.n_startup_trials=1", "hydra.sweeper.pruner.n_warmup_steps=0"]
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=2", *SEEDS, *pruner)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "the pruner judges the first seed's job (seed 0) alone" in proc.stdout + proc.stderr
    first, second = load(tmp_path).trials[:2]
    assert (first.state, second.state) == (TrialState.COMPLETE, TrialState.PRUNED)
    assert second.intermediate_values == {0: pytest.approx(objective(5.0, 0))}
    trial_dir = tmp_path / "logs" / "optuna" / "s" / f"trial_{second.number}"
    assert (trial_dir / "seed_0").is_dir() and not (trial_dir / "seed_1").exists()


def _sweeper(**kwargs):
    from hydra_plugins.bev360_optuna_sweeper.sweeper import OptunaSweeper

    base = dict(
        study_name="s", storage=None, direction="maximize", n_trials=1, params=None, enqueue=[], workers=1,
        timeout=None, max_failures=None, worker=False, sampler=None, pruner=None,
    )  # fmt: skip
    return OptunaSweeper(**{**base, **kwargs})


@pytest.mark.parametrize(
    ("seeds", "message"),
    [([], " is empty"), ([0, 1, 0], r" lists \[0\] more than once"), ([0, "1"], " must list integers")],
)
def test_bad_seed_lists_are_refused_naming_the_key(seeds, message):
    with pytest.raises(ValueError, match=rf"^hydra\.sweeper\.seeds{message}"):
        _sweeper(seeds=seeds)


@pytest.mark.parametrize("arguments", [["seed=3"], ["seed=range(0,3)"]], ids=["fixed", "searched"])
def test_a_seed_override_beside_seeds_is_refused(arguments):
    from bev360.study import SearchSpace

    space = SearchSpace.parse({"model.loss.gamma": "interval(0.0, 5.0)"}, arguments)
    with pytest.raises(ValueError, match=r"`seed` is .*hydra\.sweeper\.seeds=\[0, 1\].*drop one"):
        _sweeper(seeds=[0, 1])._check_seeds(space)


def test_later_seeds_drop_the_pruning_callback_and_get_their_own_folder():
    from hydra import compose, initialize_config_dir

    from bev360.config import CONFIG_DIR
    from bev360.study.pruning import TrialPruning
    from bev360.study.trials import TRIAL_PRUNING_TARGET

    assert TRIAL_PRUNING_TARGET == f"{TrialPruning.__module__}.{TrialPruning.__qualname__}"
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["hparams_search=gamma_optuna"], return_hydra_config=True)
    sweeper = _sweeper(seeds=[4, 7])
    sweeper.config = cfg
    subdir = "hydra.sweep.subdir=trial_${hydra.job.num}"
    assert sweeper._seed_overrides(4, first=True) == ["seed=4", f"{subdir}/seed_4"]
    assert sweeper._seed_overrides(7, first=False) == [
        "seed=7",
        f"{subdir}/seed_7",
        "~callbacks.optuna_pruning",
    ]


def orphan_in(study, gamma, lease_file, pid):
    """A RUNNING trial at ``gamma``, recorded as a worker with ``lease_file`` and process ``pid`` records it."""
    from bev360.study import LEASE_ATTR, worker_tag

    study.enqueue_trial({"model.loss.gamma": gamma})
    trial = study.ask()
    trial.suggest_float("model.loss.gamma", 0.0, 5.0)
    host = worker_tag().rpartition(":")[0]
    attr = {"host": host, "worker": f"{host}:{pid}", "file": str(lease_file)}
    study._storage.set_trial_system_attr(trial._trial_id, LEASE_ATTR, attr)
    trial.set_user_attr("worker", f"{host}:{pid}")
    return trial


def test_orphaned_journal_trial_whose_pid_lives_on_is_reclaimed_and_rerun(tmp_path):
    storage = f"journal:{tmp_path}/study.journal"
    study = optuna.create_study(study_name="s", storage=open_storage(storage), direction="maximize")
    # Its worker died; its pid now belongs to a live process that is no worker (this test); its lease is free.
    lease = tmp_path / "study.journal.leases" / "dead.lock"
    lease.parent.mkdir()
    lease.touch()
    orphan = orphan_in(study, 0.0, lease, os.getpid())
    no_spread = "hydra.sweeper.enqueue=[]"  # so the re-queued trial is the first in the queue
    proc = run_study(tmp_path, "hydra.sweeper.n_trials=2", no_spread, *NO_PRUNING, storage=storage)
    assert proc.returncode == 0, proc.stderr[-3000:]
    trials = load(tmp_path, storage=storage).trials
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    assert (
        trials[orphan.number].state == TrialState.FAIL and "died" in trials[orphan.number].user_attrs["error"]
    )
    done = finished(load(tmp_path, storage=storage))
    assert len(done) == 2
    retry = next(t for t in done if t.system_attrs.get("failed_trial") == orphan.number)
    assert retry.params == {"model.loss.gamma": 0.0} and retry.value == pytest.approx(objective(0.0))
    assert "queued again" in proc.stdout + proc.stderr
    assert f"queued again as trial {retry.number}" in trial_rows(load(tmp_path, storage=storage))[0]["error"]


@pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")  # the test asks, as a worker does
def test_a_journal_trial_whose_worker_left_no_lease_is_reclaimed_and_rerun(tmp_path):
    storage = f"journal:{tmp_path}/study.journal"
    study = optuna.create_study(study_name="s", storage=open_storage(storage), direction="maximize")
    study.enqueue_trial({"model.loss.gamma": 0.0})
    orphan = study.ask()  # its worker died between asking for it and recording its lease
    orphan.suggest_float("model.loss.gamma", 0.0, 5.0)
    # n_trials=1: the orphan alone made the sweep run nothing and exit 0. Reclaimed at once or after the
    # 1 s grace (the sweep waits for it), the outcome is the same.
    proc = run_study(
        tmp_path, "hydra.sweeper.n_trials=1", "hydra.sweeper.enqueue=[]", "hydra.sweeper.grace_period=1",
        *NO_PRUNING, storage=storage,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    trials = load(tmp_path, storage=storage).trials
    assert trials[orphan.number].state == TrialState.FAIL
    assert "left no lease" in trials[orphan.number].user_attrs["error"]
    (retry,) = finished(load(tmp_path, storage=storage))
    assert retry.system_attrs["failed_trial"] == orphan.number and retry.params == {"model.loss.gamma": 0.0}
    assert retry.value == pytest.approx(objective(0.0))
    assert not [t for t in trials if t.state == TrialState.RUNNING]


def test_a_misspelt_params_key_is_refused_before_the_study_exists(tmp_path):
    # A study spec of the user's own: the shipped one plus a misspelt searched key, found through hydra.searchpath.
    spec = tmp_path / "conf" / "hparams_search" / "mine.yaml"
    spec.parent.mkdir(parents=True)
    spec.write_text(
        "# @package _global_\ndefaults:\n  - gamma_optuna\n"
        "hydra:\n  sweeper:\n    params:\n      model.loss.gama: interval(0.0, 5.0)\n"
    )
    proc = run_study(tmp_path, f"hydra.searchpath=[file://{tmp_path / 'conf'}]", *NO_PRUNING, spec="mine")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert (
        "error: hydra.sweeper.params: model.loss.gama is no key of the config; did you mean model.loss.gamma?"
        in proc.stderr
    ), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "study.db").exists()  # no storage, so no study and no FAIL trial
    assert not (tmp_path / "logs" / "optuna").exists()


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


#: A worker with nothing left to start polls for the others' running trials every heartbeat_interval / 2 s (at most
#: 5 s); 1 s keeps a finished worker from idling seconds after the last trial (database storages: heartbeats every 1 s).
QUICK_POLL = ["hydra.sweeper.heartbeat_interval=1"]


def run_two_workers(tmp_path, storage, n_trials, sleep_s=0.5):
    """A study of ``n_trials`` stand-in trials (``sleep_s`` each) run by 2 worker processes on ``storage``; every
    trial first waits (up to 2 min) until trials of two processes have started, so both workers get one however
    late the second starts (the barrier, not the trials' length, makes them overlap)."""
    proc = run_study(
        tmp_path,
        f"hydra.sweeper.n_trials={n_trials}",
        "hydra.sweeper.workers=2",
        *NO_PRUNING,
        *QUICK_POLL,
        storage=storage,
        env={"FAKE_TRAIN_SLEEP": str(sleep_s), "FAKE_TRAIN_BARRIER": str(tmp_path / "barrier")},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return check_each_trial_ran_once(load(tmp_path, storage=storage), n_trials)


@pytest.mark.slow
def test_two_workers_on_a_journal_file_run_every_trial_exactly_once(tmp_path):
    workers = run_two_workers(tmp_path, f"journal:{tmp_path}/study.journal", 4)
    assert len(workers) == 2, f"both workers should have run trials, got {workers}"
    assert all((tmp_path / "logs" / "optuna" / "s" / f"worker_{i}.log").is_file() for i in range(2))
    # the workers found the storage in their environment, not on their command line
    lines = [p.read_text() for p in (tmp_path / "logs" / "optuna" / "s").glob("trial_*/cmdline.txt")]
    assert len(lines) >= 4 and all("worker=true" in c and "hydra.sweeper.storage" not in c for c in lines)


@pytest.mark.slow
def test_two_workers_on_postgresql_run_every_trial_exactly_once(tmp_path, postgres_url):
    # a worker which starts late still gets trials: each trial waits at the barrier for the other worker's
    workers = run_two_workers(tmp_path, postgres_url, 6)
    assert len(workers) == 2, f"both workers should have run trials, got {workers}"


def postgres_study(url, study="s"):
    return optuna.load_study(study_name=study, storage=open_storage(url))


def heartbeat_of(url, trial_id):
    """The last heartbeat of a trial as the database holds it (None before its first)."""
    import sqlalchemy

    engine = sqlalchemy.create_engine(url)
    try:
        with engine.connect() as conn:
            query = sqlalchemy.text("SELECT heartbeat FROM trial_heartbeats WHERE trial_id = :trial")
            return conn.execute(query, {"trial": trial_id}).scalar()
    finally:
        engine.dispose()


@pytest.mark.slow
def test_killed_postgres_worker_trial_is_queued_again_and_run_by_the_other(tmp_path, postgres_url):
    """SIGKILL a worker mid-trial: its heartbeats stop, the trial is failed after the grace period and re-queued,
    and the second worker runs it; the study ends with n finished trials and none RUNNING."""
    beats = ["hydra.sweeper.heartbeat_interval=1", "hydra.sweeper.grace_period=3"]
    # no enqueued spread: the re-queued trial is the only one waiting
    args = [
        sys.executable,
        "-m",
        "helpers.sweeper_task",
        "hparams_search=gamma_optuna",
        f"paths.log_dir={tmp_path}/logs",
        f"hydra.sweeper.storage={postgres_url}",
        "hydra.sweeper.study_name=s",
        "hydra.sweeper.n_trials=3",
        "hydra.sweeper.enqueue=[]",
        *NO_PRUNING,
        *beats,
    ]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")])}
    victim = subprocess.Popen(
        args,
        cwd=REPO,
        env={**env, "FAKE_TRAIN_SLEEP": "300"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        running = []
        while not running and time.monotonic() < deadline and victim.poll() is None:
            time.sleep(0.5)
            try:
                study = postgres_study(postgres_url)
            except KeyError:  # not created yet
                continue
            running = [t for t in study.trials if t.state == TrialState.RUNNING and "worker" in t.user_attrs]
        assert running, "the first worker never started a trial"
        assert running[0].user_attrs["worker"].endswith(f":{victim.pid}")
        # wait until two heartbeats are on record, so it is their stopping that fails the trial
        beats: set = set()
        while len(beats) < 2 and time.monotonic() < deadline and victim.poll() is None:
            beats |= {heartbeat_of(postgres_url, running[0]._trial_id)} - {None}
            time.sleep(0.2)
        assert len(beats) >= 2, f"the first worker's trial recorded heartbeats {beats}, not two"
        victim.kill()
    finally:
        victim.kill()
        victim.wait()
    killed = running[0].number
    # the survivor waits for the killed trial however short its own trials are (running trials of other workers)
    survivor = subprocess.run(
        args, cwd=REPO, env={**env, "FAKE_TRAIN_SLEEP": "0.2"}, capture_output=True, text=True, timeout=300
    )
    assert survivor.returncode == 0, survivor.stderr[-3000:]
    trials = postgres_study(postgres_url).trials
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert trials[killed].state == TrialState.FAIL
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(done) == 3
    rerun = [t for t in done if t.system_attrs.get("failed_trial") == killed]
    assert len(rerun) == 1 and rerun[0].params == trials[killed].params  # the same point, run again
    assert rerun[0].user_attrs["worker"] != trials[killed].user_attrs["worker"]
    row = trial_rows(postgres_study(postgres_url))[killed]  # the trial table says what became of it
    assert row["error"] == f"worker stopped (no heartbeat); queued again as trial {rerun[0].number}"


@pytest.mark.slow
def test_storage_password_stays_out_of_argv_logs_configs_records_and_report(tmp_path, postgres_url):
    from sqlalchemy.engine import make_url

    password = make_url(postgres_url).password
    assert password and len(password) >= 12
    # the documented way: the URL names the variable; the password lives in the environment only
    templated = postgres_url.replace(f":{password}@", ":${oc.env:BEV360_STORAGE_PASSWORD}@")
    env = {"BEV360_STORAGE_PASSWORD": password, "FAKE_TRAIN_SLEEP": "1"}
    single = run_study(tmp_path, "hydra.sweeper.n_trials=1", *NO_PRUNING, storage=templated, env=env)
    assert single.returncode == 0, single.stderr[-3000:]
    # the job's config dump keeps the interpolation, not its value
    hydra_yaml = (tmp_path / "logs" / "optuna" / "s" / "trial_0" / ".hydra" / "hydra.yaml").read_text()
    assert "${oc.env:BEV360_STORAGE_PASSWORD}" in hydra_yaml
    proc = run_study(
        tmp_path,
        "hydra.sweeper.n_trials=3",
        "hydra.sweeper.workers=2",
        *NO_PRUNING,
        *QUICK_POLL,
        storage=templated,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(finished(postgres_study(postgres_url))) == 3
    report = subprocess.run(
        [
            sys.executable,
            "-m",
            "bev360.report",
            str(tmp_path / "logs"),
            "--storage",
            templated,
            "--study",
            "s",
            "--out",
            str(tmp_path / "report.html"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "BEV360_STORAGE_PASSWORD": password},
    )
    assert report.returncode == 0, report.stderr[-3000:]
    page = (tmp_path / "report.html").read_text()
    assert "postgres:***@127.0.0.1" in page  # the study table shows the storage, masked
    shown = single.stdout + single.stderr + proc.stdout + proc.stderr + report.stdout + report.stderr
    assert "postgres:***@127.0.0.1" in shown  # the trial table's title and the dashboard hint, masked
    # trials 1 and 2 ran in the workers, whose command lines (as `ps` shows them) are checked below
    workers = [
        (tmp_path / "logs" / "optuna" / "s" / f"trial_{n}" / "cmdline.txt").read_text() for n in (1, 2)
    ]
    assert all("worker=true" in c and "hydra.sweeper.storage" not in c for c in workers)
    assert password not in shown
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    names = {p.name for p in files}
    assert {
        "metrics.json",
        "config.yaml",
        "hydra.yaml",
        "worker_0.log",
        "report.html",
        "cmdline.txt",
    } <= names
    leaked = [str(p) for p in files if password.encode() in p.read_bytes()]
    assert not leaked, f"the password is in {leaked}"


# ------------------------------------------------------------------------------------- real training
@pytest.mark.slow
def test_real_study_of_two_smoke_trials_resumes_to_three(tmp_path, tiny_dataset):
    """The acceptance command: `bev360.train hparams_search=gamma_optuna debug=smoke`, 2 trials, then 3."""
    data = [f"data.root={tiny_dataset}", "data.synthetic=null", "data.image_size=[64,128]"]
    data += ["data.val_source=test_block"]  # 6 training frames: too few to carve a validation block from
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


@pytest.mark.parametrize("node", ["sampler", "pruner"])
def test_sampler_and_pruner_targets_outside_the_registry_are_refused_unbuilt(tmp_path, node):
    from bev360.registry import UnregisteredTargetError
    from hydra_plugins.bev360_optuna_sweeper.sweeper import OptunaSweeper

    marker = tmp_path / "built"
    crafted = {"_target_": "builtins.open", "file": str(marker), "mode": "w"}
    sweeper = OptunaSweeper(
        study_name="s", storage=None, direction="maximize", n_trials=1, params=None, enqueue=[], workers=1,
        timeout=None, max_failures=None, worker=False,
        sampler=crafted if node == "sampler" else None, pruner=crafted if node == "pruner" else None,
    )  # fmt: skip
    with pytest.raises(UnregisteredTargetError, match=rf"(?s)hydra\.sweeper\.{node}.*builtins\.open"):
        sweeper._sampler() if node == "sampler" else sweeper._pruner()
    assert not marker.exists()
