"""The front door of the Hydra commands: the command line is checked before Hydra creates a run folder.

``hydra_command`` wraps each ``@hydra.main`` entry point (train, eval, bench, predict, export). Before Hydra runs,
it composes the config the command line asks for and refuses it, in one ``error:`` line and exit status 2, when

- an override names a key the config tree does not have (``model.loss.gama=2``), or adds one nothing reads
  (``+loss.gamma=5``): the message names the nearest real key (``difflib``), never ``+key`` as the fix;
- a group option does not exist (``sampler=dnese``): the message lists the options;
- a required value is unset (``eval`` without ``ckpt_path``);
- a ``_target_`` is unregistered or a value has the wrong type (:func:`bev360.config.check_config`);
- the accelerator asked for is not there (``trainer=gpu`` without CUDA names ``trainer=cpu``);
- the data root holds no data set and is not the default synthetic root (:mod:`bev360.data.datamodule`).

Only then does Hydra create the run folder and run the command. A command line with a Hydra flag (``--help``,
``--cfg``, ``-m``, ...) goes to Hydra as it is: Hydra answers it, and each job of a multirun checks its own config.
"""

from __future__ import annotations

import difflib
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

from omegaconf import DictConfig, OmegaConf

from bev360.errors import ConfigKeyError, DeviceError, UserError

#: Top-level config nodes that are open mappings of name → ``_target_`` node: a ``+`` entry there is a new part.
OPEN_NODES = ("callbacks", "logger")
#: What ``${hydra:runtime.output_dir}`` resolves to while the front door checks a config (no folder is made).
PRECHECK_OUTPUT_DIR = "/nonexistent/bev360-precheck"
#: Accelerator names that need CUDA.
CUDA_ACCELERATORS = ("gpu", "cuda")


class ConfigOptionError(UserError, ValueError):
    """A config group option that does not exist (``sampler=dnese``), or an override Hydra cannot parse."""


# ---------------------------------------------------------------------------------------------- key paths
def key_paths(node: Any, prefix: str = "") -> Iterator[str]:
    """Every dotted key path of a config (nodes and leaves), without resolving interpolations."""
    if isinstance(node, DictConfig):
        if node._is_missing() or node._is_none() or node._is_interpolation():
            return  # nothing under it without resolving
        items: Iterable[tuple[Any, Any]] = ((k, node._get_node(k)) for k in node.keys())
    elif isinstance(node, Mapping):
        items = node.items()
    else:
        return
    for key, child in items:
        path = f"{prefix}.{key}" if prefix else str(key)
        yield path
        yield from key_paths(child, path)


def nearest_key(key: str, known: Sequence[str]) -> str | None:
    """The real key a user most likely meant by ``key``: same ending first (``loss.gamma`` → ``model.loss.gamma``),
    else the closest spelling (``model.loss.gama`` → ``model.loss.gamma``); None when nothing is close."""
    known = [k for k in known if k != key and not k.startswith("hydra.")]
    same_end = sorted((k for k in known if k.endswith(f".{key}")), key=len)
    if same_end:
        return same_end[0]
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.75)
    if close:
        return close[0]
    # a misspelt last part under a real parent: compare the last part among that parent's keys only
    parent, _, last = key.rpartition(".")
    siblings = [k.rpartition(".")[2] for k in known if k.rpartition(".")[0] == parent]
    close = difflib.get_close_matches(last, siblings, n=1, cutoff=0.6)
    if close:
        return f"{parent}.{close[0]}" if parent else close[0]
    return None


def unknown_key_error(key: str, known: Sequence[str], value: str | None = None) -> ConfigKeyError:
    """The one-line refusal of an unknown key, naming the nearest real one."""
    guess = nearest_key(key, known)
    shown = key if value is None else f"{key}={value}"
    if guess is not None:
        return ConfigKeyError(
            f"unknown config key {key}; did you mean {guess}? (set it with {guess}=...; {shown} was not applied)"
        )
    return ConfigKeyError(
        f"unknown config key {key}: the config has no such key and nothing would read it ({shown} was not "
        "applied); list the keys with --cfg job"
    )


# ---------------------------------------------------------------------------------------------- the checks
def _select_node(cfg: DictConfig, path: str) -> Any:
    """The config node at a dotted ``path`` (unresolved), or None when the path does not exist."""
    node: Any = cfg
    for part in path.split("."):
        if not isinstance(node, DictConfig) or part not in node:
            return None
        node = node._get_node(part)
    return node


def _is_target_node(node: Any) -> bool:
    return isinstance(node, DictConfig) and "_target_" in node


