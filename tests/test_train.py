"""bev360.train end to end on tiny synthetic data: smoke runs, metrics.json, resume, W&B offline, pictures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from google.protobuf.message import DecodeError
from hydra.utils import instantiate

from bev360.record import SCHEMA_VERSION, read_record
from bev360.runs import find_last_checkpoint
from bev360.train import train
from helpers.config import TINY_COARSE_FINE, fast_overrides

METRICS_KEYS = {
    "iou_100",
    "iou_50",
    "iou_20",
    "params_m",
    "eff_score",
    "sampler",
    "backbone",
    "loss",
    "gamma",
    "seed",
    "steps",
    "wall_time_s",
    "git_rev",
    "checkpoint",
    "bev_picture",
}


@pytest.mark.parametrize("sampler", ["dense", "coarse_fine"])
def test_smoke_run_trains_validates_tests_and_writes_metrics(
    compose_fast, tmp_path: Path, sampler: str
) -> None:
    extra = TINY_COARSE_FINE if sampler == "coarse_fine" else []
    cfg = compose_fast(["debug=smoke", f"sampler={sampler}", *extra])
    metrics, objects = train(cfg)
    out = tmp_path / "run"
    record = read_record(out / "metrics.json", legacy=False)
    assert record == objects["record"] and record.schema_version == SCHEMA_VERSION
    summary = json.loads((out / "metrics.json").read_text())
    assert METRICS_KEYS <= set(summary) and summary == record.to_dict()
    assert summary["stage"] == "test" and summary["ckpt_path"] == (
        summary["best_checkpoint"] or summary["checkpoint"]
    )
    assert summary["run_dir"] == summary["output_dir"] == str(out)
    assert summary["sampler"] == sampler and summary["backbone"] == "resnet18" and summary["seed"] == 0
    assert summary["steps"] == 2  # debug=smoke: two training batches
    assert summary["loss"] == "focal" and summary["gamma"] == 2.0
    assert summary["compat"] == cfg.compat.name == "clean"  # the label comes from the config
    for r in (100, 50, 20):
        assert 0.0 <= summary[f"iou_{r}"] <= 1.0
        assert summary[f"iou_{r}"] == pytest.approx(metrics[f"test/iou_{r}"])
    assert summary["params_m"] == pytest.approx(objects["model"].params_m)
    assert summary["eff_score"] == pytest.approx(100 * summary["iou_100"] / summary["params_m"], rel=1e-5)
    assert Path(summary["checkpoint"]).is_file() and Path(summary["checkpoint"]).name == "last.ckpt"
    picture = Path(summary["bev_picture"])
    assert picture.is_file() and picture.parent == out / "bev" and picture.stat().st_size > 0
    assert (out / "csv" / "metrics.csv").is_file()
    header = (out / "csv" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"train/loss", "train/loss_seg", "train/loss_center", "train/loss_offset"} <= set(header)
    assert {"val/iou_100", "val/iou_50", "val/iou_20", "val/eff_score", "model/params_m"} <= set(header)


@pytest.mark.slow
def test_cli_entry_point_with_logger_null(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    overrides = [
        o for o in fast_overrides(tiny_dataset, out, tmp_path / "logs") if not o.startswith("paths.output")
    ]
    cmd = [
        sys.executable,
        "-m",
        "bev360.train",
        "debug=smoke",
        "logger=null",
        "test=false",
        f"hydra.run.dir={out}",
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(cmd + overrides, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = read_record(out / "metrics.json", legacy=False)
    assert summary.stage == "val" and summary.steps == 2 and summary.test == {}
    assert not (out / "csv").exists()  # no logger
    assert (out / ".hydra" / "config.yaml").is_file() and (out / "debug.log").is_file()
    assert "IoU_100" in proc.stdout and "metrics.json" in proc.stdout  # the final table


RESUME = [
    "deterministic=true",
    "seed=7",
    "test=false",
    "logger=csv",
    "trainer.max_epochs=2",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "trainer.num_sanity_val_steps=0",
    "model.viz_every_n_val_steps=0",
    "task_name=resume",
]
# A real Lightning callback that ends fit after the first validation: the "interruption".
STOP_AFTER_FIRST_EPOCH = [
    "+callbacks.stop._target_=lightning.pytorch.callbacks.EarlyStopping",
    "+callbacks.stop.monitor=val/iou_100",
    "+callbacks.stop.mode=max",
    "+callbacks.stop.stopping_threshold=-1.0",
]


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_same_weights(compose_fast, tmp_path: Path) -> None:
    runs = "logs/resume/runs"  # where ckpt_path=last looks: <paths.log_dir>/<task_name>/runs/*
    _, full = train(compose_fast(RESUME, run="full"))
    _, first = train(compose_fast([*RESUME, *STOP_AFTER_FIRST_EPOCH], run=f"{runs}/first"))
    assert first["trainer"].global_step == 2  # stopped after one epoch of two
    _, resumed = train(compose_fast([*RESUME, "ckpt_path=last"], run=f"{runs}/resumed"))

    # ckpt_path=last picked the interrupted run's checkpoint (the newest run of task "resume")
    trainer = resumed["trainer"]
    assert trainer.global_step == full["trainer"].global_step == 4
    assert trainer.current_epoch == full["trainer"].current_epoch == 2
    sched_full = full["trainer"].lr_scheduler_configs[0].scheduler
    sched_resumed = trainer.lr_scheduler_configs[0].scheduler
    assert sched_resumed.total_steps == sched_full.total_steps
    assert sched_resumed.last_epoch == sched_full.last_epoch == 4
    assert sched_resumed.get_last_lr() == sched_full.get_last_lr()
    a, b = full["model"].state_dict(), resumed["model"].state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-6, msg=f"{key} differs after resume")
    # The resumed run logged only the remaining steps.
    steps = {
        int(line.split(",")[header_index(tmp_path / runs / "resumed", "step")])
        for line in (tmp_path / runs / "resumed" / "csv" / "metrics.csv").read_text().splitlines()[1:]
    }
    assert min(steps) >= 2
    # ... and all three ran in warn-only deterministic mode (deterministic=true), which CPU keeps exact
    assert torch.are_deterministic_algorithms_enabled()
    assert torch.is_deterministic_algorithms_warn_only_enabled()


def test_deterministic_true_trains_in_warn_only_mode(compose_fast) -> None:
    cfg = compose_fast(["debug=smoke", "deterministic=true", "test=false", "logger=none"])
    before = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    try:
        instantiate(cfg.trainer, logger=False, enable_progress_bar=False)
        # Lightning maps deterministic=True to strict mode, where CUDA's grid_sample / interpolate backward raise
        assert torch.are_deterministic_algorithms_enabled()
        assert not torch.is_deterministic_algorithms_warn_only_enabled()
        _, objects = train(cfg)
        assert objects["trainer"].global_step == 2  # trained, validated
        assert torch.are_deterministic_algorithms_enabled()
        assert torch.is_deterministic_algorithms_warn_only_enabled()
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])


def header_index(run: Path, column: str) -> int:
    return (run / "csv" / "metrics.csv").read_text().splitlines()[0].split(",").index(column)


def test_ckpt_last_without_earlier_runs_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="task_name=nothing"):
        find_last_checkpoint(tmp_path, "nothing")


def test_missing_checkpoint_file_is_refused(compose_fast) -> None:
    cfg = compose_fast(["debug=smoke", "ckpt_path=/no/such/file.ckpt"])
    with pytest.raises(FileNotFoundError, match="ckpt_path=/no/such/file.ckpt"):
        train(cfg)


@pytest.mark.slow
def test_wandb_offline_run_is_written_under_the_run_dir(compose_fast, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_DISABLE_GIT", "true")
    cfg = compose_fast(["debug=smoke", "logger=default", "test=false", "trainer.limit_train_batches=1"])
    train(cfg)
    runs = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, list((tmp_path / "run").iterdir())
    # wandb.finish() returns once its service has the records; on a loaded machine the last ones (the final
    # summary) can reach the file a moment later, so read until they are there (bounded).
    deadline = time.monotonic() + 60
    while True:
        try:
            history, summary = _history_and_summary(next(runs[0].glob("run-*.wandb")))
        except DecodeError:  # a record caught half written; the next read has all of it
            if time.monotonic() > deadline:
                raise
            history, summary = {}, {}
        if any(k.startswith("final/") for k in summary) or time.monotonic() > deadline:
            break
        time.sleep(1)
    record = read_record(tmp_path / "run" / "metrics.json")
    # The W&B summary holds exactly the record's set headline fields.
    assert {k for k in summary if k.startswith("final/")} == {f"final/{k}" for k in record.headline()}
    for key in ("iou_100", "iou_50", "iou_20", "eff_score", "params_m"):
        assert float(summary[f"final/{key}"]) == pytest.approx(getattr(record, key)), key
    assert json.loads(summary["final/sampler"]) == record.sampler
    for key in ("val/iou_100", "val/iou_50", "val/iou_20", "val/eff_score", "train/loss"):
        assert 0.0 <= float(history[key]) < 1e3, key
    assert history["val/bev/_type"] == '"images/separated"'
    assert list(runs[0].glob("files/media/images/val/bev_*.png")), "no BEV picture in the W&B run"
    assert (tmp_path / "run" / "csv" / "metrics.csv").is_file()  # csv next to it


def _history_and_summary(path: Path) -> tuple[dict[str, str], dict[str, str]]:
    """The history and summary items of an offline W&B run log, by key."""
    history: dict[str, str] = {}
    summary: dict[str, str] = {}
    for record in wandb_records(path):
        if record.WhichOneof("record_type") == "history":
            history.update(
                {item.key or "/".join(item.nested_key): item.value_json for item in record.history.item}
            )
        if record.WhichOneof("record_type") == "summary":
            summary.update(
                {item.key or "/".join(item.nested_key): item.value_json for item in record.summary.update}
            )
    return history, summary


def wandb_records(path: Path) -> list:
    """Records of an offline W&B transaction log (LevelDB log framing: 32 KiB blocks, 7-byte chunk headers)."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a W&B transaction log"
    block, pos, pending, chunks = 32768, 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block tail too short for a header is padding
            pos += block - pos % block
            continue
        length, kind = int.from_bytes(data[pos + 4 : pos + 6], "little"), data[pos + 6]
        if pos + 7 + length > len(data):  # the writer is still at it: the last chunk is not all there yet
            break
        chunk = data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind == 1:  # full
            chunks.append(chunk)
        elif kind == 2:  # first
            pending = chunk
        elif kind == 3:  # middle
            pending += chunk
        elif kind == 4:  # last
            chunks.append(pending + chunk)
    records = []
    for raw in chunks:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(raw)
        records.append(record)
    return records
