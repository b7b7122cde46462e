"""Fuzzing the label-file reader: any bytes give checked objects or one DatasetFormatError naming the file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bev360.data.errors import DatasetFormatError
from bev360.data.layout import LABEL_CLASSES, LABEL_LIMITS, LabelObject, read_labels, write_labels

# Tokens a damaged or hand-edited label file may hold where a number belongs.
ODD_NUMBERS = st.sampled_from(
    [
        "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e400", "-1e400", "1e-400", "9" * 400, "0", "-0",
        "-1", "1_0", "0x10", "1,5", "١٢", "１", "½", "", "\x00", "1\x00", "\ufeff1", "1e", ".", "+", "--1",
    ]
)  # fmt: skip
CLASSES = st.sampled_from([*LABEL_CLASSES, "Van", "car", "Car\x00", "Ca\u0301r", "🚗"])
SIZES = st.floats(min_value=0.01, max_value=LABEL_LIMITS.max_size_m)
XY = st.floats(min_value=-LABEL_LIMITS.max_xy_m, max_value=LABEL_LIMITS.max_xy_m)
Z = st.floats(min_value=-LABEL_LIMITS.max_z_m, max_value=LABEL_LIMITS.max_z_m)
YAW = st.floats(min_value=-10.0, max_value=10.0)
SEPARATORS = st.sampled_from([" ", "  ", "\t", " \t ", "\x0b", "\x0c", "\u3000", "\xa0"])
#: The line breaks of a text file (universal newlines); the reader keeps other separators inside a line.
NEWLINES = st.sampled_from(["\n", "\r\n", "\r"])
LINE_ENDS = st.one_of(NEWLINES, st.sampled_from(["\n\n", "\x85", "\u2028", "\x0b", "\x1e", ""]))


@st.composite
def valid_line(draw: st.DrawFn) -> tuple[str, LabelObject]:
    """One plausible ``class h w l x y z yaw`` line and the object it stands for."""
    cls = draw(st.sampled_from(LABEL_CLASSES))
    h, w, length = draw(SIZES), draw(SIZES), draw(SIZES)
    x, y, z, yaw = draw(XY), draw(XY), draw(Z), draw(YAW)
    line = " ".join([cls, *(repr(v) for v in (h, w, length, x, y, z, yaw))])
    return line, LabelObject(cls, np.array([x, y, z, length, w, h, yaw]))


@st.composite
def perturbed_line(draw: st.DrawFn) -> str:
    """A valid line with some fields replaced, dropped, duplicated or joined by odd whitespace."""
    line, _ = draw(valid_line())
    tokens = line.split(" ")
    tokens[0] = draw(st.one_of(st.just(tokens[0]), CLASSES))
    for _ in range(draw(st.integers(0, 3))):
        k = draw(st.integers(0, len(tokens) - 1)) if tokens else 0
        action = draw(st.sampled_from(["replace", "drop", "insert", "text", "huge"]))
        if action == "replace" and tokens:
            tokens[k] = draw(ODD_NUMBERS)
        elif action == "drop" and tokens:
            del tokens[k]
        elif action == "insert":
            tokens.insert(k, draw(st.one_of(ODD_NUMBERS, CLASSES)))
        elif action == "text" and tokens:
            tokens[k] = draw(st.text(st.characters(exclude_characters="\r\n"), max_size=12))
        elif action == "huge" and tokens:
            tokens[k] = draw(st.sampled_from(["1e308", "-1e308", "1e30", "3e1", "201", "-20.5", "30.000001"]))
    return draw(SEPARATORS).join(tokens)


@st.composite
def label_file(draw: st.DrawFn) -> bytes:
    """Bytes of a label file: valid and perturbed lines, any line ends, maybe a BOM, maybe raw junk."""
    lines = draw(st.lists(st.one_of(valid_line().map(lambda pair: pair[0]), perturbed_line()), max_size=5))
    text = "".join(line + draw(LINE_ENDS) for line in lines)
    encoding = draw(st.sampled_from(["utf-8", "utf-8-sig", "utf-16", "latin-1"]))
    data = text.encode(encoding, errors="replace")
    if draw(st.booleans()):
        cut = draw(st.integers(0, len(data)))
        data = data[:cut] + draw(st.binary(max_size=16)) + data[cut:]
    return data


def _check_objects(objects: object) -> None:
    """What every object read_labels returns must satisfy: a named class and a box inside the limits."""
    assert isinstance(objects, list)
    for obj in objects:
        assert isinstance(obj, LabelObject)
        assert obj.cls and obj.cls.isprintable() and not any(ch.isspace() for ch in obj.cls)
        x, y, z, dx, dy, dz, yaw = (float(v) for v in obj.box)
        assert all(math.isfinite(v) for v in obj.box)
        assert all(0 < v <= LABEL_LIMITS.max_size_m for v in (dx, dy, dz))
        assert abs(x) <= LABEL_LIMITS.max_xy_m and abs(y) <= LABEL_LIMITS.max_xy_m
        assert abs(z) <= LABEL_LIMITS.max_z_m


def _read(path: Path, data: bytes) -> list[LabelObject] | DatasetFormatError:
    """read_labels of ``data``, or the DatasetFormatError it raised (checked to name the file on one line)."""
    path.write_bytes(data)
    try:
        objects = read_labels(path)
    except DatasetFormatError as err:
        assert err.path == path and str(path) in str(err)
        assert "\n" not in str(err) and "\r" not in str(err)
        return err
    _check_objects(objects)
    return objects


@settings(max_examples=250)
@given(data=label_file())
@example(data=b"")
@example(data=b"\xef\xbb\xbf")
@example(data=b"\r\n\r\n")
@example(data=b"Car 1 1 1 0 0 0 0\x00")
@example(data=b"\x00\xef\xbb\xbfCar 1.0 1.0 1.0 0.0 0.0 0.0 0.0\n")  # found: a NUL and a BOM made a class
@example(data=b"Car\xff 1.5 1.8 4.2 10 -3 0.5 0.1\n")
@example(data=b"Car 1.5 1.8 4.2 1_0 -3 0.5 0.1\n")
def test_any_label_file_reads_or_is_refused_naming_it(scratch: Path, data: bytes) -> None:
    """Whatever the bytes, read_labels returns checked objects or raises DatasetFormatError, nothing else."""
    _read(scratch / "0000000000.txt", data)


@settings(max_examples=200)
@given(lines=st.lists(valid_line(), max_size=6), ending=NEWLINES, bom=st.booleans())
@example(lines=[("Car 1.0 1.0 1.0 0.0 0.0 0.0 0.0", LabelObject("Car", np.array([0, 0, 0, 1, 1, 1, 0])))],
         ending="\n", bom=True)  # fmt: skip
def test_valid_lines_read_back_exactly_whatever_the_line_ends(
    scratch: Path, lines: list[tuple[str, LabelObject]], ending: str, bom: bool
) -> None:
    """Plausible lines read as exactly their objects, with any newline and with or without a UTF-8 BOM."""
    text = "".join(line + ending for line, _ in lines)
    result = _read(scratch / "valid.txt", ("\ufeff" if bom else "").encode() + text.encode("utf-8"))
    assert result == [obj for _, obj in lines]


@settings(max_examples=200)
@given(lines=st.lists(valid_line(), min_size=1, max_size=4), bad=perturbed_line(), at=st.integers(0, 4))
def test_one_bad_line_is_refused_naming_its_line_number(
    scratch: Path, lines: list[tuple[str, LabelObject]], bad: str, at: int
) -> None:
    """A perturbed line among valid ones is either still a valid object or refused naming its own line."""
    at = min(at, len(lines))
    text = [line for line, _ in lines]
    text.insert(at, bad)
    result = _read(scratch / "one_bad.txt", "\n".join(text).encode("utf-8"))
    if isinstance(result, DatasetFormatError):
        assert result.line == at + 1
    else:
        assert len(result) == len(lines) + (1 if bad.split() else 0)


@settings(max_examples=100)
@given(lines=st.lists(valid_line(), max_size=5))
def test_written_labels_read_back(scratch: Path, lines: list[tuple[str, LabelObject]]) -> None:
    """write_labels then read_labels gives the same objects (the writer never writes what the reader refuses)."""
    objects = [obj for _, obj in lines]
    write_labels(scratch / "written.txt", objects)
    assert read_labels(scratch / "written.txt") == objects


@pytest.mark.parametrize("token", ["1_0", "١٢", "１", "0x10"])
def test_numbers_in_other_notations_are_refused(scratch: Path, token: str) -> None:
    """Python's float() reads '1_0' as 10 and Arabic-Indic digits as numbers: a label file holds ASCII decimals."""
    path = scratch / "notation.txt"
    path.write_text(f"Car 1.5 1.8 4.2 {token} -3 0.5 0.1\n", encoding="utf-8")
    with pytest.raises(DatasetFormatError, match=r"line 1: non-numeric value"):
        read_labels(path)


def test_unprintable_class_names_are_refused(scratch: Path) -> None:
    """A NUL or a BOM inside a class name (found by the fuzzer) is a damaged line, not a new class."""
    path = scratch / "nul.txt"
    path.write_bytes(b"\x00\xef\xbb\xbfCar 1.5 1.8 4.2 10 -3 0.5 0.1\n")
    with pytest.raises(DatasetFormatError, match=r"nul\.txt, line 1: class name .* unprintable character"):
        read_labels(path)


def test_undecodable_bytes_are_refused_naming_the_line(scratch: Path) -> None:
    """A byte that is not UTF-8 (a damaged file) is an error naming its line, not a class silently renamed."""
    path = scratch / "latin.txt"
    path.write_bytes(b"Car 1.5 1.8 4.2 10 -3 0.5 0.1\nCar\xff 1.5 1.8 4.2 10 -3 0.5 0.1\n")
    with pytest.raises(DatasetFormatError, match=r"latin\.txt, line 2: not UTF-8 text"):
        read_labels(path)
