"""Fuzzing the other text readers of the dataset layout: os1.json, md5sums.txt and the oxts files."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bev360.data.errors import DatasetFormatError
from bev360.data.layout import default_os1_metadata, read_md5sums, read_os1, read_oxts

JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=6)),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


def _refused(path: Path, err: DatasetFormatError) -> None:
    assert err.path == path and str(path) in str(err) and "\n" not in str(err)


@st.composite
def os1_json(draw: st.DrawFn) -> bytes:
    """Bytes of an os1.json: the real keys holding anything, JSON of any shape, deep nesting or junk."""
    kind = draw(st.sampled_from(["near", "json", "deep", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=40))
    if kind == "deep":
        depth = draw(st.sampled_from([10, 5000, 100_000]))
        return ('{"data_format": ' + "[" * depth + "]" * depth + "}").encode()
    if kind == "json":
        return json.dumps(draw(JSON)).encode()
    meta: dict[str, Any] = default_os1_metadata()
    fmt = meta["data_format"]
    for key in draw(st.lists(st.sampled_from(sorted(fmt)), max_size=3, unique=True)):
        if draw(st.booleans()):
            del fmt[key]
        else:
            fmt[key] = draw(
                st.one_of(JSON, st.just([1] * 128), st.sampled_from([128.0, -1, 10**400 // 10**399]))
            )
    return json.dumps(meta).encode()


@settings(max_examples=200)
@given(data=os1_json())
@example(data=b"\xff{}")
@example(data=b'{"data_format": ' + b"[" * 100_000 + b"]" * 100_000 + b"}")
@example(data=b'{"data_format": {"pixels_per_column": ' + b"9" * 5000 + b"}}")
@example(
    data=b'{"data_format": {"pixels_per_column": [1], "columns_per_frame": 1, "pixel_shift_by_row": [[1]]}}'
)
@example(
    data=b'{"data_format": {"pixels_per_column": 2, "columns_per_frame": 0, "pixel_shift_by_row": ["a", 1.5]}}'
)
def test_any_os1_json_reads_or_is_refused(scratch: Path, data: bytes) -> None:
    """read_os1 returns metadata with checked beam counts and integer shifts, or raises DatasetFormatError."""
    path = scratch / "os1.json"
    path.write_bytes(data)
    try:
        meta = read_os1(path)
    except DatasetFormatError as err:
        _refused(path, err)
        return
    fmt = meta["data_format"]
    rows, cols, shifts = fmt["pixels_per_column"], fmt["columns_per_frame"], fmt["pixel_shift_by_row"]
    for value in (rows, cols):
        assert isinstance(value, int) and not isinstance(value, bool) and value > 0
    assert len(shifts) == rows and all(isinstance(s, int) and not isinstance(s, bool) for s in shifts)


MD5 = st.text("0123456789abcdefABCDEF", min_size=30, max_size=34)
NAMES = st.one_of(
    st.sampled_from(["image/data/0000000000.png", "./a b.txt", "*bin", ""]), st.text(max_size=10)
)


@settings(max_examples=200)
@given(
    lines=st.lists(st.tuples(MD5, st.sampled_from([" ", "  ", " *", "\t"]), NAMES).map("".join), max_size=5),
    ending=st.sampled_from(["\n", "\r\n", "\r", "\x85"]),
    bom=st.booleans(),
    junk=st.binary(max_size=6),
)
@example(lines=[], ending="\n", bom=False, junk=b"\xff")
def test_any_md5_list_reads_or_is_refused(
    scratch: Path, lines: list[str], ending: str, bom: bool, junk: bytes
) -> None:
    """read_md5sums gives {path: 32 lowercase hex digits} or raises DatasetFormatError naming the file and line."""
    path = scratch / "md5sums.txt"
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + ending.join(lines).encode() + junk)
    try:
        sums = read_md5sums(path)
    except DatasetFormatError as err:
        _refused(path, err)
        return
    for digest in sums.values():
        assert len(digest) == 32 and set(digest) <= set("0123456789abcdef")


@settings(max_examples=200)
@given(
    values=st.lists(
        st.one_of(st.floats(), st.sampled_from(["nan", "1_0", "١", "1e400", "x", ""])), max_size=8
    ),
    rest=st.binary(max_size=12),
)
@example(values=[], rest=b"")
@example(values=[1.0] * 6, rest=b"\xff")
def test_any_oxts_file_reads_or_is_refused(scratch: Path, values: list[Any], rest: bytes) -> None:
    """read_oxts gives six ASCII-decimal floats from the first line or raises DatasetFormatError naming line 1."""
    path = scratch / "oxts.txt"
    line = " ".join(v if isinstance(v, str) else repr(v) for v in values)
    path.write_bytes(line.encode() + b"\n" + rest)
    try:
        out = read_oxts(path)
    except DatasetFormatError as err:
        _refused(path, err)
        return
    assert out.shape == (6,) and out.dtype == np.float64
    assert all(math.isnan(a) or a == float(t) for a, t in zip(out, line.split(), strict=True))


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"\xff{}", r"os1_fault\.json, line 1: not UTF-8 text"),
        (
            b'{"data_format": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
            r"os1_fault\.json: not valid JSON: nested too deep",
        ),
        (
            b'{"data_format": {"pixels_per_column": ' + b"9" * 5000 + b"}}",
            r"os1_fault\.json: not valid JSON: .*4300",
        ),
        (
            b'{"data_format": {"pixels_per_column": 2, "columns_per_frame": 1, "pixel_shift_by_row": ["a", 1.5]}}',
            r"pixel_shift_by_row must list 2 ints",
        ),
        (
            b'{"data_format": {"pixels_per_column": [1], "columns_per_frame": 1, "pixel_shift_by_row": [[1]]}}',
            r"data_format\.pixels_per_column must be a positive integer, got \[1\]",
        ),
    ],
    ids=["latin", "deep", "long_int", "shift_types", "rows_list"],
)
def test_os1_faults_found_by_fuzzing_are_one_format_error(scratch: Path, data: bytes, match: str) -> None:
    """Each escaped read_os1 as UnicodeDecodeError, RecursionError, ValueError or passed unchecked before."""
    path = scratch / "os1_fault.json"
    path.write_bytes(data)
    with pytest.raises(DatasetFormatError, match=match):
        read_os1(path)


def test_an_md5_list_that_is_not_utf8_is_one_format_error(scratch: Path) -> None:
    """A damaged md5sums.txt raised UnicodeDecodeError; it is an error naming the file and its line."""
    path = scratch / "md5_latin.txt"
    path.write_bytes(b"5d41402abc4b2a76b9719d911017c592  a.txt\n5d41402abc4b2a76b9719d911017c592  \xe9.txt\n")
    with pytest.raises(DatasetFormatError, match=r"md5_latin\.txt, line 2: not UTF-8 text"):
        read_md5sums(path)
