"""bev360.runs helpers that other tools rely on: the run summary file."""

from __future__ import annotations

import json

from bev360.runs import write_metrics


def test_write_metrics_replaces_the_file_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "run" / "metrics.json"
    write_metrics(path, {"iou_100": 0.1, "stage": "val"})
    assert json.loads(path.read_text()) == {"iou_100": 0.1, "stage": "val"}
    before = path.stat().st_ino
    write_metrics(path, {"iou_100": 0.2, "stage": "test", "ckpt_path": tmp_path})
    # a new inode: readers holding the old file see the old summary whole, never a half-written one
    assert path.stat().st_ino != before
    assert json.loads(path.read_text()) == {"iou_100": 0.2, "stage": "test", "ckpt_path": str(tmp_path)}
    assert sorted(p.name for p in path.parent.iterdir()) == ["metrics.json"]
