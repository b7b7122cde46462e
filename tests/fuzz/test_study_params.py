"""Fuzzing a study's ``params`` parser: any spec gives a usable search space or one SearchSpaceError."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

from bev360.study.space import SearchSpace, SearchSpaceError, check_keys

# Optuna warns when a range's step does not divide it (and searches the values it reaches); not under test here.
pytestmark = pytest.mark.filterwarnings("ignore:The distribution is specified by:UserWarning")

KEYS = st.sampled_from(["model.loss.gamma", "seed", "optimizer.lr", "model.loss.alpha", "sampler", "a.b_c"])
# Numbers as a user (or a damaged file) may write them inside a sweep expression.
NUMBER_TEXT = st.one_of(
    st.integers(-(10**20), 10**20).map(str),
    st.floats().map(repr),
    st.sampled_from(
        ["0", "1", "-1", "0.0", "1e-3", "1e400", "-1e400", "nan", "inf", "-inf", "1_000", "0x10"]
    ),
)
ATOMS = st.one_of(
    NUMBER_TEXT,
    st.sampled_from(["a", "b", "null", "true", "false", "'x y'", '"q"', "[1,2]", "{a: 1}", "${x}", "", " "]),
)


@st.composite
def sweep_text(draw: st.DrawFn) -> str:
    """A near-valid sweep expression: interval / range / choice / a,b / tag(...) with odd arguments."""
    args = draw(st.lists(ATOMS, max_size=4))
    form = draw(st.sampled_from(["interval", "range", "choice", "commas", "plain", "tag", "broken"]))
    if form == "commas":
        text = ",".join(args)
    elif form == "plain":
        text = args[0] if args else ""
    elif form == "broken":
        text = draw(st.sampled_from(["interval(", "range(1,", "choice)", "tag(log)", "interval(1, 2", "(,)"]))
    else:
        name = form if form != "tag" else draw(st.sampled_from(["interval", "range", "choice"]))
        text = f"{name}({', '.join(args)})"
    if form == "tag" or draw(st.integers(0, 4)) == 0:
        tags = draw(st.lists(st.sampled_from(["log", "int", "LOG", "", "a b"]), min_size=1, max_size=2))
        text = f"tag({', '.join([*tags, text])})"
    return text


PARAM_VALUES = st.one_of(
    sweep_text(),
    st.text(max_size=20),
    st.integers(),
    st.floats(),
    st.booleans(),
    st.none(),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
PARAMS = st.dictionaries(st.one_of(KEYS, st.text(max_size=8)), PARAM_VALUES, max_size=3)
ARGUMENTS = st.lists(st.one_of(st.tuples(KEYS, sweep_text()).map("=".join), st.text(max_size=12)), max_size=2)


def _check_space(space: SearchSpace) -> None:
    """What a parsed space must be: at least one searched key, each with a distribution Optuna can sample."""
    assert space.distributions
    for key, dist in space.distributions.items():
        assert isinstance(key, str) and key
        if isinstance(dist, (FloatDistribution, IntDistribution)):
            assert math.isfinite(dist.low) and math.isfinite(dist.high) and dist.low <= dist.high
            assert not dist.log or dist.low > 0
            assert dist.step is None or (dist.step > 0 and not dist.log)
        else:
            assert isinstance(dist, CategoricalDistribution) and dist.choices
    assert all(isinstance(line, str) and "=" in line for line in space.fixed)


def _parse(params: Any, arguments: list[str]) -> SearchSpace | SearchSpaceError:
    try:
        space = SearchSpace.parse(params, arguments)
    except SearchSpaceError as err:
        assert str(err) and "\n" not in str(err)
        return err
    _check_space(space)
    return space


@settings(max_examples=300)
@given(params=PARAMS, arguments=ARGUMENTS)
@example(params={"model.loss.gamma": "interval(0.0, 5.0)"}, arguments=[])
@example(params={"seed": "range(0, 1e400)"}, arguments=[])
@example(params={"seed": "range(0, 10, 100)"}, arguments=[])
@example(params={"seed": "range(0, 1, 1e-300)"}, arguments=[])
@example(params={"model.loss.gamma": "interval(1e-320, 1)"}, arguments=[])
@example(params={"model.loss.gamma": "tag(log, interval(1e-320, 1e308))"}, arguments=[])
@example(params={"x": None}, arguments=[])
@example(params={"model.loss.gamma": "choice()"}, arguments=[])
@example(params={"model.loss.gamma": "interval(0, 1)"}, arguments=["model.loss.gamma=2"])
@example(params={"model.loss.gamma": "choice()"}, arguments=[])  # found: Hydra's three-line parse error
def test_any_params_spec_parses_or_is_refused(params: dict[Any, Any], arguments: list[str]) -> None:
    """Whatever ``hydra.sweeper.params`` and the command line say, parse gives a usable space or SearchSpaceError."""
    _parse(params, arguments)


@settings(max_examples=200)
@given(key=KEYS, low=st.floats(allow_nan=True), high=st.floats(allow_nan=True), log=st.booleans())
def test_intervals_with_any_float_ends(key: str, low: float, high: float, log: bool) -> None:
    """interval(a, b) with any two floats (NaN, ±inf, subnormals, a > b) is a valid range or refused."""
    spec = f"interval({low!r}, {high!r})"
    result = _parse({key: f"tag(log, {spec})" if log else spec}, [])
    if isinstance(result, SearchSpace):
        dist = result.distributions[key]
        assert isinstance(dist, FloatDistribution) and (dist.low, dist.high, dist.log) == (low, high, log)


@settings(max_examples=200)
@given(key=KEYS, start=st.integers(-50, 50), stop=st.integers(-50, 50), step=st.integers(-3, 200))
def test_ranges_with_any_int_ends_and_step(key: str, start: int, stop: int, step: int) -> None:
    """range(a, b, s) with any ints is refused, or searched exactly over a, a + s, ... up to b."""
    result = _parse({key: f"range({start}, {stop}, {step})"}, [])
    if isinstance(result, SearchSpace):
        dist = result.distributions[key]
        assert isinstance(dist, IntDistribution) and (dist.low, dist.step) == (start, step)
        assert start <= dist.high <= stop


# A composed config in miniature: check_keys reads keys and, under hydra.runtime.choices, the config groups.
CONFIG = OmegaConf.create(
    {
        "seed": 0,
        "model": {"loss": {"gamma": 2.0, "alpha": "${seed}"}, "sampler": "???"},
        "optimizer": None,
        "items": [1, 2],
        "hydra": {"runtime": {"choices": {"sampler": "dense", "backbone": "resnet18"}}},
    }
)


@settings(max_examples=300)
@given(params=PARAMS, arguments=ARGUMENTS)
@example(params={"items.7": "interval(0, 1)"}, arguments=[])
@example(params={"model.loss.gamma.x": "choice(1, 2)"}, arguments=[])
@example(params={"": "interval(0, 1)"}, arguments=["=1,2"])
def test_any_params_keys_are_checked_or_refused(params: dict[Any, Any], arguments: list[str]) -> None:
    """check_keys (run before the study exists) passes or raises SearchSpaceError naming the key, nothing else."""
    try:
        check_keys(params, arguments, CONFIG)
    except SearchSpaceError as err:
        assert str(err) and "\n" not in str(err)


@pytest.mark.parametrize("value", [None, [1, 2], {"a": 1}])
def test_a_value_that_is_not_an_expression_is_refused_naming_the_key(value: Any) -> None:
    """A params value that is neither text nor a number names its key and the expressions to write."""
    with pytest.raises(SearchSpaceError, match=r"hydra\.sweeper\.params\.seed: .* is not a sweep expression"):
        SearchSpace.parse({"seed": value})


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("range(0, 1e400)", r"seed: range\(0, inf, 1\) needs finite numbers"),
        ("range(0, 1, 1e-300)", r"seed: 'seed=range\(0, 1, 1e-300\)' is no distribution Optuna can sample"),
    ],
)
def test_ranges_that_crashed_optuna_are_refused_naming_the_key(spec: str, match: str) -> None:
    """Found by the fuzzer: both raised decimal.InvalidOperation from inside Optuna's FloatDistribution."""
    with pytest.raises(SearchSpaceError, match=match):
        SearchSpace.parse({"seed": spec})


def test_a_parse_error_is_one_line_naming_the_override() -> None:
    """Hydra's parse error spans three lines (override, cause, link); the study's error is one line."""
    with pytest.raises(
        SearchSpaceError, match=r"^hydra\.sweeper\.params: .*'seed=choice\(\)'.*; .*empty choice[^\n]*$"
    ):
        SearchSpace.parse({"seed": "choice()"})
