"""bev360.eval: a checkpoint alone rebuilds the model and data and reproduces the run's final validation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra

from bev360.data.dataset import collate_bev
from bev360.eval import evaluate
from bev360.lit_module import CONFIG_KEY
from bev360.record import read_record
from bev360.runs import read_checkpoint
from helpers.ci import marker_node
from helpers.config import compose_config


def predicted_cells(model: torch.nn.Module, datamodule: Any) -> tuple[int, int]:
    """(cells predicted as vehicle, all cells) of the model over the held-out frames, at the metric's logit > 0."""
    frames = collate_bev([datamodule.test_set[i] for i in range(len(datamodule.test_set))])
    with torch.no_grad():
        seg = model.eval()(frames["image"])["seg"]
    return int((seg > 0).sum()), seg.numel()


@pytest.fixture
def compose_eval(tmp_path: Path, tiny_dataset: Path):
    """Compose eval.yaml with only a checkpoint, an output dir and the no-logger option."""

    def _compose(*overrides: str) -> object:
        paths = [f"paths.output_dir={tmp_path / 'eval'}", f"paths.log_dir={tmp_path / 'logs'}"]
        return compose_config("eval", [*paths, "trainer.enable_progress_bar=false", *overrides])

    yield _compose
    GlobalHydra.instance().clear()


def test_checkpoint_carries_the_resolved_config(trained_run) -> None:
    ckpt = read_checkpoint(trained_run["summary"]["checkpoint"])
    stored = ckpt[CONFIG_KEY]
    assert stored["model"]["_target_"] == "bev360.lit_module.BEVLitModule"
    assert stored["grid"]["rows"] == 40 and stored["model"]["grid"] == stored["grid"]
    assert stored["data"]["image_size"] == [64, 128]
    assert stored["seed"] == 0 and "hydra" not in stored


def test_eval_reproduces_the_final_validation(trained_run, compose_eval, tmp_path: Path) -> None:
    ckpt = trained_run["summary"]["checkpoint"]
    metrics, objects = evaluate(compose_eval(f"ckpt_path={ckpt}"))
    val = trained_run["summary"]["val"]
    # eval tests the held-out block; the run validated on that same block (data.val_source=test_block, the fast
    # overrides), so the two must agree (tests/data/test_val_split.py compares eval with test under train_holdout)
    assert trained_run["summary"]["val_source"] == objects["record"].val_source == "test_block"
    for r in (100, 50, 20):
        assert metrics[f"test/iou_{r}"] == pytest.approx(val[f"iou_{r}"], abs=1e-7)
    # not 0 == 0: the trained model predicts vehicle cells, a part of the grid, some of them right
    assert val["iou_100"] > 0.01 and metrics["test/recall_100"] > 0.1
    predicted, cells = predicted_cells(objects["model"], objects["datamodule"])
    assert 0.01 * cells < predicted < 0.9 * cells
    record = read_record(tmp_path / "eval" / "metrics.json", legacy=False)
    assert record == objects["record"] and record.stage == "test" and record.val == {}
    assert record.train_seed == 0 and record.data_root and record.image_size == [64, 128]
    summary = record.to_dict()
    assert summary["iou_100"] == pytest.approx(val["iou_100"], abs=1e-7)
    assert summary["checkpoint"] == ckpt and summary["steps"] == trained_run["summary"]["steps"]
    assert summary["params_m"] == pytest.approx(trained_run["summary"]["params_m"])
    assert summary["eff_score"] == pytest.approx(val["eff_score"], rel=1e-6)
    # rebuilt from the checkpoint's config, not from eval.yaml's defaults (a 200 × 200 grid, 640 × 1280 frames)
    assert objects["model"].grid.shape == (40, 40)
    assert list(objects["cfg"].data.image_size) == [64, 128]


def test_eval_data_overrides_apply_on_top_of_the_checkpoint(trained_run, compose_eval) -> None:
    ckpt = trained_run["summary"]["checkpoint"]
    metrics, objects = evaluate(compose_eval(f"ckpt_path={ckpt}", "data.batch_size=1"))
    assert objects["datamodule"].batch_size == 1
    assert metrics["test/iou_100"] == pytest.approx(trained_run["summary"]["val"]["iou_100"], abs=1e-7)


def test_eval_refuses_a_missing_checkpoint(compose_eval) -> None:
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        evaluate(compose_eval("ckpt_path=/nope/last.ckpt"))


def test_eval_refuses_a_file_that_is_not_a_checkpoint(compose_eval, tmp_path: Path) -> None:
    bad = tmp_path / "bad.ckpt"
    bad.write_text("not a checkpoint")
    with pytest.raises(RuntimeError, match="bad.ckpt"):
        evaluate(compose_eval(f"ckpt_path={bad}"))


