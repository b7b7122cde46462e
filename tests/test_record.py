"""bev360.record, the run record: the metrics.json schema, its versions, its atomic write and its checked read."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bev360 import record as rec
from bev360.errors import UserError
from bev360.record import (
    HEADLINE_FIELDS,
    LEGACY_VERSION,
    METRICS_FILE,
    PARAM_FIELDS,
    SCHEMA_VERSION,
    RecordError,
    RecordNotFoundError,
    RunRecord,
    read_record,
    run_kind,
    write_record,
)
from helpers import report_fixtures as fx


def full_record(tmp: Path) -> RunRecord:
    """A record with every field set, as train writes it (plus eval's own fields)."""
    run = tmp / "run"
    return RunRecord(
        task_name="train",
        experiment="quickstart",
        kind="train",
        stage="test",
        iou_100=0.3125,
        iou_50=0.42,
        iou_20=0.5,
        params_m=8.4,
        eff_score=100 * 0.3125 / 8.4,
        val={"iou_100": 0.31, "loss": 1.25},
        test={"iou_100": 0.3125, "precision_100": 0.6},
        split_frames={"train": 380, "val": 43, "test": 48},
        val_source="train_holdout",
        sampler="coarse_fine",
        backbone="efficientnet_b4",
        loss="focal",
        gamma=2.0,
        compat="clean",
        neck="AGPNeck",
        seed=7,
        train_seed=3,
        steps=120,
        epochs=4,
        precision="bf16-mixed",
        image_size=[640, 1280],
        batch_size=4,
        data_root="/data/dur360bev",
        data_fingerprint="sha256:0123456789abcdef/480",
        wall_time_s=12.5,
        git_rev="0123abc-dirty",
        output_dir=str(run),
        run_dir=str(run),
        ckpt_path=str(run / "checkpoints" / "best.ckpt"),
        checkpoint=str(run / "checkpoints" / "last.ckpt"),
        evaluated_ckpt=None,
        best_checkpoint=str(run / "checkpoints" / "best.ckpt"),
        metrics_json=str(run / METRICS_FILE),
        bev_picture=str(run / "bev" / "bev_val.png"),
        extra={"note": "kept as read"},
    )


def write_json(path: Path, payload: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    return path


# ------------------------------------------------------------------------------------------- round trip


def test_round_trip_keeps_every_field_and_stamps_the_version(tmp_path):
    record = full_record(tmp_path)
    path = write_record(tmp_path / "run" / METRICS_FILE, record)
    assert read_record(path) == record
    written = json.loads(path.read_text())
    assert next(iter(written)) == "schema_version" and written["schema_version"] == SCHEMA_VERSION
    schema = [f.name for f in dataclasses.fields(RunRecord) if f.name != "extra"]
    assert list(written) == [*schema, "note"]  # schema order, unknown keys last, at the top level
    assert path.read_text().endswith("\n")


def test_numbers_and_paths_are_normalised(tmp_path):
    record = RunRecord(gamma=2, seed=3.0, params_m=8, image_size=(64, 128), ckpt_path=tmp_path / "x.ckpt")
    assert record.gamma == 2.0 and isinstance(record.gamma, float)
    assert record.seed == 3 and isinstance(record.seed, int)
    assert record.image_size == [64, 128] and record.ckpt_path == str(tmp_path / "x.ckpt")
    assert record.val == {} and record.test == {}  # a stage that did not run: empty, not null


def test_to_dict_is_a_copy():
    record = RunRecord(val={"iou_100": 0.2}, image_size=[64, 128])
    out = record.to_dict()
    out["val"]["iou_100"] = 0.9
    out["image_size"].append(1)
    assert record.val == {"iou_100": 0.2} and record.image_size == [64, 128]


def test_headline_has_the_set_headline_fields_only():
    record = RunRecord(iou_100=0.3, params_m=2.0, stage="val", sampler="dense", steps=0, task_name="t")
    assert record.headline() == {
        "iou_100": 0.3,
        "params_m": 2.0,
        "stage": "val",
        "sampler": "dense",
        "steps": 0,
    }
    assert record.headline(("iou_100", "iou_50")) == {"iou_100": 0.3}
    with pytest.raises(KeyError, match="iou_10"):
        record.headline(("iou_10",))
    assert set(HEADLINE_FIELDS) <= {f.name for f in dataclasses.fields(RunRecord)}
    assert set(PARAM_FIELDS.values()) <= {f.name for f in dataclasses.fields(RunRecord)}


# -------------------------------------------------------------------------------------- schema version


def test_a_record_without_version_reads_as_version_zero_and_is_written_back_current(tmp_path):
    # The metrics.json format before the version key: same fields, no `schema_version`.
    legacy = {"iou_100": 0.3, "iou_50": 0.4, "iou_20": 0.5, "params_m": 8.4, "gamma": 2.0, "stage": "val"}
    path = write_json(tmp_path / "old" / METRICS_FILE, legacy)
    old = read_record(path)
    assert old.schema_version == LEGACY_VERSION == 0
    assert (old.iou_100, old.gamma, old.stage, old.val) == (0.3, 2.0, "val", {})
    with pytest.raises(RecordError, match="legacy=True") as refused:
        read_record(path, legacy=False)
    assert str(path) in str(refused.value)
    again = read_record(write_record(tmp_path / "new" / METRICS_FILE, old))
    assert again.schema_version == SCHEMA_VERSION
    assert dataclasses.replace(again, schema_version=0) == old


@pytest.mark.parametrize(
    ("version", "words"),
    [
        (SCHEMA_VERSION + 1, "upgrade bev360"),
        (None, "is null"),
        ("1", "must be an integer"),
        (True, "must be an integer"),
        (-1, "does not exist"),
    ],
)
def test_a_wrong_schema_version_is_refused_naming_the_file(tmp_path, version, words):
    path = write_json(tmp_path / METRICS_FILE, {"schema_version": version, "iou_100": 0.3})
    with pytest.raises(RecordError, match=words) as refused:
        read_record(path)
    assert refused.value.path == str(path) and str(refused.value).startswith(f"{path}: ")


def test_a_version_1_file_reads_under_version_2_with_the_new_fields_null(tmp_path):
    # What bev360 wrote at version 1: an eval record, before `kind`, `data_fingerprint` and `evaluated_ckpt`.
    v1 = {
        "schema_version": 1,
        "task_name": "eval",
        "stage": "test",
        "iou_100": 0.3,
        "seed": 0,
        "train_seed": 2,
    }
    v1.update(data_root="data/tiny", checkpoint="/runs/a/last.ckpt", split_frames={"train": 40, "test": 8})
    old = read_record(write_json(tmp_path / METRICS_FILE, v1))
    assert SCHEMA_VERSION == 2 and old.schema_version == 1 and old.extra == {}
    assert (old.kind, old.data_fingerprint, old.evaluated_ckpt) == (None, None, None)
    assert (old.train_seed, old.data_root, old.split_frames) == (2, "data/tiny", {"train": 40, "test": 8})
    assert run_kind(old.to_dict()) == "eval"  # told apart by the training seed only eval writes
    again = read_record(write_record(tmp_path / "new" / METRICS_FILE, old))
    assert again.schema_version == 2 and dataclasses.replace(again, schema_version=1) == old


@pytest.mark.parametrize(
    ("fields", "kind"),
    [
        ({"kind": "eval"}, "eval"),
        ({"kind": "train", "train_seed": 3}, "train"),  # a set kind wins
        ({"train_seed": 0}, "eval"),
        ({"task_name": "eval"}, "eval"),
        ({"task_name": "train", "seed": 0}, "train"),
        ({}, "train"),
    ],
)
def test_the_kind_of_a_record_and_of_one_older_than_the_field(fields, kind):
    assert run_kind(RunRecord(**fields).to_dict()) == kind


# ---------------------------------------------------------------------------------------- bad inputs


def test_a_missing_file_says_which_and_who_writes_it(tmp_path):
    path = tmp_path / "nowhere" / METRICS_FILE
    with pytest.raises(RecordNotFoundError, match="bev360.train") as missing:
        read_record(path)
    assert isinstance(missing.value, FileNotFoundError) and isinstance(missing.value, RecordError)
    assert str(path) in str(missing.value) and "bev360.train" in str(missing.value)


def test_a_folder_is_not_a_record(tmp_path):
    with pytest.raises(RecordError, match="cannot read the file") as refused:
        read_record(tmp_path)
    assert not isinstance(refused.value, FileNotFoundError)


def test_a_corrupt_file_names_the_position(tmp_path):
    path = write_json(tmp_path / METRICS_FILE, '{"iou_100": 0.31, "iou_50": ')  # cut short
    with pytest.raises(RecordError, match=r"malformed JSON at line 1 column 29") as refused:
        read_record(path)
    assert str(path) in str(refused.value) and "delete the file" in str(refused.value)


def test_bytes_that_are_not_text_are_refused(tmp_path):
    path = tmp_path / METRICS_FILE
    path.write_bytes(b"\xff\xfe{}")
    with pytest.raises(RecordError, match="not UTF-8"):
        read_record(path)


@pytest.mark.parametrize(
    ("payload", "kind"), [("[0.31, 0.42]", "list"), ('"0.31"', "string"), ("null", "null")]
)
def test_json_that_is_not_an_object_is_refused(tmp_path, payload, kind):
    path = write_json(tmp_path / METRICS_FILE, payload)
    with pytest.raises(RecordError, match=f"expected a JSON object of run fields, got a JSON {kind}"):
        read_record(path)


@pytest.mark.parametrize(
    ("fields", "words"),
    [
        ({"iou_100": True}, "`iou_100` must be a finite number"),
        ({"iou_50": 41.2}, "`iou_50` = 41.2 is outside [0, 1]; write IoU as a fraction"),
        ({"iou_20": float("nan")}, "`iou_20` must be a finite number"),  # json.dumps writes a bare NaN
        ({"gamma": "2"}, "`gamma` must be a finite number or null, got '2' (string)"),
        ({"gamma": -1.0}, "`gamma` must be ≥ 0"),
        ({"params_m": 0.0}, "`params_m` must be the positive parameter count"),
        ({"seed": 1.5}, "`seed` must be an integer"),
        ({"steps": -2}, "`steps` must be ≥ 0"),
        ({"sampler": 3}, "`sampler` must be a string"),
        ({"stage": "train"}, "`stage` must be one of val, test"),
        ({"kind": "predict"}, "`kind` must be one of train, eval"),
        ({"kind": ["eval"]}, "`kind` must be a string"),
        ({"data_fingerprint": 480}, "`data_fingerprint` must be a string"),
        ({"val": {"iou_100": "x"}}, "`val.iou_100` must be a finite number, got 'x'"),
        ({"test": [0.3]}, "`test` must be an object"),
        ({"image_size": [640]}, "`image_size` must be [height, width]"),
        ({"image_size": "640x1280"}, "`image_size` must be [height, width]"),
    ],
)
def test_a_wrong_field_type_is_refused_naming_file_and_field(tmp_path, fields, words):
    path = write_json(tmp_path / METRICS_FILE, {"schema_version": SCHEMA_VERSION, "iou_100": 0.3, **fields})
    with pytest.raises(RecordError, match=METRICS_FILE) as refused:
        read_record(path)
    assert words in str(refused.value)
    assert refused.value.path == str(path) and refused.value.reason in str(refused.value)


MALFORMED = {
    **{name: text for name, (text, _) in fx.MALFORMED.items()},
    "deep schema_version": '{"schema_version": ' + "[" * 900 + "]" * 900 + "}",
    "deep extra, decodable": '{"iou_100": 0.3, "note": ' + "[" * 40 + "]" * 40 + "}",
    "surrogate in a metric name": '{"val": {"iou_100\\udfff": 0.3}}',
    "integer past Python's limit": '{"steps": ' + "9" * 5000 + "}",
    "object for a list": '{"image_size": {"h": 64, "w": 128}}',
    "list for an object": '{"split_frames": [40, 8]}',
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_every_malformed_file_is_a_record_error_that_can_be_printed(tmp_path, case):
    path = tmp_path / METRICS_FILE
    path.write_text(MALFORMED[case], encoding="utf-8")
    with pytest.raises(RecordError, match=r"`|JSON|nested|decoded") as refused:
        read_record(path)
    assert isinstance(refused.value, UserError) and isinstance(refused.value, ValueError)
    assert refused.value.path == str(path) and len(str(refused.value)) < 600
    str(refused.value).encode("utf-8")  # quotable as it is: no surrogate of the file in the message


def test_constructing_a_bad_record_fails_at_once():
    with pytest.raises(RecordError, match="`iou_100` = 2.0 is outside"):
        RunRecord(iou_100=2.0)
    with pytest.raises(RecordError, match="schema fields"):
        RunRecord(extra={"gamma": 1.0})


# ------------------------------------------------------------------------------------------- writing


def test_write_replaces_the_file_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "run" / METRICS_FILE
    write_record(path, RunRecord(iou_100=0.1, stage="val"))
    before = path.stat().st_ino
    write_record(path, RunRecord(iou_100=0.2, stage="test"))
    # A new inode: a reader holding the old file sees the old record whole, never half of the new one.
    assert path.stat().st_ino != before
    assert read_record(path).iou_100 == 0.2
    assert sorted(p.name for p in path.parent.iterdir()) == [METRICS_FILE]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = write_record(tmp_path / "run" / METRICS_FILE, RunRecord(iou_100=0.1, stage="val"))
    old_bytes = path.read_bytes()
    real_write = os.write
    calls = []

    def disk_full(fd: int, data: bytes) -> int:
        # The first call gets part of the text out, the next finds the disk full.
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, bytes(data[:10]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rec.os, "write", disk_full)
    with pytest.raises(OSError, match="No space left"):
        write_record(path, full_record(tmp_path))
    monkeypatch.undo()
    assert len(calls) == 2
    assert path.read_bytes() == old_bytes and read_record(path).iou_100 == 0.1
    assert sorted(p.name for p in path.parent.iterdir()) == [METRICS_FILE]


def test_a_record_made_invalid_after_construction_is_not_written(tmp_path):
    record = RunRecord(iou_100=0.3)
    record.iou_100 = 30.0  # a percentage assigned by hand
    path = tmp_path / METRICS_FILE
    with pytest.raises(RecordError, match="iou_100") as refused:
        write_record(path, record)
    assert str(path) in str(refused.value)
    assert not path.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(TypeError, match="RunRecord"):
        write_record(path, {"iou_100": 0.3})  # type: ignore[arg-type]


def test_a_non_finite_extra_value_is_refused_before_writing(tmp_path):
    with pytest.raises(RecordError, match="non-finite"):
        write_record(tmp_path / METRICS_FILE, RunRecord(extra={"lr": float("inf")}))
    assert list(tmp_path.iterdir()) == []


def test_a_new_record_file_gets_the_usual_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        path = write_record(tmp_path / METRICS_FILE, RunRecord())
    finally:
        os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644  # readable by others, as a plain new file


# ---------------------------------------------------------------------------------- efficiency, imports


def test_eff_score_is_the_one_implementation():
    from bev360 import metrics, report

    assert metrics.eff_score is rec.eff_score and report.efficiency is rec.eff_score
    assert round(rec.eff_score(0.326, 8.40), 2) == 3.88
    with pytest.raises(ValueError, match="fraction"):
        rec.eff_score(32.6, 8.40)
    with pytest.raises(ValueError, match="params_m"):
        rec.eff_score(0.3, 0.0)
    with pytest.raises(ValueError, match="params_m"):
        rec.eff_score(0.3, float("nan"))


def test_importing_the_record_loads_no_torch_lightning_or_hydra():
    heavy = ("torch", "lightning", "pytorch_lightning", "hydra", "omegaconf")
    code = f"import sys, bev360.record; print([m for m in {heavy!r} if m in sys.modules])"
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert proc.stdout.strip() == "[]"
