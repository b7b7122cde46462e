"""The ``python -m bev360.sweep`` alias and the paper's γ grid as a plain Hydra multirun (sweeps/gamma_grid.yaml)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser

from bev360.config import CONFIG_DIR
from bev360.record import read_record
from bev360.sweep import study_argv

REPO = CONFIG_DIR.parent
PAPER_GAMMAS = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 2.0, 5.0]


def test_sweep_alias_runs_the_gamma_study_unless_another_search_is_named():
    assert study_argv(["debug=smoke"]) == ["hparams_search=gamma_optuna", "debug=smoke"]
    assert study_argv(["hparams_search=mine", "seed=1"]) == ["hparams_search=mine", "seed=1"]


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
