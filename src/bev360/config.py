"""Where the Hydra config tree lives, how code outside ``@hydra.main`` composes it, and what a config must be.

One ``compose_config`` serves the commands that compose configs themselves (``bench`` helpers, ``sweep``
trials) and the tests, so a composed config means the same everywhere: the real ``conf/`` tree, the
``hydra`` node included, and ``HydraConfig`` set so ``${hydra:...}`` interpolations resolve.

``check_config`` runs before anything is instantiated: every ``_target_`` must be registered
(:mod:`bev360.registry`), and every value given to a target must fit the type its constructor declares, so a
wrong type names its key and the type expected. Importing this module registers the ``${bev360.run_id:}``
resolver that names run directories: unique per process, shared by the processes of one SLURM job or torchrun,
and the ``${bev360.fast_precision:}`` resolver that picks bf16-mixed only where bf16 is fast.
"""

from __future__ import annotations

import difflib
import inspect
import json
import os
import re
import types
import typing
from collections.abc import Mapping, Sequence
from datetime import datetime
from functools import cache
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from bev360.errors import UserError


def _shipped_dir(name: str) -> Path:
    """``conf`` / ``sweeps``: the repository's folder in a checkout (editable install), else the wheel's copy."""
    here = Path(__file__).resolve().parent
    checkout = here.parents[1] / name
    return checkout if checkout.is_dir() and (here.parent.name == "src") else here / name


#: The Hydra config tree: conf/ of the repository, or bev360/conf of an installed wheel.
CONFIG_DIR = _shipped_dir("conf")
#: Study specs and multirun configs: sweeps/ of the repository, or bev360/sweeps of an installed wheel.
SWEEPS_DIR = _shipped_dir("sweeps")