def added_key_problem(key: str, base: DictConfig) -> bool:
    """True when ``+key`` adds a key nothing reads: its parent is neither a ``_target_`` node (whose signature
    :func:`bev360.config.check_types` checks it against), nor an open mapping given to one (``data.class_map``), nor
    an open top-level node (``callbacks``, ``logger``), nor ``hydra``."""
    parts = key.split(".")
    if parts[0] == "hydra" or (len(parts) > 1 and parts[0] in OPEN_NODES):
        return False
    if _select_node(base, key) is not None:
        return False  # `++key` on a key that exists: a plain change
    parent_path = ".".join(parts[:-1])
    if not parent_path:
        return True  # a new top-level key: no code reads it
    parent = _select_node(base, parent_path)
    if parent is None:
        return True  # the parent does not exist either
    if _is_target_node(parent):
        return False  # check_types judges it against the target's parameters
    grand_path = ".".join(parts[:-2])
    grand = base if not grand_path else _select_node(base, grand_path)
    # an open mapping that is one parameter of a target (data.class_map, data.synthetic): its entries are free
    return not (isinstance(parent, DictConfig) and _is_target_node(grand))


def check_overrides(overrides: Sequence[str], cfg: DictConfig, base: DictConfig | None) -> None:
    """Refuse ``+key`` / ``++key`` overrides that add a key nothing reads (``base``: the config composed without them)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType

    if base is None:
        return
    known = list(key_paths(base))
    groups = _group_names(cfg)
    for override in OverridesParser.create().parse_overrides(list(overrides)):
        if override.type not in (OverrideType.ADD, OverrideType.FORCE_ADD):
            continue
        key = override.key_or_group
        if key in groups or override.package is not None:
            continue  # a config group (`+experiment=x`): Hydra checked the option exists
        if added_key_problem(key, base):
            raise unknown_key_error(key, known, override.get_value_element_as_str())


def _group_names(cfg: DictConfig) -> set[str]:
    choices = OmegaConf.select(cfg, "hydra.runtime.choices", default=None)
    return {str(k) for k in (choices or {})}


def adding_overrides(overrides: Sequence[str]) -> list[str]:
    """The ``+key=`` / ``++key=`` overrides of a command line (config keys and groups alike)."""
    return [o for o in overrides if o.startswith("+")]


def check_required(cfg: DictConfig, command: str) -> None:
    """Refuse a config with a required value left unset (``???``), naming the key."""
    missing = sorted(k for k in _literal_missing(cfg) if not k.startswith("hydra."))
    if missing:
        given = " ".join(f"{k}=..." for k in missing)
        raise ConfigKeyError(f"{command} needs {given}; missing: {', '.join(missing)} (see --help)")


def _literal_missing(node: Any, prefix: str = "") -> Iterator[str]:
    """Dotted paths of the values written ``???`` (required), without resolving any interpolation."""
    from omegaconf import ListConfig

    if isinstance(node, DictConfig):
        items: Iterable[tuple[Any, Any]] = ((k, node._get_node(k)) for k in node.keys())
    elif isinstance(node, ListConfig):
        items = ((i, node._get_node(i)) for i in range(len(node)))
    else:
        return
    for key, child in items:
        path = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(child, DictConfig | ListConfig):
            if child._is_missing() and not child._is_interpolation():
                yield path
            else:
                yield from _literal_missing(child, path)
        elif child is not None and child._value() == "???":
            yield path


def check_device(cfg: DictConfig) -> None:
    """Refuse ``trainer.accelerator=gpu`` (``trainer=gpu``, ``trainer=ddp``) where torch sees no CUDA device."""
    accelerator = OmegaConf.select(cfg, "trainer.accelerator", default=None, throw_on_missing=False)
    if not isinstance(accelerator, str) or accelerator.lower() not in CUDA_ACCELERATORS:
        return
    import torch

    if not torch.cuda.is_available():
        raise DeviceError(
            f"trainer.accelerator={accelerator} needs a CUDA GPU, and torch sees none on this machine "
            f"(torch {torch.__version__}, torch.cuda.is_available() is False): use trainer=cpu"
        )


# ---------------------------------------------------------------------------------------------- composition
def compose_checked(config_name: str, overrides: Sequence[str]) -> DictConfig:
    """Compose ``config_name`` with ``overrides`` as Hydra would, turning Hydra's composition errors into one-line
    :class:`~bev360.errors.UserError`\\s that name the real key or the options; then refuse unknown added keys."""
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    from bev360.config import compose_config

    # The run folder is named only so ${hydra:runtime.output_dir} resolves: nothing is created here.
    placeholder = [f"hydra.runtime.output_dir={PRECHECK_OUTPUT_DIR}"]
    try:
        cfg = compose_config(config_name, [*overrides, *placeholder])
    except MissingConfigException as err:
        raise _missing_option_error(err) from None
    except OverrideParseException as err:
        raise ConfigOptionError(f"cannot parse the command line: {_one_line(err)}") from None
    except ConfigCompositionException as err:
        raise _composition_error(err, config_name, overrides) from None
    adds = adding_overrides(overrides)
    if adds:
        kept = [o for o in overrides if o not in adds or _is_group_add(o, cfg)]
        base = compose_config(config_name, [*kept, *placeholder])
        check_overrides(adds, cfg, base)
    return cfg


def _is_group_add(override: str, cfg: DictConfig) -> bool:
    key = override.lstrip("+").partition("=")[0].partition("@")[0]
    return key in _group_names(cfg)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def _missing_option_error(err: Any) -> ConfigOptionError:
    text = str(err)
    wanted = text.split("Could not find '", 1)[1].split("'", 1)[0] if "Could not find '" in text else None
    options = list(getattr(err, "options", None) or [])
    if wanted is not None and "/" in wanted:
        group, _, option = wanted.rpartition("/")
        listed = ", ".join(options) if options else "none"
        guess = difflib.get_close_matches(option, options, n=1, cutoff=0.5)
        hint = f"did you mean {group}={guess[0]}? " if guess else ""
        return ConfigOptionError(f"unknown option {group}={option}; {hint}options of {group}: {listed}")
    return ConfigOptionError(_one_line(err).split(" Config search path:")[0])


def _composition_error(err: Any, config_name: str, overrides: Sequence[str]) -> UserError:
    from bev360.config import compose_config

    text = str(err)
    if "Could not override '" in text:
        key = text.split("Could not override '", 1)[1].split("'", 1)[0]
        rest = [o for o in overrides if o.partition("=")[0].lstrip("~") != key]
        try:
            known = list(key_paths(compose_config(config_name, rest)))
        except Exception:  # the rest does not compose either: name the key alone
            known = []
        value = next((o.partition("=")[2] for o in overrides if o.partition("=")[0] == key), None)
        return unknown_key_error(key, known, value)
    if "Could not append to config. An item is already at '" in text:
        key = text.split("An item is already at '", 1)[1].split("'", 1)[0]
        return ConfigKeyError(f"{key} already exists: set it with {key}=... (without the +)")
    if "Could not delete from config" in text or "Could not find" in text:
        return ConfigKeyError(_one_line(err))
    return ConfigOptionError(_one_line(err))


# ---------------------------------------------------------------------------------------------- entry points
#: Prechecks a command runs on its composed config, beyond keys and options.
Precheck = Callable[[DictConfig], None]


def is_plain_run(args: Sequence[str]) -> bool:
    """True for a command line of overrides only (no Hydra flag, no sweep like ``a=1,2``): one config to check."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    if any(arg.startswith("-") for arg in args):
        return False
    try:
        parsed = OverridesParser.create().parse_overrides(list(args))
    except OverrideParseException as err:
        raise ConfigOptionError(f"cannot parse the command line: {_one_line(err)}") from None
    return not any(o.is_sweep_override() for o in parsed)


