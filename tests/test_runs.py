"""bev360.runs helpers that other tools rely on: the run summary file, seeding and the config dir."""

from __future__ import annotations

import pytest
import torch

from bev360.record import RunRecord, read_record
from bev360.runs import CONFIG_DIR, seed_run, write_metrics


def test_write_metrics_writes_a_checked_versioned_record_whole(tmp_path):
    path = tmp_path / "run" / "metrics.json"
    write_metrics(path, {"iou_100": 0.1, "stage": "val"})
    assert read_record(path, legacy=False).headline() == {"iou_100": 0.1, "stage": "val"}
    before = path.stat().st_ino
    write_metrics(path, RunRecord(iou_100=0.2, stage="test", ckpt_path=tmp_path))
    # a new inode: readers holding the old file see the old summary whole, never a half-written one
    assert path.stat().st_ino != before
    assert read_record(path).ckpt_path == str(tmp_path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["metrics.json"]


def test_seed_zero_is_a_seed() -> None:
    assert seed_run(0) == 0
    a = torch.rand(4)
    seed_run(0)
    assert torch.equal(torch.rand(4), a)
    drawn = seed_run(None)
    assert isinstance(drawn, int)
    with pytest.raises(TypeError, match="seed"):
        seed_run("zero")  # type: ignore[arg-type]


def test_config_dir_is_the_repository_conf() -> None:
    assert (CONFIG_DIR / "train.yaml").is_file() and (CONFIG_DIR / "eval.yaml").is_file()
