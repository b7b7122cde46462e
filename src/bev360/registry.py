"""The classes and functions a config may name as ``_target_``: nothing else is instantiated.

Files are data. A config read from a checkpoint, and the composed config (whose ``conf/`` files are read from
disk too), may only name a registered target; :func:`check_targets` walks a config before anything is built and
refuses every other ``_target_`` with the config key that holds it. Checking imports nothing the config names: a
target is matched as a string against the registry, and only a registered one is ever imported
(:func:`resolve`).

Registered by default:

- the project's own classes a config may name: the lit module, the data module, backbones, necks, samplers,
  the loss, the SyncBatchNorm plugin, the Optuna pruning callback, the geometry classes (``_OWN``), and every
  callback and checkpoint-IO plugin of ``bev360.callbacks``, under their public path and their defining
  module's path;
- the third-party classes the ``conf/`` tree builds, by family: torch optimizers and LR schedulers, the
  Lightning ``Trainer``, callbacks, loggers, strategies, plugins, cluster environments and profilers, Optuna
  samplers and pruners;
- the standard-library callables a config needs for values YAML cannot write (``_STDLIB``: a ``signal.Signals``
  member by its name, for the SLURM environment's ``requeue_signal``).

Stored configs (a checkpoint's run config, a pretrained folder's ``config.json``) get one more check, the only
one their readers use: :func:`check_stored_config`. bev360 writes them resolved, so any ``${...}`` left in a value
is refused (resolved when the config is built, it could create a ``_target_`` no check saw, e.g.
``${oc.create:{_target_: ...}}``), and so is a value that is no config data or a file a newer bev360 wrote
(:data:`VERSION_KEY`, :data:`SCHEMA_KEY`); then the targets are checked as above and the values against the
signatures they are given to.

A user adds their own targets in one of two ways:

- in code, before the config is checked: ``bev360.registry.register("my_pkg.necks.MyNeck")`` (a dotted path as
  a config writes it) or ``register(MyNeck)`` (the object itself);
- from an installed package, with no code to run first: an entry point in the group ``bev360.registry``, e.g. in
  its ``pyproject.toml``::

      [project.entry-points."bev360.registry"]
      my_neck = "my_pkg.necks:MyNeck"

  Entry points are read with ``importlib.metadata`` at the first check; each one's object is registered under
  ``my_pkg.necks.MyNeck`` and under its defining module's path. Installing a package is trusting it: an entry
  point is loaded (its module imported) when read.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import re
from collections.abc import Callable, Collection, Iterator, Mapping
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from bev360.config import ConfigTypeError
from bev360.errors import UserError

#: Entry-point group of user-registered targets.
ENTRY_POINT_GROUP = "bev360.registry"

#: Hydra's instantiation keys: never a constructor argument.
HYDRA_KEYS = frozenset({"_target_", "_partial_", "_convert_", "_recursive_", "_args_"})

#: The project's own targets, by the public path configs use.
_OWN = (
    "bev360.lit_module.BEVLitModule",
    "bev360.data.Dur360BEVDataModule",
    "bev360.models.Backbone",
    "bev360.models.backbones.Backbone",
    "bev360.models.BEVNet",
    "bev360.models.necks.UpsampleConcatNeck",
    "bev360.models.necks.AGPNeck",
    "bev360.models.samplers.DenseSampler",
    "bev360.models.samplers.CoarseFineSampler",
    "bev360.models.norms.InstanceNorm2d",
    "bev360.models.sync_batchnorm.TimmSyncBatchNorm",
    "bev360.losses.BEVLoss",
    "bev360.metrics.RangeIoU",
    "bev360.study.pruning.TrialPruning",
    "bev360.geometry.BEVGrid",
    "bev360.geometry.DualFisheyeCamera",
    # LiDAR-teacher distillation (docs/distillation.md)
    "bev360.distill.LidarTeacherModule",
    "bev360.distill.DistillModule",
    "bev360.models.lidar.LidarBEVNet",
    "bev360.models.lidar.PillarEncoder",
    "bev360.losses.DistillLoss",
)

#: Third-party families: (namespace module, base class path); every public subclass in the namespace is registered.
_FAMILIES = (
    ("bev360.callbacks", "lightning.pytorch.callbacks.Callback"),
    ("bev360.callbacks", "lightning.pytorch.plugins.CheckpointIO"),
    ("torch.optim", "torch.optim.Optimizer"),
    ("torch.optim.lr_scheduler", "torch.optim.lr_scheduler.LRScheduler"),
    ("torch.optim.lr_scheduler", "torch.optim.lr_scheduler.ReduceLROnPlateau"),
    ("lightning.pytorch.callbacks", "lightning.pytorch.callbacks.Callback"),
    ("lightning.pytorch.loggers", "lightning.pytorch.loggers.Logger"),
    ("lightning.pytorch.strategies", "lightning.pytorch.strategies.Strategy"),
    ("lightning.pytorch.plugins", "builtins.object"),
    ("lightning.pytorch.plugins.environments", "lightning.fabric.plugins.environments.ClusterEnvironment"),
    ("lightning.pytorch.profilers", "lightning.pytorch.profilers.Profiler"),
    ("optuna.samplers", "optuna.samplers.BaseSampler"),
    ("optuna.pruners", "optuna.pruners.BasePruner"),
)

#: Standard-library callables that build a config value YAML cannot write: ``signal.Signals.__getitem__`` turns a
#: signal's name (``SIGUSR1``) into its ``signal.Signals`` member (conf/trainer/slurm.yaml).
_STDLIB = ("signal.Signals.__getitem__",)

#: Public paths of the Lightning Trainer (its defining module's path is added like every other's).
_TRAINER = ("lightning.pytorch.trainer.Trainer", "lightning.pytorch.Trainer", "lightning.Trainer")

_registered: set[str] = set()
_builtins_loaded = False


class UnregisteredTargetError(UserError, ValueError):
    """A config names a ``_target_`` that is not in the registry; nothing was built."""


class StoredConfigError(UserError, ValueError):
    """A stored config (a checkpoint's run config, a pretrained folder's ``config.json``) that is not plain data
    this bev360 reads: an interpolation, a value that is no config data, a newer version; nothing was built."""


class StoredConfigShapeError(StoredConfigError, TypeError):
    """A stored config that is not a mapping."""


class StoredConfigTypeError(StoredConfigError, ConfigTypeError):
    """Stored config values that do not fit what this bev360 builds (e.g. an argument a later release removed)."""


def register(target: str | Callable[..., Any]) -> str:
    """Allow ``target`` (a dotted path as a config writes it, or a class or function) as ``_target_``.

    Returns the dotted path registered. A path is not imported here: only when a config names it and is built.
    """
    if isinstance(target, str):
        name = target.strip()
        if not name or any(c.isspace() for c in name) or name.startswith(".") or name.endswith("."):
            raise ValueError(f"register() needs a dotted path like 'my_pkg.module.Class', got {target!r}")
        _registered.add(name)
        return name
    if not callable(target):
        raise TypeError(f"register() takes a dotted path or a class or function, got {type(target).__name__}")
    name = _object_path(target)
    _registered.add(name)
    return name


def unregister(target: str | Callable[..., Any]) -> None:
    """Remove a target added with :func:`register` (the built-in targets cannot be removed)."""
    name = target if isinstance(target, str) else _object_path(target)
    if name in _builtin_names():
        raise ValueError(f"{name} is one of bev360's built-in targets and stays registered")
    _registered.discard(name)


def is_registered(target: Any) -> bool:
    """Whether ``target`` (a dotted path, or a class or function) may be instantiated from a config."""
    _load_builtins()
    if isinstance(target, str):
        return target in _registered
    if callable(target):
        return _object_path(target) in _registered
    return False


def registered() -> frozenset[str]:
    """Every registered dotted path (built-in, entry points and :func:`register` calls)."""
    _load_builtins()
    return frozenset(_registered)


def resolve(target: str) -> Any:
    """The object a registered ``_target_`` names (imports it); refuses an unregistered one."""
    if not is_registered(target):
        raise UnregisteredTargetError(f"`{target}` is not a registered target: {_FIX}")
    from hydra.utils import get_object

    return get_object(target)


def walk_targets(cfg: Any, path: str = "") -> Iterator[tuple[str, Mapping[str, Any]]]:
    """Every ``_target_`` node of a plain config as (dotted key path, node), outer nodes first, lists included."""
    if isinstance(cfg, Mapping):
        if "_target_" in cfg:
            yield path, cfg
        for key, value in cfg.items():
            yield from walk_targets(value, f"{path}.{key}" if path else str(key))
    elif isinstance(cfg, list | tuple):
        for i, value in enumerate(cfg):
            yield from walk_targets(value, f"{path}[{i}]")


def to_plain(cfg: Any, skip: tuple[str, ...] = ()) -> Any:
    """A config as plain dicts and lists, interpolations resolved where they resolve; top-level ``skip`` keys left out.

    A top-level node whose interpolations do not resolve here is kept unresolved (its ``${...}`` strings stay), so
    its targets are still checked literally.
    """
    if isinstance(cfg, ListConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    if not isinstance(cfg, DictConfig | Mapping):
        return cfg
    out: dict[str, Any] = {}
    for key in cfg:
        if key in skip:
            continue
        try:
            value = cfg[key]
            value = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
        except OmegaConfBaseException:  # e.g. a ${hydra:...} outside a run: check what is written
            node = cfg._get_node(key) if isinstance(cfg, DictConfig) else None
            value = OmegaConf.to_container(node, resolve=False) if OmegaConf.is_config(node) else str(node)
        out[str(key)] = value
    return out


def check_targets(cfg: Any, *, source: str, skip: tuple[str, ...] = ()) -> None:
    """Refuse ``cfg`` (DictConfig or dict) if any ``_target_`` in it, nested or in a list, is not registered.

    ``source`` names where the config came from (``checkpoint PATH``, ``the composed train config``); the error
    lists every offending key path and target and says how to allow a target. Top-level ``skip`` keys are not
    walked (the composed config's ``hydra`` node, which Hydra itself built before any bev360 code ran).
    """
    plain = to_plain(cfg, skip)
    bad = [
        (f"{path}._target_" if path else "_target_", node["_target_"])
        for path, node in walk_targets(plain)
        if not is_registered(node["_target_"])
    ]
    if bad:
        keys = "; ".join(f"{_one_line(key)} = {_show(target)}" for key, target in bad)
        raise UnregisteredTargetError(
            f"{source}: {len(bad)} `_target_` not registered with bev360.registry, so nothing was built: "
            f"{keys}. {_FIX}"
        )


_FIX = (
    "Only registered classes and functions are instantiated from a config (files are data). Use a checkpoint "
    "or config written by bev360 from a source you trust; to allow a class or function of your own, call "
    'bev360.registry.register("my_pkg.module.Name") before running, or declare it in the `bev360.registry` '
    "entry-point group of your package (see the bev360.registry docstring)."
)


# ---------------------------------------------------------------------------------------------- stored configs
#: Keys under which a checkpoint (at its top level) and a pretrained folder's ``config.json`` record what wrote
#: them: the bev360 release (``"0.1.0"``) and the run-record schema (``bev360.record.SCHEMA_VERSION``).
VERSION_KEY = "bev360_version"
SCHEMA_KEY = "bev360_record_schema"
#: Nesting depth past which a stored config is refused: bev360 writes a handful of levels.
MAX_STORED_DEPTH = 64


def bev360_version() -> str:
    """The installed bev360 release (package metadata, else ``bev360.__version__``)."""
    try:
        return importlib.metadata.version("bev360")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that is not installed
        from bev360 import __version__

        return __version__


def written_by() -> dict[str, Any]:
    """What a checkpoint or ``config.json`` records about the bev360 that writes it: ``{VERSION_KEY, SCHEMA_KEY}``."""
    from bev360.record import SCHEMA_VERSION

    return {VERSION_KEY: bev360_version(), SCHEMA_KEY: SCHEMA_VERSION}


def check_stored_config(
    config: Any,
    *,
    file: str,
    key: str | None = None,
    written: Mapping[str, Any] | None = None,
    build: Collection[str] | None = None,
) -> dict[str, Any]:
    """A stored config (a checkpoint's run config, a pretrained folder's ``config.json``) checked as plain data.

    The one check every reader of a stored config runs before building anything from it (eval, resume, predict,
    export, ``BEVNet.from_pretrained``, the distillation teacher, gpu_check). In order, it refuses:

    - a config that is not a mapping (:class:`StoredConfigShapeError`);
    - any value that is not plain config data (str, number, bool, null, list, mapping), and any string holding an
      OmegaConf interpolation ``${...}``: bev360 writes stored configs resolved, so a legitimate one has none,
      and one left in would be resolved, resolvers and all, when the config is built (:class:`StoredConfigError`);
    - a file written by a newer bev360 (major.minor) or with a newer run-record schema, read from ``written``
      (the checkpoint dict; by default ``config`` itself) under :data:`VERSION_KEY` / :data:`SCHEMA_KEY`;
    - a ``_target_`` outside the registry (:func:`check_targets`);
    - values that do not fit their target's signature, in the top-level keys ``build`` names (all by default):
      :class:`StoredConfigTypeError`, which says when an older bev360 wrote the file (no version key, or an
      older one), e.g. for a sampler argument a later release removed.

    ``file`` names the file in messages (``checkpoint PATH``), ``key`` the entry holding the config in it
    (``bev360_config``). Returns ``config`` (a plain dict) once it passed.
    """
    where = f"{file} (stored config `{key}`)" if key else file
    if not isinstance(config, dict):
        what = f"`{key}` is" if key else "holds"
        raise StoredConfigShapeError(
            f"{file}: {what} a {type(config).__name__}, not the config mapping bev360 writes; use a file written "
            "by bev360 from a source you trust"
        )
    _check_plain(config, where)
    _check_written_by(written if written is not None else config, file)
    check_targets(config, source=where)
    parts = config if build is None else {k: config[k] for k in build if k in config}
    try:
        from bev360.config import check_types

        check_types(parts, source=where)
    except ConfigTypeError as err:
        lines = [line.strip() for line in str(err).splitlines() if line.startswith("  ")]
        problems = "; ".join(lines) if lines else " ".join(str(err).split())
        raise StoredConfigTypeError(
            f"{where}: does not fit what this bev360 ({bev360_version()}) builds, so nothing was built: "
            f"{problems}; {_age(written if written is not None else config)}"
        ) from None
    return config


def _check_plain(value: Any, where: str, path: str = "", depth: int = 0) -> None:
    """Refuse values that are not config data, strings holding an interpolation, and absurd nesting."""
    shown = _one_line(path) if path else "(top level)"
    if depth > MAX_STORED_DEPTH:
        raise StoredConfigError(
            f"{where}: `{shown}` is nested deeper than {MAX_STORED_DEPTH} levels; bev360 writes no such config"
        )
    if isinstance(value, dict):
        for name, item in value.items():
            if not isinstance(name, str | int) or isinstance(name, bool):
                raise StoredConfigError(
                    f"{where}: `{shown}` has a key of type {type(name).__name__} ({_show(name)}); config keys "
                    "are strings"
                )
            _check_plain(item, where, f"{path}.{name}" if path else str(name), depth + 1)
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(item, where, f"{path}[{i}]", depth + 1)
    elif isinstance(value, str):
        if "${" in value:
            raise StoredConfigError(
                f"{where}: `{shown}` holds an OmegaConf interpolation ({_show(value)}); bev360 stores configs "
                "resolved, so this file was edited, and nothing was built: use one written by bev360 from a "
                "source you trust"
            )
    elif value is not None and not isinstance(value, bool | int | float):
        raise StoredConfigError(
            f"{where}: `{shown}` holds a {type(value).__name__}, not config data (str, number, bool, null, list, "
            "mapping); nothing was built: use a file written by bev360 from a source you trust"
        )


def _release(version: str) -> tuple[int, int] | None:
    """(major, minor) of a release string like ``0.1.0`` or ``1.2.dev3``; None if it is none."""
    match = re.match(r"(\d+)\.(\d+)(?:[.+\-a-z0-9]*)$", version)
    return (int(match[1]), int(match[2])) if match else None


def _check_written_by(written: Mapping[str, Any], file: str) -> None:
    """Refuse a file a newer bev360 wrote (release or run-record schema); a file without the keys is older."""
    from bev360.record import SCHEMA_VERSION

    mine = bev360_version()
    if VERSION_KEY in written:
        version = written[VERSION_KEY]
        release = _release(version) if isinstance(version, str) else None
        if release is None:
            raise StoredConfigError(
                f"{file}: `{VERSION_KEY}` is {_show(version)}, not a bev360 release like {mine!r}; use a file "
                "written by bev360"
            )
        if release > (_release(mine) or (0, 0)):
            raise StoredConfigError(
                f"{file}: `{VERSION_KEY}` is {version}: written by a newer bev360 than this one ({mine}), whose "
                "configs this one may build wrongly; upgrade bev360 to read it"
            )
    if SCHEMA_KEY in written:
        schema = written[SCHEMA_KEY]
        if not isinstance(schema, int) or isinstance(schema, bool) or schema < 0:
            raise StoredConfigError(
                f"{file}: `{SCHEMA_KEY}` is {_show(schema)}, not a run-record schema version (0 to "
                f"{SCHEMA_VERSION}); use a file written by bev360"
            )
        if schema > SCHEMA_VERSION:
            raise StoredConfigError(
                f"{file}: `{SCHEMA_KEY}` is {schema}: written with a newer run-record schema than this bev360 "
                f"reads ({SCHEMA_VERSION}); upgrade bev360 to read it"
            )


def _age(written: Mapping[str, Any]) -> str:
    """Which bev360 wrote a file whose config no longer fits, and the way out."""
    version = written.get(VERSION_KEY)
    if version is None:
        return (
            f"the file records no `{VERSION_KEY}`, so an older bev360 wrote it: retrain with this bev360, or read "
            "it with the release that wrote it"
        )
    if version != bev360_version():
        return f"bev360 {version} wrote it: retrain with this bev360, or read it with bev360 {version}"
    return "fix the file, or write it again with bev360"


def _one_line(text: str) -> str:
    """A key path from a file as message text: line breaks and other unprintable characters escaped (``\\n``), so
    the error stays one line whatever the file holds."""
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)


def _show(target: Any) -> str:
    text = repr(target) if isinstance(target, str) else f"<{type(target).__name__}> {target!r}"
    return text if len(text) <= 120 else text[:117] + "..."


def _object_path(obj: Callable[..., Any]) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


def _builtin_names() -> frozenset[str]:
    _load_builtins()
    return _BUILTIN_NAMES


_BUILTIN_NAMES: frozenset[str] = frozenset()


def _load_builtins() -> None:
    """Fill the registry once: own classes, third-party families, then the entry points of installed packages."""
    global _builtins_loaded, _BUILTIN_NAMES
    if _builtins_loaded:
        return
    names: set[str] = set()
    for path in (*_OWN, *_TRAINER):
        names |= {path, _object_path(_import(path))}
    # by the path configs write only: a bound method's own path names a different object
    names |= set(_STDLIB)
    for namespace, base_path in _FAMILIES:
        module = importlib.import_module(namespace)
        base = _import(base_path)
        for attr in getattr(module, "__all__", dir(module)):
            obj = getattr(module, attr, None)
            if attr.startswith("_") or not inspect.isclass(obj) or not issubclass(obj, base):
                continue
            if base is object and not obj.__module__.startswith("lightning."):
                continue  # the plugins namespace: Lightning's own classes only
            if namespace.startswith("bev360.") and obj.__module__ != namespace:
                continue  # a class our module imports (Lightning's ModelCheckpoint) is registered as Lightning's
            names |= {f"{namespace}.{attr}", _object_path(obj)}
    _BUILTIN_NAMES = frozenset(names)
    _registered.update(names)
    _builtins_loaded = True
    for entry_point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = entry_point.load()
        except Exception as err:
            raise ImportError(
                f"entry point {entry_point.name!r} = {entry_point.value!r} of group {ENTRY_POINT_GROUP!r} "
                f"does not load ({err}); fix or uninstall the package that declares it"
            ) from err
        register(entry_point.value.replace(":", "."))
        if callable(obj):
            register(obj)


def _import(path: str) -> Any:
    module, _, attr = path.rpartition(".")
    return getattr(importlib.import_module(module), attr)
