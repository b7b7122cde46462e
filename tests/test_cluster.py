"""Scale-out as far as one machine allows: run ids shared by a job's processes, the SLURM requeue and resume,
submitit's local executor for grids and studies, and two torchrun "nodes" on localhost."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import OmegaConf

from bev360 import config
from bev360.config import RUN_ID_ENV, RunIdError, compose_config, resolve_run_id
from bev360.record import read_record
from helpers.cluster import fake_scontrol, free_port, slurm_env, without_cluster_vars
from helpers.config import fast_overrides

TESTS_DIR = Path(__file__).resolve().parent
#: <date>_<time>_<microseconds>-p<pid>: the id of a process outside any cluster
LOCAL_RUN_NAME = re.compile(r"^\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2}_\d{6}-p\d+$")
#: A short CPU run: one epoch of the smoke settings on the tiny data, one batch per evaluation, no pictures.
QUICK = [
    "debug=smoke",
    "model.viz_every_n_val_steps=0",
    "trainer.limit_val_batches=1",
    "trainer.limit_test_batches=1",
    "trainer.enable_progress_bar=false",
    "~callbacks.rich_progress_bar",
]


def _data(dataset: Path, logs: Path) -> list[str]:
    """The fast overrides without paths.output_dir: each run resolves its own run dir, as on a cluster."""
    return [o for o in fast_overrides(dataset, logs, logs) if not o.startswith("paths.output_dir")]


def _env(**extra: str) -> dict[str, str]:
    env = without_cluster_vars(dict(os.environ))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS_DIR), env.get("PYTHONPATH")) if p)
    return {**env, **extra}


@pytest.fixture
def no_cluster(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """This process with no SLURM, torchrun or run-id variables set."""
    for key in list(os.environ):
        if key not in without_cluster_vars(dict(os.environ)):
            monkeypatch.delenv(key)
    return monkeypatch


# ---------------------------------------------------------------------------------------------- run ids
SLURM_JOB = {**slurm_env(4242, 29500)}
SLURM_ARRAY = {**SLURM_JOB, "SLURM_JOB_ID": "4250", "SLURM_ARRAY_JOB_ID": "4240", "SLURM_ARRAY_TASK_ID": "3"}


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, LOCAL_RUN_NAME),
        ({RUN_ID_ENV: "gamma-study_7"}, "gamma-study_7"),
        (SLURM_JOB, "slurm-4242"),
        (SLURM_ARRAY, "slurm-4240_3"),
        # an interactive allocation (srun --pty bash, or --job-name=interactive): each command its own run
        ({**SLURM_JOB, "SLURM_JOB_NAME": "bash"}, LOCAL_RUN_NAME),
        ({**SLURM_JOB, "SLURM_JOB_NAME": "interactive"}, LOCAL_RUN_NAME),
        ({"TORCHELASTIC_RUN_ID": "job81", "WORLD_SIZE": "2"}, "torchrun-job81"),
        ({"TORCHELASTIC_RUN_ID": "none", "WORLD_SIZE": "1"}, LOCAL_RUN_NAME),  # one process, no --rdzv-id
        ({**SLURM_JOB, "TORCHELASTIC_RUN_ID": "job81"}, "slurm-4242"),  # srun torchrun: the job's id
        ({**SLURM_JOB, RUN_ID_ENV: "mine"}, "mine"),
    ],
    ids=[
        "local",
        "given",
        "slurm",
        "slurm-array",
        "slurm-bash",
        "slurm-interactive",
        "torchrun",
        "torchrun-one-process",
        "srun-torchrun",
        "given-wins",
    ],
)
def test_the_run_id_comes_from_the_cluster(no_cluster, env: dict[str, str], expected) -> None:
    for key, value in env.items():
        no_cluster.setenv(key, value)
    ident = resolve_run_id()
    if isinstance(expected, str):
        assert ident == expected
    else:
        assert expected.match(ident) and ident.endswith(f"-p{os.getpid()}")


@pytest.mark.parametrize(
    ("env", "message"),
    [
        (
            {"TORCHELASTIC_RUN_ID": "none", "WORLD_SIZE": "2"},
            "torchrun started 2 processes without --rdzv-id, so they cannot agree on one run directory: pass the "
            "same --rdzv-id=<unique id>",
        ),
        (
            {RUN_ID_ENV: "../escape"},
            "$BEV360_RUN_ID gives the run id '../escape', which cannot name a folder",
        ),
        ({RUN_ID_ENV: ""}, "$BEV360_RUN_ID gives the run id '', which cannot name a folder"),
        (
            {"TORCHELASTIC_RUN_ID": "a b", "WORLD_SIZE": "2"},
            "$TORCHELASTIC_RUN_ID (torchrun --rdzv-id) gives the run id 'torchrun-a b', which cannot name a folder",
        ),
    ],
    ids=["torchrun-without-rdzv-id", "slash", "empty", "space"],
)
def test_a_run_id_the_processes_cannot_share_is_refused(
    no_cluster, env: dict[str, str], message: str
) -> None:
    for key, value in env.items():
        no_cluster.setenv(key, value)
    with pytest.raises(RunIdError, match=re.escape(message)) as err:
        resolve_run_id()
    assert str(err.value).startswith(message)


def test_the_processes_of_one_slurm_job_resolve_one_run_dir(tmp_path: Path) -> None:
    """Two processes with the same SLURM variables (two tasks, or a job and its requeued self) name one folder."""
    code = (
        "from bev360.config import compose_config; "
        f"print(compose_config('train', ['paths.log_dir={tmp_path}']).hydra.run.dir)"
    )

    def run_dir(env: dict[str, str]) -> str:
        proc = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        return proc.stdout.strip().splitlines()[-1]

    job = _env(**slurm_env(4242, 29500))
    first, second = run_dir(job), run_dir({**job, "SLURM_PROCID": "1", "SLURM_RESTART_COUNT": "1"})
    assert first == second == f"{tmp_path}/train/runs/slurm-4242"
    assert LOCAL_RUN_NAME.match(Path(run_dir(_env())).name)  # outside a job: today's per-process folder


# ---------------------------------------------------------------------------------------------- configs
def test_the_slurm_trainer_builds_lightnings_slurm_environment(no_cluster, tmp_path: Path) -> None:
    from lightning.pytorch.plugins.environments import SLURMEnvironment

    no_cluster.setenv("SLURM_NTASKS_PER_NODE", "4")
    no_cluster.setenv("SLURM_NNODES", "2")
    try:
        cfg = compose_config(
            "train", ["trainer=slurm", f"paths.log_dir={tmp_path}"], run_dir=tmp_path / "run"
        )
    finally:
        GlobalHydra.instance().clear()
    # the allocation's shape, so Lightning's check against SLURM's variables passes
    assert (cfg.trainer.devices, cfg.trainer.num_nodes, cfg.trainer.strategy) == (4, 2, "ddp")
    environment = instantiate(cfg.trainer.plugins[-1])
    assert isinstance(environment, SLURMEnvironment) and environment.auto_requeue
    assert environment.requeue_signal is signal.SIGUSR1
    config.check_config(cfg, source="the slurm trainer config")  # every target registered, every value typed


def test_the_slurm_launcher_preset_signals_what_the_trainer_requeues_on(tmp_path: Path) -> None:
    overrides = ["hydra/launcher=slurm", "trainer=slurm", "trainer.devices=4", "trainer.num_nodes=2"]
    try:
        cfg = compose_config("train", [*overrides, f"paths.log_dir={tmp_path}"])
        plugin = compose_config("train", ["hydra/launcher=submitit_slurm", f"paths.log_dir={tmp_path}"])
    finally:
        GlobalHydra.instance().clear()
    launcher = OmegaConf.to_container(cfg.hydra.launcher, resolve=True)
    assert launcher["_target_"] == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert (launcher["nodes"], launcher["tasks_per_node"], launcher["gpus_per_node"]) == (2, 4, 4)
    name, _, seconds = launcher["additional_parameters"]["signal"].partition("@")
    requeue = instantiate(cfg.trainer.plugins[-1].requeue_signal)
    assert signal.Signals[name] is requeue and int(seconds) > 0
    assert launcher["additional_parameters"]["requeue"] is True
    # the plugin's own option is still there, untouched
    assert plugin.hydra.launcher.additional_parameters == {} and plugin.hydra.launcher.timeout_min == 60


# ---------------------------------------------------------------------------------------------- SLURM requeue
@pytest.mark.slow
def test_a_requeued_slurm_job_resumes_from_its_hpc_checkpoint(tiny_dataset: Path, tmp_path: Path) -> None:
    """Run 1 gets the requeue signal at step 3 of 4: Lightning writes hpc_ckpt_1.ckpt and calls scontrol requeue,
    which ends the job; run 2, the same job again, resumes from that checkpoint in the same run dir."""
    calls, record = tmp_path / "scontrol.txt", tmp_path / "fits.jsonl"
    fake_scontrol(tmp_path / "bin", calls)
    env = _env(**slurm_env(515151, free_port()))
    env["PATH"] = f"{tmp_path / 'bin'}{os.pathsep}{env['PATH']}"
    logs = tmp_path / "logs"
    overrides = [*_data(tiny_dataset, logs), *QUICK, "trainer=slurm", "trainer.accelerator=cpu"]
    overrides += ["trainer.precision=32-true", "trainer.max_epochs=2", "logger=none"]

    def run(signal_step: int) -> subprocess.CompletedProcess[str]:
        cmd = [sys.executable, "-m", "helpers.cluster", str(signal_step), str(record), *overrides]
        return subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)

    first = run(3)
    run_dir = logs / "debug" / "runs" / "slurm-515151"
    assert first.returncode == -signal.SIGKILL, first.stderr[-3000:]  # ended by the requeue, as SLURM would
    assert calls.read_text().split("\n")[:-1] == ["requeue 515151"]
    hpc = run_dir / "hpc_ckpt_1.ckpt"
    assert torch.load(hpc, map_location="cpu", weights_only=True)["global_step"] == 3
    assert not (run_dir / "metrics.json").exists()

    second = run(0)
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"Restored all states from the checkpoint at {hpc}" in second.stdout + second.stderr
    fits = [json.loads(line) for line in record.read_text().splitlines()]
    assert [f["start_step"] for f in fits] == [0, 3]  # the second fit continued, it did not start over
    result = read_record(run_dir / "metrics.json", legacy=False)
    assert result.steps == 4 and result.epochs == 2 and Path(result.run_dir) == run_dir
    assert sorted(p.name for p in (logs / "debug" / "runs").iterdir()) == ["slurm-515151"]


# ---------------------------------------------------------------------------------------------- submitit
@pytest.mark.slow
def test_submitit_local_runs_a_grid_each_point_a_job(tiny_dataset: Path, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    cmd = [sys.executable, "-m", "bev360.train", "-m", "hydra/launcher=submitit_local"]
    cmd += [*_data(tiny_dataset, logs), *QUICK, "logger=none", "model.loss.gamma=0.0,2.0"]
    proc = subprocess.run(cmd, env=_env(), cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep,) = (logs / "debug" / "multiruns").iterdir()
    jobs = sorted((sweep / ".submitit").glob("*/*_submitted.pkl"))
    assert len(jobs) == 2  # one submitit job per point
    gammas = []
    for point in ("0", "1"):
        record = read_record(sweep / point / "metrics.json", legacy=False)
        assert record.stage == "test" and record.steps > 0 and Path(record.run_dir) == sweep / point
        gammas.append(record.gamma)
    assert gammas == [0.0, 2.0]


@pytest.mark.slow
def test_submitit_local_runs_an_optuna_study_each_trial_a_job(tiny_dataset: Path, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    storage = f"journal:{tmp_path / 'study.journal'}"
    cmd = [
        sys.executable,
        "-m",
        "bev360.train",
        "hparams_search=gamma_optuna",
        "hydra/launcher=submitit_local",
    ]
    cmd += [*_data(tiny_dataset, logs), *QUICK, "logger=none", "hydra.sweeper.n_trials=2"]
    cmd += [f"hydra.sweeper.storage={storage}"]  # pruning kept: each job reports to its trial in the storage
    proc = subprocess.run(cmd, env=_env(), cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]

    import optuna

    from bev360.study import open_storage

    study = optuna.load_study(study_name="gamma_optuna", storage=open_storage(storage))
    done = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(done) == 2
    study_dir = logs / "optuna" / "gamma_optuna"
    assert len(list((study_dir / ".submitit").glob("*/*_submitted.pkl"))) == 2  # one job per trial
    for trial in done:
        record = read_record(study_dir / f"trial_{trial.number}" / "metrics.json", legacy=False)
        assert record.gamma == trial.params["model.loss.gamma"]
        assert trial.user_attrs["iou_100"] == record.iou_100 and trial.value == record.val["iou_100"]
        # TrialPruning reported from the job's process (epoch 0; MedianPruner waits for 3 trials to prune)
        assert trial.intermediate_values == {0: pytest.approx(trial.value)}


def _stand_in_study(
    tmp_path: Path, *overrides: str, **env: str
) -> tuple[subprocess.CompletedProcess[str], Any]:
    """A 2-trial study of the sweeper tests' stand-in task (no training), each trial a submitit_local job.

    Returns the sweep's process and the study as the storage holds it afterwards.
    """
    import optuna

    from bev360.study import open_storage

    storage = f"journal:{tmp_path / 'study.journal'}"
    cmd = [sys.executable, "-m", "helpers.cluster", "study", "hparams_search=gamma_optuna"]
    cmd += ["hydra/launcher=submitit_local", f"paths.log_dir={tmp_path / 'logs'}", "hydra.sweeper.n_trials=2"]
    cmd += [f"hydra.sweeper.storage={storage}", "hydra.sweeper.study_name=s", *overrides]
    proc = subprocess.run(cmd, env=_env(**env), cwd=tmp_path, capture_output=True, text=True, timeout=600)
    return proc, optuna.load_study(study_name="s", storage=open_storage(storage))


#: optuna's ThresholdPruner(upper=-1) in place of the median pruner: any report of a [0, 1] metric prunes.
PRUNE_AT_ONCE = [
    "hydra.sweeper.pruner._target_=optuna.pruners.ThresholdPruner",
    "~hydra.sweeper.pruner.n_startup_trials",
    "hydra.sweeper.pruner.n_warmup_steps=0",
    "+hydra.sweeper.pruner.upper=-1.0",
]


@pytest.mark.slow
def test_submitit_jobs_pruned_by_the_study_end_pruned(tmp_path: Path) -> None:
    from helpers.sweeper_task import objective

    proc, study = _stand_in_study(tmp_path, *PRUNE_AT_ONCE)
    assert proc.returncode == 0, proc.stderr[-3000:]
    trials = [t for t in study.trials if t.state.name != "WAITING"]
    assert [t.state.name for t in trials] == ["PRUNED", "PRUNED"]  # each job judged by hydra.sweeper.pruner
    for trial in trials:
        assert trial.intermediate_values == {0: pytest.approx(objective(trial.params["model.loss.gamma"]))}
        assert not (tmp_path / "logs" / "optuna" / "s" / f"trial_{trial.number}" / "metrics.json").exists()


@pytest.mark.slow
def test_a_submitit_job_killed_mid_trial_fails_its_trial_and_the_study_goes_on(tmp_path: Path) -> None:
    """Trial 1's job SIGKILLs itself (as the OOM killer would): no result comes back; the trial is FAIL with
    submitit's error, and the next trial completes the study."""
    proc, study = _stand_in_study(tmp_path, "hydra.sweeper.pruner=null", KILL_GAMMAS="5")
    assert proc.returncode == 0, proc.stderr[-3000:]
    trials = [t for t in study.trials if t.state.name != "WAITING"]
    assert [(t.state.name, t.params["model.loss.gamma"]) for t in trials] == [
        ("COMPLETE", 0.0),
        ("FAIL", 5.0),  # the enqueued spread: 0, 5, 2
        ("COMPLETE", 2.0),
    ]
    error = trials[1].user_attrs["error"]
    assert error.startswith("UncompletedJobError: Job ") and "has not produced any output" in error
    assert "trial 1: its job ended without a result, recorded FAIL" in proc.stdout + proc.stderr


