"""Fuzzing the stored-config check: any config a checkpoint or ``config.json`` holds passes as plain data or is
refused with the documented error, and nothing outside the registry is ever imported or called."""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from bev360.lit_module import CONFIG_KEY
from bev360.registry import (
    SCHEMA_KEY,
    VERSION_KEY,
    StoredConfigError,
    UnregisteredTargetError,
    check_stored_config,
    is_registered,
)
from bev360.runs import CheckpointReadError, stored_run_config

#: A module of our own, importable from the test's folder: importing it, or calling its function, leaves a file.
EVIL_MODULE = "bev360_fuzz_evil"
EVIL_SOURCE = """
import pathlib
pathlib.Path(__file__).with_name("IMPORTED").touch()

def run(*args, **kwargs):
    pathlib.Path(__file__).with_name("CALLED").touch()
"""
DOCUMENTED = (StoredConfigError, UnregisteredTargetError, CheckpointReadError)


@pytest.fixture(scope="module")
def evil(scratch: Path) -> Iterator[Path]:
    """The folder holding ``bev360_fuzz_evil.py``, put on sys.path for the module's tests."""
    (scratch / f"{EVIL_MODULE}.py").write_text(EVIL_SOURCE, encoding="utf-8")
    sys.path.insert(0, str(scratch))
    yield scratch
    sys.path.remove(str(scratch))


def _markers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name in {"IMPORTED", "CALLED", "OPENED", "SYSTEM"})


def _targets(folder: Path) -> st.SearchStrategy[Any]:
    """``_target_`` values: registered paths, paths that would run code, and values that are no path at all."""
    return st.one_of(
        st.sampled_from(
            [
                "bev360.geometry.BEVGrid",
                "bev360.geometry.grid.BEVGrid",
                "bev360.losses.BEVLoss",
                "bev360.models.necks.AGPNeck",
                "bev360.models.samplers.DenseSampler",
                "torch.optim.Adam",
                f"{EVIL_MODULE}.run",
                "os.system",
                "builtins.open",
                "builtins.eval",
                "subprocess.call",
                "bev360.registry.register",
                "bev360.geometry.BEVGrid ",
                ".bev360.geometry.BEVGrid",
                "",
                "${oc.create:x}",
            ]
        ),
        st.text(max_size=12),
        st.integers(),
        st.none(),
        st.lists(st.text(max_size=3), max_size=2),
    )


def _interpolations(folder: Path) -> st.SearchStrategy[str]:
    """Strings that OmegaConf would resolve: references, resolvers, and oc.create of a target that runs code."""
    return st.sampled_from(
        [
            "${seed}",
            "${oc.env:HOME}",
            "${oc.create:{_target_: builtins.open, _args_: ['" + str(folder / "OPENED") + "', w]}}",
            "${oc.create:{_target_: os.system, _args_: ['touch " + str(folder / "SYSTEM") + "']}}",
            "${oc.create:{_target_: " + EVIL_MODULE + ".run}}",
            "x${y}z",
            "${",
            "\\${escaped}",
            "$${double}",
        ]
    )