def check_command_line(config_name: str, args: Sequence[str], checks: Sequence[Precheck] = ()) -> None:
    """Compose and check the config of a plain command line; raise a :class:`~bev360.errors.UserError` if refused."""
    from hydra.core.global_hydra import GlobalHydra

    try:
        cfg = compose_checked(config_name, args)
        check_required(cfg, f"bev360.{config_name}")
        for check in checks:
            check(cfg)
    finally:
        GlobalHydra.instance().clear()  # @hydra.main initialises its own


def hydra_command(
    main: Callable[[], Any],
    config_name: str,
    checks: Sequence[Precheck] = (),
    extra_errors: tuple[type[BaseException], ...] = (),
    argv: list[str] | None = None,
) -> None:
    """Run a ``@hydra.main`` entry point behind the front door (module docstring): bad input is one line, exit 2."""
    from bev360.runs import null_group_overrides, user_errors

    args = null_group_overrides(list(sys.argv[1:] if argv is None else argv))
    sys.argv = [sys.argv[0], *args]
    with user_errors(extra_errors):
        if is_plain_run(args):
            check_command_line(config_name, args, checks)
        main()


def check_train_config(cfg: DictConfig) -> None:
    """The train command's prechecks: registry and types, the device, the data root."""
    from bev360.config import check_config

    check_config(cfg, source="the composed train config")
    check_device(cfg)
    check_data_root(cfg)


def check_data_root(cfg: DictConfig) -> None:
    """Refuse a data root that holds no data set before anything is built (see ``Dur360BEVDataModule.root_problem``)."""
    node = cfg.get("data")
    if not _is_target_node(node) or "root" not in node:
        return
    from bev360.data.datamodule import check_root

    root = node.get("root")
    generate_into = node.get("generate_into") if "generate_into" in node else None
    check_root(
        root,
        version=str(node.get("version", "initial")),
        synthetic=node.get("synthetic"),
        generate_into=generate_into,
    )
