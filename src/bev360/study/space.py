"""The search space of a study, written in Hydra's sweep syntax as hydra-optuna-sweeper users know it.

``params`` maps an override key to ``interval(a, b)`` (float, or int when both ends are ints), ``range(a, b[,
step])`` (the values a, a + step, … up to b inclusive), ``choice(x, y, …)`` or ``x,y,…`` (categorical), each with
an optional ``tag(log, …)`` for a log scale; a plain value fixes the key for every trial.

Every key is checked against the composed config before the study is created (:func:`check_keys`): a key that
names nothing there (and is no ``+key`` append) is refused naming the nearest real key, instead of failing each
trial that tries it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import optuna
from omegaconf import DictConfig, ListConfig, OmegaConf
from optuna.distributions import (
    BaseDistribution,
    CategoricalDistribution,
    FloatDistribution,
    IntDistribution,
)

from bev360.errors import UserError


class SearchSpaceError(UserError, ValueError):
    """A search-space entry that cannot be used; the message names the key and the fix."""


class UnknownParamError(SearchSpaceError):
    """A ``params`` key (or a swept command-line key) that names nothing in the composed config."""


def check_keys(params: Mapping[str, Any] | None, arguments: Sequence[str], config: DictConfig) -> None:
    """Refuse a ``hydra.sweeper.params`` key, or a swept key of the command line, that is neither a key of the
    composed ``config`` nor a config group (``hydra.runtime.choices``), unless it is added (``+key``, ``++key``).

    Raises :class:`UnknownParamError` naming the key and the nearest real one; called before the study exists, so
    a misspelt key creates no study and no FAIL trial.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType

    from bev360.cli import key_paths, nearest_key

    parser = OverridesParser.create()
    entries = [
        ("hydra.sweeper.params", f"{key}={_param_text(key, value)}") for key, value in (params or {}).items()
    ]
    entries += [("the command line", arg) for arg in arguments]
    choices = OmegaConf.select(config, "hydra.runtime.choices", default=None, throw_on_missing=False)
    groups = {str(k) for k in choices.keys()} if isinstance(choices, DictConfig) else set()
    known: list[str] | None = None
    for where, line in entries:
        try:
            (override,) = parser.parse_overrides([line])
        except Exception:  # SearchSpace.parse reports it, naming the override
            continue
        if where == "the command line" and not override.is_sweep_override():
            continue  # Hydra composed the config with it: it exists
        key = override.key_or_group
        if (
            override.type in (OverrideType.ADD, OverrideType.FORCE_ADD)
            or key in groups
            or _has_key(config, key)
        ):
            continue
        known = known if known is not None else [*key_paths(config), *sorted(groups)]
        near = nearest_key(key, known)
        hint = f"did you mean {near}?" if near else "see `python -m bev360.train --cfg job` for the keys"
        raise UnknownParamError(
            f"{where}: {key} is no key of the config; {hint} (no study was created or changed)"
        )


def _has_key(node: Any, key: str) -> bool:
    """Whether the dotted ``key`` is in the config ``node``, read without resolving anything (a missing value or a
    key under an interpolation counts as there: what it will hold is not known yet)."""
    for part in key.split("."):
        if node._is_missing() or node._is_none() or node._is_interpolation():
            return True
        if isinstance(node, DictConfig):
            if part not in node.keys():
                return False
            node = node._get_node(part)
        elif isinstance(node, ListConfig):
            if not part.isdigit() or int(part) >= len(node):
                return False
            node = node._get_node(int(part))
        else:
            return False  # a plain value has no keys under it
    return True


