"""A sweep job in another process than the sweeper's: its trial from the environment, and a job that dies.

No subprocess here: the environment is set in this process as the sweeper sets it for a submitit job, and the
launcher is a stand-in that raises what submitit raises for a job that ended without a result. The same with
real submitit jobs: tests/test_cluster.py.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import optuna
import pytest
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, JobStatus
from omegaconf import OmegaConf
from optuna.trial import TrialState
from submitit.core.utils import FailedJobError, FailedSubmissionError, UncompletedJobError

from bev360.config import compose_config
from bev360.study import open_storage
from bev360.study.pruning import TrialPruning, active_trial, current_trial, job_trial
from bev360.study.trials import STORAGE_ENV, TRIAL_ENV
from hydra_plugins.bev360_optuna_sweeper.sweeper import OptunaSweeper

#: hydra.sweeper.pruner replaced by optuna's ThresholdPruner(upper=-1): any report of a [0, 1] metric prunes.
PRUNE_AT_ONCE = [
    "hydra.sweeper.pruner._target_=optuna.pruners.ThresholdPruner",
    "~hydra.sweeper.pruner.n_startup_trials",
    "hydra.sweeper.pruner.n_warmup_steps=0",
    "+hydra.sweeper.pruner.upper=-1.0",
]


@pytest.fixture
def no_sweep_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for key in (STORAGE_ENV, TRIAL_ENV):
        monkeypatch.delenv(key, raising=False)
    return monkeypatch


@pytest.fixture
def stored(tmp_path: Path) -> tuple[str, optuna.Study]:
    """A journal study ``s`` (maximize) holding one COMPLETE trial 0 and one RUNNING trial 1."""
    url = f"journal:{tmp_path / 's.journal'}"
    study = optuna.create_study(study_name="s", storage=open_storage(url), direction="maximize")
    study.enqueue_trial({"x": 1.0})
    done = study.ask()
    done.suggest_float("x", 0.0, 5.0)
    study.tell(done, 0.5)
    running = study.ask()
    running.suggest_float("x", 0.0, 5.0)
    return url, study


def job_config(tmp_path: Path, overrides: list[str]) -> None:
    """Register a composed gamma_optuna config with HydraConfig, as run_job does in a trial's job."""
    try:
        compose_config("train", ["hparams_search=gamma_optuna", f"paths.log_dir={tmp_path}", *overrides])
    finally:
        GlobalHydra.instance().clear()


@pytest.mark.parametrize(
    ("pruner", "pruned"),
    [(PRUNE_AT_ONCE, True), (["hydra.sweeper.pruner=null"], False)],
    ids=["prune", "none"],
)
def test_a_job_finds_its_trial_through_the_environment_and_reports_to_the_storage(
    no_sweep_env, tmp_path, stored, pruner, pruned
):
    url, study = stored
    job_config(tmp_path, pruner)
    no_sweep_env.setenv(STORAGE_ENV, url)
    no_sweep_env.setenv(TRIAL_ENV, "s:1")
    try:
        trial = current_trial()  # no trial in this process: the job's case
        assert trial.number == 1 and trial.params == {"x": study.trials[1].params["x"]}
        trial.report(0.3, step=0)
        assert trial.should_prune() is pruned  # the pruner of the job's hydra.sweeper.pruner
        assert TrialPruning("val/iou_100")._trial.number == 1  # what train(cfg) builds from config
    finally:
        HydraConfig.instance().cfg = None
    # the sweeper's study object (another storage handle) sees the job's report
    assert study.trials[1].intermediate_values == {0: pytest.approx(0.3)}


def test_active_trial_exports_the_trial_and_gives_the_environment_back(no_sweep_env, stored):
    url, study = stored
    trial = optuna.trial.Trial(study, study.trials[1]._trial_id)
    no_sweep_env.setenv(STORAGE_ENV, "journal:the-parent-sweep.journal")  # a worker's own, from its parent
    with active_trial(trial, storage=url):
        assert (os.environ[STORAGE_ENV], os.environ[TRIAL_ENV]) == (url, "s:1")
        assert current_trial() is trial  # in this process, the trial itself
    assert os.environ[STORAGE_ENV] == "journal:the-parent-sweep.journal" and TRIAL_ENV not in os.environ
    with active_trial(trial):  # no storage: this process only
        assert TRIAL_ENV not in os.environ