def test_eval_refuses_weights_of_another_architecture(trained_run, compose_eval, tmp_path: Path) -> None:
    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    ckpt[CONFIG_KEY]["model"]["backbone"]["name"] = "efficientnet_b0"
    other = tmp_path / "other.ckpt"
    torch.save(ckpt, other)
    with pytest.raises(RuntimeError, match="does not fit"):
        evaluate(compose_eval(f"ckpt_path={other}"))


def test_eval_rebuilds_the_stored_switches_and_keeps_the_compat_label(
    trained_run, compose_eval, tmp_path: Path
) -> None:
    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    stored = ckpt[CONFIG_KEY]
    assert trained_run["summary"]["compat"] == stored["compat"]["name"] == "clean"
    # the model node holds plain switches, no mode string
    assert "compat" not in stored["model"] and stored["model"]["double_count_last_batch"] is False
    # a paper-style run: switches in the model node, its label in compat.name; eval.yaml's own compat is clean
    stored["model"]["double_count_last_batch"] = True
    stored["model"]["loss"]["mask_loss_to_sampled_cells"] = False
    stored["compat"]["name"] = "paper"
    paper = tmp_path / "paper.ckpt"
    torch.save(ckpt, paper)
    _, objects = evaluate(compose_eval(f"ckpt_path={paper}"))
    model = objects["model"]
    assert model.test_iou.double_count_last and not model.loss.mask_loss_to_sampled_cells
    assert objects["record"].compat == "paper"


@pytest.mark.parametrize(
    ("target", "key"),
    [("builtins.open", "model.loss"), ("os.system", "grid"), ("subprocess.run", "model.ranges_m[1]")],
)
def test_eval_refuses_a_checkpoint_that_names_an_unregistered_target(
    trained_run, compose_eval, tmp_path: Path, target: str, key: str
) -> None:
    """A crafted checkpoint (nested, top-level and in-list `_target_`) is refused and its target never called."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from bev360.registry import UnregisteredTargetError

    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    stored = ckpt[CONFIG_KEY]
    marker = tmp_path / "called"
    node = marker_node(target, marker)
    if key == "model.loss":
        stored["model"]["loss"] = node
    elif key == "grid":
        stored["grid"] = node
    else:
        stored["model"]["ranges_m"] = [100, node, 20]
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)
    # such a node is live: built, it creates its marker (Hydra's own blocklist stops only some, e.g. os.system)
    instantiate(OmegaConf.create(marker_node("builtins.open", tmp_path / "control")))
    assert (tmp_path / "control").exists()

    with pytest.raises(UnregisteredTargetError, match=r"1 `_target_`") as err:
        evaluate(compose_eval(f"ckpt_path={crafted}"))
    assert str(err.value).startswith(f"checkpoint {crafted} (stored config `{CONFIG_KEY}`): 1 `_target_`")
    assert f"{key}._target_ = {target!r}" in str(err.value)
    assert not marker.exists()
    assert not (tmp_path / "eval" / "metrics.json").exists()


def test_the_eval_command_refuses_a_crafted_checkpoint_in_one_line_with_exit_status_2(
    trained_run, tiny_dataset: Path, tmp_path: Path
) -> None:
    """`python -m bev360.eval` on a crafted checkpoint: exit status 2, one `error:` line naming the key, no
    traceback, the payload never called, no record."""
    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    marker = tmp_path / "called"
    ckpt[CONFIG_KEY]["model"]["loss"] = marker_node("builtins.open", marker)
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)
    run_dir = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "-m", "bev360.eval", f"ckpt_path={crafted}", f"data.root={tiny_dataset}",
         "data.synthetic=null", f"hydra.run.dir={run_dir}", "logger=null"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")},
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "error: UnregisteredTargetError: checkpoint" in proc.stderr
    assert "model.loss._target_ = 'builtins.open'" in proc.stderr and "Traceback" not in proc.stderr
    assert not marker.exists() and not (run_dir / "metrics.json").exists()


def test_eval_refuses_a_checkpoint_value_of_the_wrong_type(trained_run, compose_eval, tmp_path: Path) -> None:
    from bev360.config import ConfigTypeError

    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    ckpt[CONFIG_KEY]["model"]["loss"]["gamma"] = "two"
    crafted = tmp_path / "typed.ckpt"
    torch.save(ckpt, crafted)
    with pytest.raises(ConfigTypeError, match=r"model\.loss\.gamma: expected float, got str 'two'") as err:
        evaluate(compose_eval(f"ckpt_path={crafted}"))
    assert str(crafted) in str(err.value)


def test_eval_refuses_a_checkpoint_whose_config_is_not_a_mapping(
    trained_run, compose_eval, tmp_path: Path
) -> None:
    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    ckpt[CONFIG_KEY] = [{"_target_": "builtins.open", "_args_": [str(tmp_path / "called"), "w"]}]
    crafted = tmp_path / "listed.ckpt"
    torch.save(ckpt, crafted)
    with pytest.raises(TypeError, match=rf"checkpoint {crafted}: `{CONFIG_KEY}` is a list"):
        evaluate(compose_eval(f"ckpt_path={crafted}"))
    assert not (tmp_path / "called").exists()