def hydra_value(value: Any) -> str:
    """``value`` written as a Hydra override value (floats keep full precision, None is null)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


@dataclass(frozen=True)
class SearchSpace:
    """Searched keys with their Optuna distributions, and the keys every trial fixes."""

    distributions: Mapping[str, BaseDistribution]
    fixed: tuple[str, ...] = ()

    @classmethod
    def parse(cls, params: Mapping[str, Any] | None, arguments: Sequence[str] = ()) -> SearchSpace:
        """``hydra.sweeper.params`` plus the command line's overrides (sweep syntax there is searched too)."""
        from hydra.core.override_parser.overrides_parser import OverridesParser

        parser = OverridesParser.create()
        lines = [f"{key}={_param_text(key, value)}" for key, value in (params or {}).items()]
        try:
            parsed = parser.parse_overrides([*lines, *arguments])
        except Exception as err:  # Hydra's OverrideParseException names the bad override
            # Its message spans lines (override, cause, a link): joined, so the error stays one line.
            text = "; ".join(line.strip() for line in str(err).splitlines() if line.strip())
            raise SearchSpaceError(f"hydra.sweeper.params: {text}") from err
        distributions: dict[str, BaseDistribution] = {}
        fixed: list[str] = []
        for override in parsed:
            key = override.get_key_element()
            if override.is_sweep_override():
                try:
                    distributions[key] = _distribution(key, override)
                except SearchSpaceError:
                    raise
                # Optuna's own checks, e.g. a step too fine to count (decimal.InvalidOperation, an ArithmeticError)
                except (ValueError, ArithmeticError) as err:
                    raise SearchSpaceError(
                        f"{key}: {override.input_line!r} is no distribution Optuna can sample "
                        f"({type(err).__name__}: {err})"
                    ) from err
            else:
                distributions.pop(key, None)  # a plain value on the command line fixes a searched key
                assert override.input_line is not None  # parse_overrides keeps every override's text
                fixed.append(override.input_line)
        if not distributions:
            raise SearchSpaceError(
                "the study searches nothing: set hydra.sweeper.params, e.g. "
                "`model.loss.gamma: interval(0.0, 5.0)` (see conf/hparams_search/gamma_optuna.yaml)"
            )
        return cls(distributions=distributions, fixed=tuple(fixed))

    def suggest(self, trial: optuna.Trial) -> dict[str, Any]:
        """Draw every searched key for ``trial`` (an enqueued trial gets its fixed values)."""
        out: dict[str, Any] = {}
        for name, dist in self.distributions.items():
            if isinstance(dist, FloatDistribution):
                out[name] = trial.suggest_float(name, dist.low, dist.high, log=dist.log, step=dist.step)
            elif isinstance(dist, IntDistribution):
                out[name] = trial.suggest_int(name, dist.low, dist.high, log=dist.log, step=dist.step)
            else:
                assert isinstance(dist, CategoricalDistribution)
                out[name] = trial.suggest_categorical(name, list(dist.choices))
        return out

    def overrides(self, values: Mapping[str, Any]) -> list[str]:
        """The Hydra overrides that set the searched keys to ``values``."""
        return [f"{name}={hydra_value(values[name])}" for name in self.distributions]

    def check_point(self, point: Mapping[str, Any], where: str) -> dict[str, Any]:
        """An ``enqueue`` entry as parameters, checked against the space (searched keys, values in range)."""
        if not isinstance(point, Mapping) or not point:
            raise SearchSpaceError(f"{where} must be a non-empty mapping of searched keys to values")
        unknown = sorted(set(point) - set(self.distributions))
        if unknown:
            raise SearchSpaceError(
                f"{where}: {unknown} are not searched; hydra.sweeper.params searches {sorted(self.distributions)}"
            )
        out = {}
        for name, value in point.items():
            dist = self.distributions[name]
            if isinstance(dist, CategoricalDistribution):
                if value not in dist.choices:
                    raise SearchSpaceError(f"{where}: {name}={value!r} is not one of {list(dist.choices)}")
                out[name] = value
                continue
            assert isinstance(dist, FloatDistribution | IntDistribution)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not dist.low <= value <= dist.high
            ):
                raise SearchSpaceError(
                    f"{where}: {name}={value!r} must be a number in [{dist.low}, {dist.high}]"
                )
            out[name] = float(value) if isinstance(dist, FloatDistribution) else int(value)
        return out


def _param_text(key: str, value: Any) -> str:
    if isinstance(value, str | int | float | bool):
        return str(value)
    raise SearchSpaceError(
        f"hydra.sweeper.params.{key}: {value!r} is not a sweep expression; write e.g. interval(0.0, 5.0), "
        "range(1, 8), choice(a, b) or a,b"
    )


def _distribution(key: str, override: Any) -> BaseDistribution:
    """The Optuna distribution of one sweep override (interval / range / choice, optionally tagged log)."""
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep

    sweep = override.value()
    log = "log" in sweep.tags
    unknown_tags = sorted(set(sweep.tags) - {"log"})
    if unknown_tags:
        raise SearchSpaceError(f"{key}: unknown tag(s) {unknown_tags}; the only tag understood is `log`")
    if isinstance(sweep, IntervalSweep):
        low, high = sweep.start, sweep.end
        assert low is not None and high is not None  # the parser sets both ends of an interval
        if not (math.isfinite(low) and math.isfinite(high) and low <= high):
            raise SearchSpaceError(f"{key}: interval({low}, {high}) needs finite ends with low <= high")
        if log and low <= 0:
            raise SearchSpaceError(f"{key}: a log-scale interval needs low > 0, got {low}")
        if isinstance(low, int) and isinstance(high, int):
            return IntDistribution(low, high, log=log)
        return FloatDistribution(float(low), float(high), log=log)
    if isinstance(sweep, RangeSweep):
        start, stop, step = sweep.start, sweep.stop, sweep.step
        assert start is not None and stop is not None  # the parser sets both ends of a range
        if step is None or not all(map(math.isfinite, (start, stop, step))) or step <= 0 or stop < start:
            raise SearchSpaceError(
                f"{key}: range({start}, {stop}, {step}) needs finite numbers with start <= stop and step > 0"
            )
        if log:
            raise SearchSpaceError(f"{key}: a range has a step, which Optuna cannot combine with a log scale")
        if isinstance(start, int) and isinstance(stop, int) and isinstance(step, int):
            return IntDistribution(start, stop, step=step)
        return FloatDistribution(float(start), float(stop), step=float(step))
    if isinstance(sweep, ChoiceSweep):
        if log:
            raise SearchSpaceError(f"{key}: `log` does not apply to a choice")
        choices = tuple(sweep.list)
        valid = tuple(c for c in choices if c is None or isinstance(c, bool | int | float | str))
        if not choices or len(valid) != len(choices):
            raise SearchSpaceError(
                f"{key}: choice(...) needs null, booleans, numbers or strings, got {choices}"
            )
        return CategoricalDistribution(valid)
    raise SearchSpaceError(f"{key}: unsupported sweep {override.input_line!r}; use interval, range or choice")