def compose_config(
    config_name: str = "train",
    overrides: Sequence[str] = (),
    *,
    run_dir: str | Path | None = None,
    job_num: int | None = None,
    config_dir: str | Path = CONFIG_DIR,
) -> DictConfig:
    """Compose ``<config_dir>/<config_name>.yaml`` with Hydra ``overrides`` outside ``@hydra.main``.

    ``run_dir`` becomes the run's output dir (``hydra.run.dir``, ``hydra.runtime.output_dir`` and
    ``paths.output_dir``), as a real run would set it; ``job_num`` sets ``hydra.job.num`` / ``hydra.job.id``
    (a multirun job's number). The config carries its ``hydra`` node and is registered with ``HydraConfig``,
    so ``${hydra:...}`` interpolations and ``HydraConfig.get()`` work afterwards.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    config_dir = Path(config_dir)
    if not (config_dir / f"{config_name}.yaml").is_file():
        raise FileNotFoundError(
            f"{config_dir / (config_name + '.yaml')} not found: compose_config reads the project's conf/ tree "
            "(reinstall bev360, or pass config_dir=)"
        )
    extra: list[str] = []
    if job_num is not None:
        extra += [f"hydra.job.num={job_num}", f"hydra.job.id={job_num}"]
    if run_dir is not None:
        out = str(Path(run_dir).resolve())
        extra += [f"hydra.run.dir={out}", f"hydra.runtime.output_dir={out}", f"paths.output_dir={out}"]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = compose(config_name, overrides=[*overrides, *extra], return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


# ---------------------------------------------------------------------------------------------- run directories
#: Names the run id outright: every process given the same value shares one run directory.
RUN_ID_ENV = "BEV360_RUN_ID"
#: What a run id may contain: it becomes a folder name.
_RUN_ID_CHARS = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
#: The rendezvous id torchrun reports when ``--rdzv-id`` was not given.
_TORCHRUN_DEFAULT_ID = "none"


class RunIdError(RuntimeError):
    """The processes of one run could not be given one run id; the message says which variable to set."""


@cache
def run_id() -> str:
    """This process's run id, which names its run and multirun folders; constant within a process.

    See :func:`resolve_run_id` for where it comes from. Cached, so every copy of a config resolves
    ``hydra.run.dir`` to the same folder.
    """
    return resolve_run_id()


def resolve_run_id() -> str:
    """The run id the environment gives this process, computed afresh (:func:`run_id` is the cached one).

    In this order:

    1. ``$BEV360_RUN_ID``, as given.
    2. A SLURM task, as Lightning sees one (``SLURMEnvironment.detect()``: ``SLURM_NTASKS`` set, the job not
       named ``bash`` or ``interactive``): ``slurm-<SLURM_JOB_ID>``, or ``slurm-<SLURM_ARRAY_JOB_ID>_<task>``
       for an array task. Every task on every node of the job agrees on it, and a requeued job gets it again,
       so it finds the ``hpc_ckpt_<n>.ckpt`` that Lightning's auto-requeue wrote into the run dir.
    3. A torchrun worker (``TORCHELASTIC_RUN_ID`` set): ``torchrun-<rendezvous id>``, the same on every node
       started with the same ``--rdzv-id``. Without ``--rdzv-id`` (torchrun reports ``none``) and more than one
       process, the workers have nothing in common to name one folder by: :class:`RunIdError`.
    4. Otherwise the local start time to the microsecond, then the pid (``2026-12-15_06-45-12_123456-p4242``):
       names sort by start time, and the pid keeps two processes started in the same microsecond apart.

    An id from the environment must be a folder name (letters, digits, ``.``, ``_``, ``-``), else
    :class:`RunIdError` names the variable.
    """
    given = os.environ.get(RUN_ID_ENV)
    if given is not None:
        return _checked_id(given, f"${RUN_ID_ENV}")
    slurm = _slurm_run_id()
    if slurm is not None:
        return slurm
    torchrun = _torchrun_run_id()
    if torchrun is not None:
        return torchrun
    return f"{datetime.now().strftime('%Y-%m-%d_%H-%M-%S_%f')}-p{os.getpid()}"


def _slurm_run_id() -> str | None:
    if "SLURM_JOB_ID" not in os.environ:
        return None  # not under SLURM: no need to import Lightning to say so
    from lightning.fabric.plugins.environments import SLURMEnvironment

    if not SLURMEnvironment.detect():
        return None  # an interactive allocation: each command is its own run
    array_job, array_task = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    if array_job is not None and array_task is not None:
        ident = f"{array_job}_{array_task}"
        source = "$SLURM_ARRAY_JOB_ID_$SLURM_ARRAY_TASK_ID"
    else:
        ident, source = os.environ["SLURM_JOB_ID"], "$SLURM_JOB_ID"
    return _checked_id(f"slurm-{ident}", source)


def _torchrun_run_id() -> str | None:
    rdzv = os.environ.get("TORCHELASTIC_RUN_ID")
    if rdzv is None:
        return None
    if rdzv == _TORCHRUN_DEFAULT_ID:
        world = os.environ.get("WORLD_SIZE", "1")
        if world.isdigit() and int(world) == 1:
            return None  # one process: nothing to agree with
        raise RunIdError(
            f"torchrun started {world} processes without --rdzv-id, so they cannot agree on one run directory: "
            "pass the same --rdzv-id=<unique id> to torchrun on every node (e.g. --rdzv-id=$SLURM_JOB_ID), "
            f"or export {RUN_ID_ENV}=<unique id> on every node, or set hydra.run.dir=<folder>"
        )
    return _checked_id(f"torchrun-{rdzv}", "$TORCHELASTIC_RUN_ID (torchrun --rdzv-id)")


def _checked_id(ident: str, source: str) -> str:
    if not _RUN_ID_CHARS.match(ident):
        raise RunIdError(
            f"{source} gives the run id {ident!r}, which cannot name a folder: use letters, digits, '.', '_' "
            "and '-' only (starting with a letter or digit)"
        )
    return ident


# use_cache: a config pickled to another process (a launcher's job) keeps the id its root resolved first: Hydra's
# load_sweep_config copies the master config's resolver cache into each job's config, so a submitit job resolves
# hydra.sweep.dir to the folder its launcher created, whatever its own environment says.
OmegaConf.register_new_resolver("bev360.run_id", run_id, use_cache=True, replace=True)


# ------------------------------------------------------------------------------------------ mixed precision
@cache
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU runs bf16 convolutions and matmuls natively (oneDNN's bf16 path: AVX-512 or AMX).

    Without it (AVX2-only CPUs) PyTorch falls back to its slow reference kernels under bf16 autocast: on a 2-core
    AVX2 AMD EPYC the quickstart's training step took 37.7 s in bf16-mixed against 1.56 s in fp32 (README
    "Precision on CPU").
    """
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        # a torch without the probe: AVX-512 is what oneDNN's bf16 path needs
        return bool(getattr(torch.cpu, "_is_avx512_supported", lambda: False)())


