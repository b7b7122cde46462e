"""Fuzzing the split pickle reader: any file gives a checked split or DatasetFormatError, and never runs code."""

from __future__ import annotations

import os
import pickle
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bev360.data.errors import DatasetFormatError
from bev360.data.layout import read_split, write_split

KEYS = ("train_indices", "test_indices")
PROTOCOLS = st.integers(2, pickle.HIGHEST_PROTOCOL)

# Plain values a pickle of the wrong shape may hold: huge and negative ints, floats, text, nested containers.
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=2**63 - 5, max_value=2**70),
    st.floats(allow_nan=True),
    st.text(max_size=8),
    st.binary(max_size=8),
)
ARRAYS = hnp.arrays(
    dtype=st.one_of(
        hnp.integer_dtypes(endianness="="),
        hnp.unsigned_integer_dtypes(endianness="="),
        hnp.floating_dtypes(endianness="="),
        hnp.boolean_dtypes(),
    ),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
)
VALUES = st.recursive(
    st.one_of(SCALARS, ARRAYS),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.tuples(inner, inner),
        st.dictionaries(
            st.one_of(st.sampled_from(KEYS), st.text(max_size=6), st.integers()), inner, max_size=3
        ),
    ),
    max_leaves=12,
)
INDICES = st.lists(st.integers(-3, 60), max_size=12)


@st.composite
def split_like(draw: st.DrawFn) -> Any:
    """Something shaped like a split: the two keys (maybe one more or one less) holding arrays or other values."""
    keys = list(KEYS)
    if draw(st.booleans()):
        keys = draw(st.lists(st.sampled_from([*KEYS, "val_indices", "train"]), max_size=3, unique=True))
    out: dict[str, Any] = {}
    for key in keys:
        dtype = draw(st.sampled_from(["int64", "int32", "uint8", "uint64", "float64", "int16", "object"]))
        values = draw(INDICES)
        if dtype == "object":
            out[key] = draw(st.one_of(st.just(values), VALUES))
        else:
            out[key] = np.array(values, dtype=dtype if min(values, default=0) >= 0 else "int64")
        if draw(st.booleans()):
            out[key] = np.sort(out[key]) if isinstance(out[key], np.ndarray) else out[key]
    return out


def _read(path: Path) -> dict[str, np.ndarray] | DatasetFormatError:
    """read_split of ``path``, or its DatasetFormatError (checked to name the file on one line)."""
    try:
        split = read_split(path)
    except DatasetFormatError as err:
        assert err.path == path and str(path) in str(err)
        assert "\n" not in str(err)
        return err
    assert set(split) == set(KEYS)
    for key in KEYS:
        arr = split[key]
        assert isinstance(arr, np.ndarray) and arr.dtype == np.int64 and arr.ndim == 1
        assert arr.size == 0 or (arr.min() >= 0 and np.all(np.diff(arr) > 0))
    assert not np.intersect1d(split["train_indices"], split["test_indices"]).size
    return split


# A dict key nested this deep: hashing it while unpickling overflowed the C stack (a segfault, not an error),
# and quoting it in the error overflowed Python's (RecursionError). Found by hand from the fuzzer's RecursionError.
DEEP_TUPLE_KEY = b"\x80\x02})" + b"\x85" * 300_000 + b"K\x01s."


@settings(max_examples=300)
@given(data=st.binary(max_size=200))
@example(data=b"")
@example(data=b"\x80\x05.")
@example(data=b"\x80\x04\x95" + (2**63 - 1).to_bytes(8, "little") + b"N.")
@example(data=b"\x80\x02})" + b"\x85" * 2000 + b"K\x01s.")
@example(data=DEEP_TUPLE_KEY)
def test_any_bytes_read_or_are_refused_naming_the_file(scratch: Path, data: bytes) -> None:
    """Arbitrary bytes (junk, truncated frames, huge lengths, deep nesting) never escape as another exception."""
    path = scratch / "dataset_indices.pkl"
    path.write_bytes(data)
    _read(path)


@settings(max_examples=300)
@given(value=st.one_of(VALUES, split_like()), protocol=PROTOCOLS, cut=st.none() | st.integers(0, 400))
@example(value={"train_indices": np.array([2**64 - 1], dtype=np.uint64), "test_indices": np.array([0])},
         protocol=4, cut=None)  # fmt: skip