def _configs(folder: Path) -> st.SearchStrategy[Any]:
    """Nested config values with targets, interpolations, odd keys and values that are no config data."""
    leaves = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(),
        st.floats(),
        st.text(max_size=8),
        _interpolations(folder),
        st.binary(max_size=4),
        st.sampled_from([{1, 2}, object(), Path("x"), 1j, ...]),
    )
    keys = st.one_of(
        st.sampled_from(["model", "grid", "rows", "_args_", "_partial_", "_recursive_", "_convert_"]),
        st.text(max_size=6),
        st.integers(),
        st.sampled_from([1.5, None, True, (1, 2), b"k"]),
    )

    def extend(inner: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
        node = st.dictionaries(keys, inner, max_size=3)
        with_target = st.tuples(_targets(folder), node).map(lambda t: {**t[1], "_target_": t[0]})
        return st.one_of(st.lists(inner, max_size=3), node, with_target)

    return st.recursive(leaves, extend, max_leaves=12)


def _deep(depth: int) -> dict[str, Any]:
    node: dict[str, Any] = {"leaf": 1}
    for _ in range(depth):
        node = {"a": node}
    return node


def _check(config: Any, folder: Path, written: Any = None, build: Any = None) -> Any:
    """check_stored_config of ``config``: it passes (and resolving it then runs nothing) or raises a documented
    error on one line; either way no marker file appears and the evil module is not imported."""
    try:
        out = check_stored_config(
            config, file="checkpoint fuzz.ckpt", key=CONFIG_KEY, written=written, build=build
        )
    except DOCUMENTED as err:
        assert str(err).startswith("checkpoint fuzz.ckpt") and "\n" not in str(err)
        out = err
    else:
        assert out is config
        # What the consumers do next: the config becomes an OmegaConf node and is resolved. It holds no
        # interpolation, so this calls no resolver and builds nothing.
        resolved = OmegaConf.to_container(OmegaConf.create(config), resolve=True)
        assert _same(resolved, config)
    assert _markers(folder) == []
    assert EVIL_MODULE not in sys.modules
    return out


def _same(a: Any, b: Any) -> bool:
    """Equal as config data (NaN equal to NaN, tuples as lists, keys as OmegaConf keeps them)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return len(a) == len(b) and all(k in a and _same(a[k], v) for k, v in b.items())
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b) and type(a) is type(b)


@settings(max_examples=250)
@given(data=st.data())
@example(data=None)
def test_any_stored_config_is_data_or_refused_and_runs_nothing(
    evil: Path, data: st.DataObject | None
) -> None:
    """Whatever a stored config holds, the check passes plain data or refuses it, and nothing runs or imports."""
    if data is None:  # the explicit example: the payload the issue names, as the value of an ordinary key
        config: Any = {"grid": {"_target_": "bev360.geometry.BEVGrid", "rows": "${oc.create:{_target_: "
                       f"{EVIL_MODULE}.run}}}}"}}  # fmt: skip
    else:
        config = data.draw(_configs(evil).map(lambda c: c if isinstance(c, dict) else {"model": c}))
    result = _check(config, evil)
    if not isinstance(result, Exception):  # what passed has only registered targets and no interpolation
        text = repr(config)
        assert "${" not in text
        for target in _walk_targets(config):
            assert isinstance(target, str) and is_registered(target)


def _walk_targets(value: Any) -> Iterator[Any]:
    if isinstance(value, dict):
        if "_target_" in value:
            yield value["_target_"]
        for item in value.values():
            yield from _walk_targets(item)
    elif isinstance(value, list | tuple):
        for item in value:
            yield from _walk_targets(item)


@settings(max_examples=150)
@given(
    config=st.one_of(st.none(), st.integers(), st.text(max_size=5), st.lists(st.integers(), max_size=2)),
    version=st.one_of(
        st.none(), st.text(max_size=8), st.sampled_from(["0.1.0", "99.0", "0.0.1", "1.2.dev3", 1.0])
    ),
    schema=st.one_of(st.none(), st.integers(), st.sampled_from([True, 2.0, "2", [2]])),
)
def test_any_version_keys_and_shapes_are_checked(evil: Path, config: Any, version: Any, schema: Any) -> None:
    """Any ``bev360_version`` / ``bev360_record_schema`` and any non-mapping config raise only documented errors."""
    written = {k: v for k, v in ((VERSION_KEY, version), (SCHEMA_KEY, schema)) if v is not None}
    _check(config, evil, written=written)
    _check({"seed": 0}, evil, written=written)


@settings(max_examples=100)
@given(
    checkpoint=st.dictionaries(
        st.sampled_from([CONFIG_KEY, "state_dict", VERSION_KEY, SCHEMA_KEY, "global_step"]),
        st.one_of(
            st.none(), st.integers(), st.text(max_size=6), st.dictionaries(st.text(max_size=4), st.integers())
        ),
        max_size=4,
    ),
    build=st.one_of(st.none(), st.lists(st.sampled_from(["model", "grid", "missing"]), max_size=2)),
)
def test_a_checkpoint_of_any_shape_gives_its_config_or_a_documented_error(
    evil: Path, checkpoint: dict[str, Any], build: list[str] | None
) -> None:
    """stored_run_config of any checkpoint dict returns a checked config or raises a documented error."""
    try:
        stored_run_config(checkpoint, "fuzz.ckpt", build=build)
    except DOCUMENTED as err:
        assert "fuzz.ckpt" in str(err) and "\n" not in str(err)
    assert _markers(evil) == [] and EVIL_MODULE not in sys.modules


REGISTERED = [
    "bev360.geometry.BEVGrid",
    "bev360.geometry.DualFisheyeCamera",
    "bev360.losses.BEVLoss",
    "bev360.models.necks.AGPNeck",
    "bev360.models.samplers.DenseSampler",
    "bev360.models.samplers.CoarseFineSampler",
    "torch.optim.Adam",
]
JSON_VALUES = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(),
        st.integers(min_value=10**30, max_value=10**40),
        st.floats(),
        st.text(max_size=6),
    ),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=2),
    max_leaves=6,
)


@st.composite
def registered_node(draw: st.DrawFn) -> dict[str, Any]:
    """A registered target with its own parameter names (a few misspelt) holding values of any JSON type."""
    import inspect

    from bev360.registry import resolve

    target = draw(st.sampled_from(REGISTERED))
    names = [n for n in inspect.signature(resolve(target)).parameters if n not in ("self", "args", "kwargs")]
    keys = st.sampled_from(names) | st.sampled_from(names).map(lambda n: n[:-1] or "x")
    node = draw(st.dictionaries(keys, JSON_VALUES, max_size=4))
    return {**node, "_target_": target, **({"_partial_": True} if draw(st.booleans()) else {})}


@settings(max_examples=200)
@given(node=registered_node(), where=st.sampled_from(["grid", "model", "optimizer"]))
def test_registered_targets_with_any_values_fit_or_are_refused(
    evil: Path, node: dict[str, Any], where: str
) -> None:
    """Any values given to a registered target's parameters pass or are one StoredConfigTypeError naming the key."""
    result = _check({where: node, "seed": 0}, evil)
    if isinstance(result, Exception):
        assert f"`{CONFIG_KEY}`" in str(result)


@pytest.mark.parametrize("depth", [65, 500, 5000])
def test_deep_nesting_is_refused_without_recursing_out(evil: Path, depth: int) -> None:
    """A stored config nested past MAX_STORED_DEPTH is one StoredConfigError, at any depth."""
    with pytest.raises(StoredConfigError, match=r"nested deeper than 64 levels"):
        check_stored_config(_deep(depth), file="checkpoint fuzz.ckpt")


def test_a_target_outside_the_registry_is_never_imported(evil: Path) -> None:
    """A `_target_` naming our marker module is refused by name: the module is not even imported."""
    with pytest.raises(UnregisteredTargetError, match=rf"model\._target_ = '{EVIL_MODULE}\.run'"):
        check_stored_config({"model": {"_target_": f"{EVIL_MODULE}.run"}}, file="checkpoint fuzz.ckpt")
    assert _markers(evil) == [] and EVIL_MODULE not in sys.modules


# ---------------------------------------------------------------------------------------------- config.json
def _config_json(folder: Path) -> st.SearchStrategy[bytes]:
    """Bytes of a pretrained folder's config.json: the parts a rebuild needs holding anything, or junk."""
    import json

    from bev360.models.hub import FORMAT_VERSION

    parts = st.fixed_dictionaries(
        {
            "bev360_format": st.one_of(st.just(FORMAT_VERSION), st.integers(-1, 3), st.none(), st.floats()),
            "backbone": _configs(folder),
            "sampler": st.one_of(registered_node(), _configs(folder)),
            "grid": st.one_of(st.just({"_target_": "bev360.geometry.BEVGrid"}), _configs(folder)),
            "camera": st.one_of(st.just({"_target_": "bev360.geometry.DualFisheyeCamera"}), _configs(folder)),
        },
        optional={"image_size": JSON_VALUES, VERSION_KEY: st.text(max_size=6), SCHEMA_KEY: st.integers()},
    )

    def dumped(config: dict[str, Any]) -> bytes:
        try:
            return json.dumps(config, default=repr).encode("utf-8", errors="surrogatepass")
        except (TypeError, ValueError):  # keys JSON cannot write (a tuple): a file bev360 never sees
            return b"{}"

    return st.one_of(parts.map(dumped), st.binary(max_size=40))


@settings(max_examples=200)
@given(data=st.data())
def test_any_config_json_is_read_as_data_or_refused(evil: Path, data: st.DataObject) -> None:
    """read_config (BEVNet.from_pretrained's reader) of any bytes raises only documented errors and runs nothing."""
    from bev360.models.hub import PretrainedFormatError, read_config

    path = evil / "config.json"
    path.write_bytes(data.draw(_config_json(evil)))
    try:
        read_config(path)
    except (PretrainedFormatError, *DOCUMENTED) as err:
        assert str(path) in str(err) and "\n" not in str(err)
    assert _markers(evil) == [] and EVIL_MODULE not in sys.modules


@pytest.mark.parametrize(
    "text", ["[" * 100_000 + "]" * 100_000, '{"bev360_format": ' + "9" * 5000 + "}"], ids=["deep", "long_int"]
)
def test_config_json_that_json_cannot_decode_is_a_format_error(evil: Path, text: str) -> None:
    """Found by hand from the record reader's cases: deep nesting and a 5,000-digit integer are format errors."""
    from bev360.models.hub import PretrainedFormatError, read_config

    path = evil / "config.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(
        PretrainedFormatError, match=r"config\.json (is not readable JSON|nests its JSON too deep)"
    ):
        read_config(path)
