"""bev360.runs helpers that other tools rely on: the run summary file."""

from __future__ import annotations

from bev360.record import RunRecord, read_record
from bev360.runs import write_metrics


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