def fast_precision(accelerator: str = "cpu") -> str:
    """``bf16-mixed`` where bf16 autocast is fast on ``accelerator``, else ``32-true``.

    The ``${bev360.fast_precision:${trainer.accelerator}}`` resolver of the CPU experiments (quickstart, LiDAR
    teacher): a GPU, or a CPU with oneDNN's bf16 path, trains in bf16-mixed; an AVX2-only CPU in fp32, where
    bf16 autocast is some twenty times slower. The run's ``metrics.json`` records the precision it resolved
    to; ``trainer.precision=bf16-mixed`` (or any precision) given explicitly replaces the resolver.
    """
    name = str(accelerator).lower()
    if name == "auto":
        import torch

        name = "gpu" if torch.cuda.is_available() else "cpu"
    if name != "cpu":
        return "bf16-mixed"
    if cpu_has_fast_bf16():
        return "bf16-mixed"
    import logging

    logging.getLogger(__name__).warning(
        "this CPU has no native bf16 (oneDNN's bf16 path needs AVX-512 or AMX), so the run trains in 32-true, "
        "bf16-mixed would be some twenty times slower here; give trainer.precision=bf16-mixed to force it"
    )
    return "32-true"


# use_cache: the warning above is logged once per config, not at every access of trainer.precision
OmegaConf.register_new_resolver("bev360.fast_precision", fast_precision, use_cache=True, replace=True)


# ---------------------------------------------------------------------------------------------- config checks
class ConfigTypeError(UserError, TypeError):
    """Config values that do not fit the types their target declares; nothing was built."""


def check_config(cfg: Any, *, source: str) -> None:
    """Refuse ``cfg`` before anything is built: unregistered ``_target_``\\s, then values of the wrong type.

    The composed config's ``hydra`` node is skipped: Hydra built what it names before any bev360 code ran.
    """
    from bev360 import registry

    registry.check_targets(cfg, source=source, skip=("hydra",))
    check_types(cfg, source=source)


def check_types(cfg: Any, *, source: str) -> None:
    """Check each value given to a ``_target_`` (nested nodes and ``_partial_`` ones included) against its hint.

    A target's parameters come from its signature, their types from its annotations (``typing.get_type_hints``;
    a parameter whose annotation does not resolve is not checked). Values are checked as the config data they
    are, with pydantic in strict JSON mode: a YAML list fits a tuple, a string fits a ``Path``, but ``'4'`` is no
    int and ``2.5`` no int. A value holding a ``_target_`` node is that node's own check. A key the target does
    not take (and no ``**kwargs`` would) is reported too. One error lists every bad key with its full dotted path.
    """
    from bev360 import registry

    problems: list[str] = []
    for path, node in registry.walk_targets(registry.to_plain(cfg, ("hydra",))):
        target = node["_target_"]
        if not isinstance(target, str) or not registry.is_registered(target):
            continue  # check_targets refuses it; nothing to read a signature from
        problems += _node_problems(path, node, registry.resolve(target))
    if problems:
        lines = "\n".join(f"  {p}" for p in problems)
        raise ConfigTypeError(
            f"{source}: {len(problems)} config value(s) do not fit their target, so nothing was built:\n{lines}\n"
            "Fix each key on the command line or in its config file (e.g. data.batch_size=4, a number without "
            "quotes)."
        )