# ---------------------------------------------------------------------------------------------- torchrun
@pytest.mark.slow
def test_two_torchrun_nodes_test_as_one_process(tiny_dataset: Path, tmp_path: Path) -> None:
    """torchrun --nnodes=2 --nproc_per_node=1 on localhost (gloo): fit and test over two nodes, then the same
    checkpoint tested by one process gives the same test metrics."""
    from bev360.eval import evaluate

    logs = tmp_path / "logs"
    port = free_port()
    train = [*_data(tiny_dataset, logs), *QUICK, "logger=none", "trainer=ddp", "trainer.accelerator=cpu"]
    train += ["trainer.devices=1", "trainer.num_nodes=2", "trainer.precision=32-true", "data.batch_size=1"]
    nodes = []
    for rank in range(2):
        torchrun = [sys.executable, "-m", "torch.distributed.run", "--nnodes=2", "--nproc_per_node=1"]
        torchrun += [f"--node_rank={rank}", "--master_addr=127.0.0.1", f"--master_port={port}"]
        torchrun += ["--rdzv-id=twonodes", "-m", "bev360.train", *train]
        log = open(tmp_path / f"node{rank}.log", "w")  # noqa: SIM115 (closed below)
        nodes.append((subprocess.Popen(torchrun, env=_env(), cwd=tmp_path, stdout=log, stderr=log), log))
    for proc, log in nodes:
        proc.wait(timeout=600)
        log.close()
    for rank, (proc, _) in enumerate(nodes):
        assert proc.returncode == 0, (tmp_path / f"node{rank}.log").read_text()[-3000:]
    run_dir = logs / "debug" / "runs" / "torchrun-twonodes"
    # both nodes, one run dir
    assert sorted(p.name for p in (logs / "debug" / "runs").iterdir()) == [run_dir.name]
    record = read_record(run_dir / "metrics.json", legacy=False)
    assert record.stage == "test" and record.steps > 0
    assert "GLOBAL_RANK: 1, MEMBER: 2/2" in (tmp_path / "node1.log").read_text()

    try:
        single, _ = evaluate(
            compose_config(
                "eval",
                [
                    f"ckpt_path={record.best_checkpoint}",
                    f"paths.output_dir={tmp_path / 'eval'}",
                    "data.batch_size=1",
                    "trainer.enable_progress_bar=false",
                ],
            )
        )
    finally:
        GlobalHydra.instance().clear()
    for name in ("iou_100", "precision_100", "recall_100"):
        assert 0 < single[f"test/{name}"] < 1, name  # predicted and hit cells: not 0 == 0
    for name, value in record.test.items():
        if name.startswith(("iou_", "precision_", "recall_")):
            assert value == pytest.approx(single[f"test/{name}"], abs=1e-6), name
    assert record.test["loss"] == pytest.approx(single["test/loss"], rel=1e-5)