@pytest.mark.parametrize("value", ["s", "s:", ":1", "s:one", "s:-1", "s:1.0", "s:²"])
def test_a_trial_variable_that_names_no_trial_is_refused_naming_it(no_sweep_env, stored, value):
    url, _ = stored
    no_sweep_env.setenv(STORAGE_ENV, url)
    no_sweep_env.setenv(TRIAL_ENV, value)
    with pytest.raises(ValueError, match=r"is not <study name>:<trial number>") as err:
        current_trial()  # what TrialPruning calls in a job
    assert str(err.value) == (
        f"$BEV360_SWEEPER_TRIAL={value!r} is not <study name>:<trial number>; the Optuna sweeper sets it for "
        "the jobs it launches: unset it to run outside a sweep"
    )


@pytest.mark.parametrize(
    ("value", "storage", "message"),
    [
        (
            "s:1",
            None,
            "names a trial, but $BEV360_SWEEPER_STORAGE (the URL of its study's storage) is not set",
        ),
        ("other:1", "url", "($BEV360_SWEEPER_STORAGE) holds no study 'other'"),
        ("s:7", "url", "study 's' in journal:"),
        ("s:0", "url", "trial 0 of study 's' is COMPLETE, not RUNNING"),
    ],
    ids=["no-storage", "no-study", "no-trial", "finished-trial"],
)
def test_a_trial_the_storage_does_not_run_is_refused_naming_the_variable(
    no_sweep_env, stored, value, storage, message
):
    url, _ = stored
    env = {TRIAL_ENV: value, **({STORAGE_ENV: url} if storage else {})}
    with pytest.raises(ValueError, match=r"^\$BEV360_SWEEPER_TRIAL=") as err:
        job_trial(env, optuna.pruners.NopPruner())
    assert str(err.value).startswith(f"$BEV360_SWEEPER_TRIAL={value!r}") and message in str(err.value)
    if value == "s:7":
        assert str(err.value).endswith("has no trial 7")


def test_a_trial_variable_outside_a_hydra_job_is_refused(no_sweep_env, stored):
    url, _ = stored
    HydraConfig.instance().cfg = None
    no_sweep_env.setenv(STORAGE_ENV, url)
    no_sweep_env.setenv(TRIAL_ENV, "s:1")
    with pytest.raises(
        RuntimeError, match=r"\$BEV360_SWEEPER_TRIAL='s:1' names a sweep trial, but this process"
    ):
        current_trial()


# ------------------------------------------------------------------------------------ a job that dies
class JobsThatDie:
    """A launcher whose job for trial n raises ``faults[n]`` (as submitit's ``job.results()``) or returns 0.4.

    It keeps what the job would inherit of the sweep variables at each launch.
    """

    def __init__(self, faults: dict[int, BaseException]) -> None:
        self.faults, self.seen = faults, []

    def launch(self, job_overrides: Any, initial_job_idx: int) -> list[JobReturn]:
        self.seen.append((os.environ.get(STORAGE_ENV), os.environ.get(TRIAL_ENV)))
        if initial_job_idx in self.faults:
            raise self.faults[initial_job_idx]
        ret = JobReturn(overrides=list(job_overrides[0]), status=JobStatus.COMPLETED, _return_value=0.4)
        return [ret]