def _node_problems(path: str, node: Mapping[str, Any], target: Any) -> list[str]:
    from bev360.registry import HYDRA_KEYS

    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):  # a builtin without a signature
        return []
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    globalns = _globals_of(target)
    problems = []
    for key, value in node.items():
        if key in HYDRA_KEYS:
            continue
        full = f"{path}.{key}" if path else str(key)
        param = params.get(str(key))
        if param is None or param.kind is inspect.Parameter.POSITIONAL_ONLY:
            if not takes_any:
                names = [n for n, p in params.items() if p.kind is not inspect.Parameter.POSITIONAL_ONLY]
                close = difflib.get_close_matches(str(key), names, n=1, cutoff=0.6)
                hint = f"; did you mean {path + '.' if path else ''}{close[0]}?" if close else ""
                problems.append(f"{full}: not a parameter of {node['_target_']}{hint}")
            continue
        if _holds_target(value) or _is_interpolation(value):
            continue
        hint = _hint(param, globalns)
        if hint is not None and not _fits(hint, value):
            problems.append(
                f"{full}: expected {_type_name(hint)}, got {type(value).__name__} {_short(value)}"
            )
    return problems


def _globals_of(target: Any) -> dict[str, Any]:
    fn = target.__init__ if inspect.isclass(target) else target
    return dict(getattr(inspect.unwrap(fn), "__globals__", {}))


def _hint(param: inspect.Parameter, globalns: dict[str, Any]) -> Any:
    """The parameter's resolved annotation, or None when it has none or it does not resolve."""
    if param.annotation is inspect.Parameter.empty:
        return None
    shim = types.FunctionType((lambda: None).__code__, globalns)
    shim.__annotations__ = {"value": param.annotation}
    try:
        hint = typing.get_type_hints(shim)["value"]
    except Exception:  # a name imported only under TYPE_CHECKING, a string annotation from another module
        return None
    return None if hint is Any else hint


def _fits(hint: Any, value: Any) -> bool:
    import pydantic

    adapter = _adapter(hint)
    if adapter is None:
        return True  # no schema for this type: nothing to check it against
    try:
        adapter.validate_json(json.dumps(value), strict=True)
    except pydantic.ValidationError as err:
        # An instance check alone cannot be judged from config data (the target may convert the value itself).
        return all(e["type"] in ("is_instance_of", "needs_python_object") for e in err.errors())
    except (TypeError, ValueError):  # not JSON data (a value set from Python): leave it to the target
        return True
    return True


_adapters: dict[Any, Any] = {}


def _adapter(hint: Any) -> Any:
    try:
        known = hint in _adapters
    except TypeError:  # an unhashable hint: build it each time
        return _build_adapter(hint)
    if not known:
        _adapters[hint] = _build_adapter(hint)
    return _adapters[hint]


def _build_adapter(hint: Any) -> Any:
    import pydantic

    try:
        return pydantic.TypeAdapter(hint, config=pydantic.ConfigDict(arbitrary_types_allowed=True))
    except Exception:  # pydantic cannot build a schema for it (a Protocol, a bare TypeVar)
        return None


def _holds_target(value: Any) -> bool:
    if isinstance(value, Mapping):
        return "_target_" in value or any(_holds_target(v) for v in value.values())
    if isinstance(value, list | tuple):
        return any(_holds_target(v) for v in value)
    return False


def _is_interpolation(value: Any) -> bool:
    return isinstance(value, str) and "${" in value


def _type_name(hint: Any) -> str:
    """``int``, ``Sequence[int] | None``: the hint without module prefixes."""
    text = hint.__name__ if isinstance(hint, type) and not typing.get_args(hint) else str(hint)
    return re.sub(r"\b(?:[A-Za-z_]\w*\.)+(?=[A-Za-z_]\w*)", "", text)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
