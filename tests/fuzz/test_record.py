"""Fuzzing the run-record reader: any ``metrics.json`` gives a checked RunRecord or one RecordError naming it."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path
from typing import Any

from hypothesis import example, given, settings
from hypothesis import strategies as st

from bev360.record import MAX_EXTRA_DEPTH, RecordError, RunRecord, read_record, write_record

FIELD_NAMES = sorted(f.name for f in fields(RunRecord) if f.name != "extra")
# Text as a decoded JSON file may hold it: any code point, unpaired surrogates included ("\ud800" escapes).
TEXT = st.text(st.characters(exclude_categories=()), max_size=10) | st.sampled_from(
    ["NaN", "Infinity", "-inf", "1e400", "\ud800", "a\udfffb", "\n", "val", "test", "train", "eval", ""]
)
NUMBERS = st.one_of(
    st.integers(),
    st.integers(min_value=10**300, max_value=10**320),
    st.floats(),
    st.sampled_from([0, 1, -1, 0.5, 1.5, 2**63, -(2**63), 1e308, 5e-324, 3.0]),
)
JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), NUMBERS, TEXT),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(TEXT, inner, max_size=4),
    max_leaves=16,
)


@st.composite
def record_like(draw: st.DrawFn) -> dict[str, Any]:
    """An object with real field names (and maybe unknown ones) holding values of any JSON type."""
    names = draw(st.lists(st.sampled_from(FIELD_NAMES), max_size=8, unique=True))
    out: dict[str, Any] = {name: draw(JSON) for name in names}
    if draw(st.booleans()):
        out["schema_version"] = draw(st.one_of(st.sampled_from([0, 1, 2, 3, -1, 2.0, "2", None, True]), JSON))
    out.update(draw(st.dictionaries(TEXT, JSON, max_size=2)))
    return out


def _deep(depth: int, leaf: str = "1") -> str:
    return "[" * depth + leaf + "]" * depth


@st.composite
def record_file(draw: st.DrawFn) -> bytes:
    """Bytes of a metrics.json: JSON of any shape (strict or with NaN), deep nesting, cut short, or not UTF-8."""
    kind = draw(st.sampled_from(["record", "json", "deep", "bytes", "cut"]))
    if kind == "bytes":
        return draw(st.binary(max_size=64))
    if kind == "deep":
        depth = draw(
            st.sampled_from([MAX_EXTRA_DEPTH - 1, MAX_EXTRA_DEPTH, MAX_EXTRA_DEPTH + 1, 5000, 200_000])
        )
        key = draw(st.sampled_from(["extra_key", "val", "image_size", "iou_100"]))
        return f'{{"schema_version": 2, "{key}": {_deep(depth)}}}'.encode()
    value = draw(record_like() if kind in ("record", "cut") else JSON)
    text = json.dumps(value, ensure_ascii=draw(st.booleans()), allow_nan=True)
    data = text.encode("utf-8", errors="surrogatepass")  # a lone surrogate, raw: not valid UTF-8
    if kind == "cut":
        data = data[: draw(st.integers(0, len(data)))]
    return data


def _read(path: Path, data: bytes) -> RunRecord | RecordError:
    """read_record of ``data``, or its RecordError (checked to name the file on one printable line)."""
    path.write_bytes(data)
    try:
        record = read_record(path)
    except RecordError as err:
        message = str(err)
        assert err.path == str(path) and message.startswith(f"{path}: ")
        assert "\n" not in message and "\r" not in message
        message.encode("utf-8")  # printable and writable: no unpaired surrogate
        return err
    assert isinstance(record, RunRecord)
    return record


@settings(max_examples=300)
@given(data=record_file())
@example(data=b"")
@example(data=b"\xff\xfe{}")
@example(data=b'{"schema_version": 2, "x": "\\ud800"}')
@example(data=b'{"\\udfff": 1}')
@example(data=b'{"iou_100": NaN}')
@example(data=b'{"iou_100": "NaN"}')
@example(data=b'{"params_m": 1e400}')
@example(data=b'{"steps": ' + b"9" * 5000 + b"}")
@example(data=b'{"seed": 1e300}')
@example(data=_deep(200_000).encode())
@example(data=b'{"x": "\\ud800\\n"}')
@example(data=b'{"\\ud800\\nkey": 1}')
def test_any_metrics_file_reads_or_is_refused_naming_it(scratch: Path, data: bytes) -> None:
    """Whatever the file holds, read_record returns a RunRecord or raises RecordError, nothing else."""
    _read(scratch / "metrics.json", data)


@settings(max_examples=300)
@given(value=record_like())
@example(value={"image_size": [10**400, 3]})
@example(value={"split_frames": {"train": 1e300}})
@example(value={"val": {"\ud800": 1.0}})
@example(value={"\n": "\ud800"})  # found: a key with a line break made a two-line message
def test_any_mapping_of_fields_builds_a_record_or_is_refused(value: dict[str, Any]) -> None:
    """RunRecord.from_dict of any mapping (the report and sweep call it directly) raises only RecordError."""
    try:
        record = RunRecord.from_dict(value, source="fuzz.json")
    except RecordError as err:
        assert str(err).startswith("fuzz.json: ") and "\n" not in str(err)
        return
    for name in FIELD_NAMES:  # every checked number is finite, every text valid Unicode
        got = getattr(record, name)
        if isinstance(got, float):
            assert math.isfinite(got)
        if isinstance(got, str):
            got.encode("utf-8")


@settings(max_examples=200)
@given(value=record_like())
def test_a_record_that_reads_writes_back_and_reads_the_same(scratch: Path, value: dict[str, Any]) -> None:
    """A readable record is written (or refused as RecordError) and reads back with the same fields."""
    try:
        record = RunRecord.from_dict(value)
    except RecordError:
        return
    path = scratch / "roundtrip" / "metrics.json"
    try:
        write_record(path, record)
    except RecordError as err:  # a NaN among the extra keys has no strict-JSON form
        assert "cannot be written as JSON" in str(err)
        return
    again = read_record(path)
    expected = record.to_dict() | {"schema_version": again.schema_version}
    assert json.dumps(again.to_dict(), sort_keys=True) == json.dumps(expected, sort_keys=True)