KILLED = UncompletedJobError(
    "Job 17554 (task: 0) with path /logs/.submitit/17554/17554_0_result.pkl\n"
    "has not produced any output (state: FINISHED)\n"
    "No error stream produced. Look at stdout: /logs/.submitit/17554/17554_0_log.out\n"
    "----------------------------------------\n"
    "submitit INFO (2026-12-20 09:36:32,339) - Starting with JobEnvironment(job_id=17554)\n"
)
RAISED_OUTSIDE_THE_TASK = FailedJobError(
    "Job (task=0) failed during processing with trace:\n----------------------\n"
    'Traceback (most recent call last):\n  File "x.py", line 1, in <module>\n'
    "hydra.errors.ConfigCompositionException: Could not override 'model.loss.gamma'\n"
    "----------------------\nYou can check full logs with 'job.stderr(0)' and 'job.stdout(0)'or at paths:\n"
    "  - /logs/17555_0_log.err\n  - /logs/17555_0_log.out"
)


def sweeper_on(tmp_path: Path, launcher: JobsThatDie, **kwargs: Any) -> OptunaSweeper:
    sweeper = OptunaSweeper(
        study_name="s", storage=f"journal:{tmp_path / 's.journal'}", direction="maximize",
        sampler=None, pruner=None, params={"model.loss.gamma": "interval(0.0, 5.0)"}, enqueue=[], workers=1,
        timeout=None, worker=False, **kwargs,
    )  # fmt: skip
    # the swept key exists in the config, as in a composed train config (the sweeper refuses unknown ones)
    sweeper.config = OmegaConf.create(
        {
            "paths": {"log_dir": str(tmp_path)},
            "optimized_metric": "val/iou_100",
            "model": {"loss": {"gamma": 2.0}},
        }
    )
    sweeper.launcher = launcher
    return sweeper


def test_a_job_that_dies_fails_its_trial_and_the_study_goes_on(no_sweep_env, tmp_path):
    launcher = JobsThatDie({1: KILLED, 2: RAISED_OUTSIDE_THE_TASK})
    sweeper = sweeper_on(tmp_path, launcher, n_trials=3, max_failures=None)
    sweeper.sweep([])
    trials = optuna.load_study(study_name="s", storage=open_storage(sweeper.storage)).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.FAIL] + [
        TrialState.COMPLETE
    ] * 2
    assert trials[1].user_attrs["error"] == (
        "UncompletedJobError: Job 17554 (task: 0) with path /logs/.submitit/17554/17554_0_result.pkl has not "
        "produced any output (state: FINISHED) No error stream produced. Look at stdout: "
        "/logs/.submitit/17554/17554_0_log.out"
    )
    assert trials[2].user_attrs["error"] == (
        "FailedJobError: Job (task=0) failed during processing with trace: "
        "hydra.errors.ConfigCompositionException: Could not override 'model.loss.gamma'"
    )
    # every job inherited the storage and its own trial, and the environment was given back afterwards
    assert launcher.seen == [(sweeper.storage, f"s:{n}") for n in range(5)]
    assert STORAGE_ENV not in os.environ and TRIAL_ENV not in os.environ


def test_dead_jobs_count_towards_max_failures(no_sweep_env, tmp_path):
    sweeper = sweeper_on(tmp_path, JobsThatDie({n: KILLED for n in range(5)}), n_trials=3, max_failures=2)
    # by name: Hydra's plugin scan (compose_config above) executes the sweeper's module again, new classes and all
    with pytest.raises(RuntimeError, match=r"holds 0 of 3 finished trials \(2 FAIL\)") as err:
        sweeper.sweep([])
    assert type(err.value).__name__ == "SweepError"


def test_a_launcher_that_cannot_submit_stops_the_sweep(no_sweep_env, tmp_path):
    refused = FailedSubmissionError("sbatch: error: invalid partition specified: gpu")
    sweeper = sweeper_on(tmp_path, JobsThatDie({0: refused}), n_trials=3, max_failures=None)
    with pytest.raises(FailedSubmissionError, match="invalid partition"):
        sweeper.sweep([])
    (trial,) = optuna.load_study(study_name="s", storage=open_storage(sweeper.storage)).trials
    assert (
        trial.state == TrialState.FAIL and trial.user_attrs["error"] == "interrupted (FailedSubmissionError)"
    )