def test_pickles_of_the_wrong_shape_are_refused(
    scratch: Path, value: Any, protocol: int, cut: int | None
) -> None:
    """Valid pickles of other values (whole or cut short) are refused unless they are a checked split."""
    path = scratch / "dataset_indices.pkl"
    data = pickle.dumps(value, protocol=protocol)
    path.write_bytes(data if cut is None else data[:cut])
    result = _read(path)
    if isinstance(result, dict):  # only a real split reads, and it reads as what was written
        assert isinstance(value, dict) and set(value) == set(KEYS) and cut in (None, *range(len(data), 401))
        for key in KEYS:
            assert np.array_equal(result[key], value[key])


@settings(max_examples=100)
@given(
    indices=st.lists(st.integers(0, 10_000), unique=True, max_size=40).map(sorted),
    at=st.integers(0, 40),
    protocol=PROTOCOLS,
)
def test_written_splits_read_back(scratch: Path, indices: list[int], at: int, protocol: int) -> None:
    """write_split then read_split gives the same train and test indices."""
    path = scratch / "written.pkl"
    train, test = indices[:at], indices[at:]
    write_split(path, train, test)
    split = read_split(path)
    assert split["train_indices"].tolist() == train and split["test_indices"].tolist() == test


class _Payload:
    """Pickles as a call of ``func(*args)``: what an attacker's split file does with the REDUCE opcode."""

    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return self.func, self.args


def _payloads(marker: Path) -> list[Any]:
    """Objects whose unpickling would create ``marker``, each through another global."""
    touch = f"touch {marker}"
    return [
        _Payload(os.system, touch),
        _Payload(subprocess.call, ["touch", str(marker)]),
        _Payload(eval, f"open({str(marker)!r}, 'w')"),
        _Payload(exec, f"open({str(marker)!r}, 'w')"),
        _Payload(open, str(marker), "w"),
        _Payload(Path.touch, marker),
        _Payload(np.save, str(marker), np.zeros(1)),
    ]


@settings(max_examples=100)
@given(
    which=st.integers(0, 6),
    where=st.sampled_from(["top", "value", "inside_list", "key_of_extra"]),
    protocol=st.integers(0, pickle.HIGHEST_PROTOCOL),
)
def test_pickles_that_call_a_global_are_refused_and_run_nothing(
    scratch: Path, which: int, where: str, protocol: int
) -> None:
    """GLOBAL / STACK_GLOBAL / REDUCE of os.system, eval, open, numpy.save... are refused before anything runs."""
    marker = scratch / "MARKER"
    payload = _payloads(marker)[which]
    good = np.arange(3)
    value: Any = {
        "top": payload,
        "value": {"train_indices": payload, "test_indices": good},
        "inside_list": {"train_indices": good, "test_indices": [payload]},
        "key_of_extra": {"train_indices": good, "test_indices": good + 3, "x": {"y": payload}},
    }[where]
    path = scratch / "evil.pkl"
    path.write_bytes(pickle.dumps(value, protocol=protocol))
    with pytest.raises(DatasetFormatError, match=r"evil\.pkl: not a valid split pickle: refusing global"):
        read_split(path)
    assert not marker.exists()


def test_a_pickle_calling_os_system_is_refused_and_creates_no_marker(scratch: Path) -> None:
    """The plain attack: ``__reduce__`` returning (os.system, ("touch MARKER",)); the marker never appears."""
    marker = scratch / "PLAIN_MARKER"
    path = scratch / "plain_evil.pkl"
    path.write_bytes(pickle.dumps(_Payload(os.system, f"touch {marker}")))
    with pytest.raises(DatasetFormatError, match=r"refusing global (posix|os)\.system"):
        read_split(path)
    assert not marker.exists()


def test_an_unsigned_index_past_int64_is_not_called_negative(scratch: Path) -> None:
    """uint64 2**64 - 1 used to wrap to -1 and be reported as a negative index; it is named as it is."""
    path = scratch / "huge.pkl"
    huge = {"train_indices": np.array([0, 2**64 - 1], dtype=np.uint64), "test_indices": np.array([1])}
    path.write_bytes(pickle.dumps(huge))
    with pytest.raises(DatasetFormatError, match=r"'train_indices' holds index 18446744073709551615, beyond"):
        read_split(path)


def test_a_deeply_nested_key_is_refused_before_it_is_built(scratch: Path) -> None:
    """300 000 nested tuples crashed the interpreter while unpickling: refused from the opcode count instead."""
    path = scratch / "deep.pkl"
    path.write_bytes(DEEP_TUPLE_KEY)
    with pytest.raises(DatasetFormatError, match=r"deep\.pkl: .*pickle operations"):
        read_split(path)
