"""One run's bookkeeping: config location, seeding, instantiation of callbacks and loggers, the run summary
(metrics.json and the final table), checkpoint lookup, and the task wrapper around train/eval.

Patterns: docs/reference.md#task-wrapper-and-instantiators (task wrapper, dict-keyed instantiators, rank-zero
logging).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import subprocess
import sys
from collections.abc import Callable, Collection, Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

import lightning as L
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from bev360.config import CONFIG_DIR as CONFIG_DIR
from bev360.config import SWEEPS_DIR as SWEEPS_DIR
from bev360.errors import UserError
from bev360.metrics import count_parameters
from bev360.record import METRICS_FILE as METRICS_FILE
from bev360.record import RunRecord, write_record

F = TypeVar("F", bound=Callable[..., Any])


class RankedLogger(logging.LoggerAdapter):
    """A logger that prefixes messages with the process rank and, by default, logs on rank 0 only."""

    def __init__(self, name: str = __name__, rank_zero_only: bool = True) -> None:
        super().__init__(logging.getLogger(name), extra={})
        self.rank_zero_only = rank_zero_only

    def log(self, level: int, msg: object, *args: Any, **kwargs: Any) -> None:
        """Log ``msg`` on rank 0 (or every rank when ``rank_zero_only`` is False), prefixed with the rank."""
        if not self.isEnabledFor(level):
            return
        rank = getattr(rank_zero_only, "rank", 0) or 0
        if self.rank_zero_only and rank != 0:
            return
        self.logger.log(level, f"[rank: {rank}] {msg}", *args, **kwargs)


log = RankedLogger(__name__)


def task_wrapper(task: F) -> F:
    """Run a task; on failure log the traceback (bad input: its one-line message) and re-raise; always close an
    open W&B run.

    Closing the W&B run matters in multiruns and Optuna loops: otherwise the next WandbLogger silently reuses
    the open run (docs/reference.md#task-wrapper-and-instantiators).
    """

    @functools.wraps(task)
    def wrapped(cfg: DictConfig, *args: Any, **kwargs: Any) -> Any:
        try:
            return task(cfg, *args, **kwargs)
        except _user_error_types() as err:  # bad input: its message says it all (see user_errors)
            # a single run prints it once, as its `error:` line; a sweep's log keeps each job's
            if in_multirun():
                log.error(f"task failed: {type(err).__name__}: {err}")
            raise
        except Exception:
            log.exception("task failed")
            raise
        finally:
            out = OmegaConf.select(cfg, "paths.output_dir", default=None, throw_on_missing=False)
            if out is not None:
                log.info(f"output dir: {out}")
            _finish_wandb()

    return wrapped  # type: ignore[return-value]


def _user_error_types() -> tuple[type[BaseException], ...]:
    """The exceptions that mean bad input (a path, a file, an option), not a bug in bev360."""
    from bev360.config import ConfigTypeError
    from bev360.data.errors import DatasetLayoutError
    from bev360.data.frames import InputError
    from bev360.errors import UserError
    from bev360.models.hub import PretrainedFormatError
    from bev360.record import RecordError
    from bev360.registry import UnregisteredTargetError

    return (UserError, FileNotFoundError, UnregisteredTargetError, PretrainedFormatError, InputError,
            ConfigTypeError, DatasetLayoutError, RecordError)  # fmt: skip


def in_multirun() -> bool:
    """True inside a job of a Hydra multirun (a sweep, an Optuna study), whose sweeper records each job's error."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return False
    return HydraConfig.get().mode == RunMode.MULTIRUN


@contextlib.contextmanager
def user_errors(extra: tuple[type[BaseException], ...] = ()) -> Iterator[None]:
    """Around a command's entry point: bad input ends the process with one line on stderr and exit status 2.

    The line is ``error: <ErrorClass>: <message>`` (the messages name the file or key and the fix); a traceback would only hide
    it. Anything else (a bug) propagates, traceback and all. Inside a multirun job the error is raised as it is,
    so the sweeper records that job as failed and goes on.
    """
    try:
        yield
    except _user_error_types() + extra as err:
        if in_multirun():
            raise
        print(f"error: {one_line_message(err)}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def one_line_message(err: BaseException) -> str:
    """``<ErrorClass>: <message>`` on one line (a ``KeyError``'s message without its quotes)."""
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return f"{type(err).__name__}: {' '.join(text.split())}"


def _finish_wandb() -> None:
    try:
        import wandb
    except ImportError:
        return
    if wandb.run is not None:
        wandb.finish()


#: Groups whose `none` option means "nothing": `<group>=null` on the command line selects it.
NULLABLE_GROUPS = ("logger", "callbacks")


def null_group_overrides(argv: list[str]) -> list[str]:
    """Map ``logger=null`` / ``callbacks=null`` to the ``none`` options (Hydra rejects null group overrides)."""
    out = []
    for arg in argv:
        key, sep, value = arg.partition("=")
        out.append(
            f"{key}=none" if sep and key in NULLABLE_GROUPS and value in ("null", "None", "~") else arg
        )
    return out


def seed_run(seed: int | None) -> int:
    """Seed Python, NumPy, torch and dataloader workers; None draws a seed. Returns the seed used (0 included)."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise TypeError(f"seed must be an integer or null, got {seed!r}; set seed=<int> or seed=null")
    return int(L.seed_everything(seed, workers=True))


def instantiate_callbacks(cfg: DictConfig | None) -> list[L.Callback]:
    """Instantiate every ``_target_`` node of the ``callbacks`` dict (keys are names); null → []."""
    return _instantiate_dict(cfg, "callbacks", L.Callback)


def instantiate_loggers(cfg: DictConfig | None) -> list[Any]:
    """Instantiate every ``_target_`` node of the ``logger`` dict (keys are names); null → []."""
    from lightning.pytorch.loggers import Logger

    return _instantiate_dict(cfg, "logger", Logger)


def _instantiate_dict(cfg: DictConfig | None, group: str, kind: type) -> list[Any]:
    from hydra.utils import instantiate

    if not cfg:
        return []
    if not isinstance(cfg, DictConfig):
        raise TypeError(
            f"config `{group}` must be a mapping of name → _target_ node, got {type(cfg).__name__}"
        )
    objects = []
    for name, node in cfg.items():
        if not isinstance(node, DictConfig) or "_target_" not in node:
            continue  # e.g. a key an experiment set to null to drop that entry
        obj = instantiate(node)
        if not isinstance(obj, kind):
            raise TypeError(f"`{group}.{name!s}` built a {type(obj).__name__}, not a {kind.__name__}")
        objects.append(obj)
    return objects


#: Key under which checkpoints keep the run's chosen config-group options (sampler, backbone, ...).
CHOICES_KEY = "hydra_choices"


def resolved_config(cfg: DictConfig) -> dict[str, Any]:
    """The run config as a plain, fully resolved dict (what checkpoints store); the `hydra` node is left out."""
    # `hydra` is skipped, not resolved: some of its keys (sweep dirs) only resolve inside a multirun job.
    return {str(key): _resolve(cfg, str(key)) for key in cfg if key != "hydra"}


def _resolve(cfg: DictConfig, key: str) -> Any:
    node = cfg[key]
    # Nodes stay attached to the root, so ${grid} and ${hydra:...} inside them still resolve.
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def hydra_choices() -> dict[str, str]:
    """The chosen option of every config group (``backbone``, ``sampler``, ...), or {} outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return {}
    choices = HydraConfig.get().runtime.choices
    return {str(k): str(v) for k, v in choices.items() if v is not None and not str(k).startswith("hydra/")}


class NoCheckpointError(UserError, FileNotFoundError):
    """``ckpt_path=last`` found no ``last.ckpt`` of an earlier run of the task."""


class NoLoadableCheckpointError(UserError, FileNotFoundError):
    """``ckpt_path=last`` found checkpoints, but none of them loads."""


def find_last_checkpoint(log_dir: str | Path, task_name: str, exclude: str | Path | None = None) -> Path:
    """The newest ``last.ckpt`` of an earlier run of ``task_name`` under ``log_dir`` (runs and multiruns) that loads.

    Candidates are tried newest first (by modification time); one that does not load (a run killed while writing
    it, a full disk, a copy cut short) is skipped with a warning naming the file and the reason.
    """
    base = Path(log_dir) / task_name
    skip = Path(exclude).resolve() if exclude is not None else None
    found = [
        p
        for pattern in ("runs/*/checkpoints/last.ckpt", "multiruns/*/*/checkpoints/last.ckpt")
        for p in base.glob(pattern)
        if skip is None or skip not in p.resolve().parents
    ]
    if not found:
        runs = [p for pattern in ("runs/*", "multiruns/*/*") for p in base.glob(pattern) if p.is_dir()]
        seen = (
            f"{len(runs)} run folder(s) there, none with checkpoints/last.ckpt (stopped before their first save?)"
            if runs
            else "no run of it there yet"
        )
        raise NoCheckpointError(
            f"ckpt_path=last: no last.ckpt of task_name={task_name} under {base} ({seen}); start a new run "
            "without ckpt_path, or pass ckpt_path=/path/to/file.ckpt"
        )
    skipped = []
    for path in sorted(found, key=lambda p: p.stat().st_mtime, reverse=True):
        problem = checkpoint_problem(path)
        if problem is None:
            return path
        log.warning(f"ckpt_path=last: skipping {path}: {problem}")
        skipped.append(f"{path}: {problem}")
    listing = "\n".join(f"  {line}" for line in skipped)
    raise NoLoadableCheckpointError(
        f"ckpt_path=last: none of the {len(skipped)} last.ckpt files under {base} loads:\n{listing}\n"
        "Delete the broken files, pass ckpt_path=/path/to/a/good.ckpt (e.g. an epoch_*.ckpt), or start afresh "
        "without ckpt_path"
    )


class CheckpointReadError(UserError, RuntimeError):
    """A file that does not load as a checkpoint with ``torch.load(weights_only=True)``; ``reason`` says why."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint file as data: ``torch.load(weights_only=True)`` onto the CPU, so nothing in it runs.

    The one reader of checkpoint files (eval, resume lookup, predict/export, the distillation teacher, gpu_check);
    what a caller builds from the stored config it checks against the registry first. Raises
    :class:`CheckpointReadError` naming the file for an unsafe pickle, a truncated or foreign file, or a file
    that is not a dict.
    """
    import pickle
    import zipfile

    import torch

    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        reason = f"{type(err).__name__}: {str(err).splitlines()[0][:300] if str(err) else 'no detail'}"
        raise CheckpointReadError(
            f"cannot load {path} with torch.load(weights_only=True) ({reason}); it must be a bev360 training "
            "checkpoint (.ckpt) from a source you trust, or a pretrained folder",
            reason,
        ) from err
    if not isinstance(checkpoint, dict):
        kind = type(checkpoint).__name__
        raise CheckpointReadError(
            f"{path} holds a {kind}, not a bev360 training checkpoint", f"holds a {kind}"
        )
    return checkpoint


def stored_run_config(
    checkpoint: Mapping[str, Any],
    path: str | Path,
    what: str = "checkpoint",
    fix: str = "",
    build: Collection[str] | None = None,
) -> dict[str, Any]:
    """The run config a bev360 training checkpoint stores, checked as data before anyone reads it.

    ``what`` names the file in the messages (e.g. "teacher checkpoint"), ``fix`` says what to pass instead,
    ``build`` the top-level keys the caller builds (their values are type-checked; all by default). Raises
    :class:`CheckpointReadError` when the checkpoint stores none (not written by ``bev360.train``), and what
    :func:`bev360.registry.check_stored_config` raises: ``StoredConfigError`` (an interpolation, a value that is
    no config data, a newer bev360 or record schema; ``StoredConfigTypeError`` for values that do not fit, e.g.
    from an older release) and ``UnregisteredTargetError`` (a ``_target_`` outside the registry).
    """
    from bev360.lit_module import CONFIG_KEY
    from bev360.registry import check_stored_config

    stored = checkpoint.get(CONFIG_KEY)
    if stored is None:
        raise CheckpointReadError(
            f"{what} {path} carries no run config (`{CONFIG_KEY}`), so its architecture is unknown; "
            f"{fix or 'use a checkpoint written by bev360.train'}",
            "no run config",
        )
    return check_stored_config(stored, file=f"{what} {path}", key=CONFIG_KEY, written=checkpoint, build=build)


def checkpoint_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot resume a run (it does not load, lacks ``state_dict`` / ``global_step``, or its stored
    config is refused); None if it can.

    The file is read as data (:func:`read_checkpoint`) and its stored config checked as data
    (:func:`bev360.registry.check_stored_config`; a resume builds nothing from it, so values are not type-checked),
    so nothing in it runs.
    """
    from bev360.lit_module import CONFIG_KEY
    from bev360.registry import check_stored_config

    try:
        checkpoint = read_checkpoint(path)
    except CheckpointReadError as err:
        if err.reason.startswith("holds a "):
            return f"{err.reason}, not a Lightning checkpoint"
        return f"does not load ({err.reason})"
    missing = [key for key in ("state_dict", "global_step") if key not in checkpoint]
    if missing:
        return f"is no Lightning training checkpoint (no {' or '.join(missing)})"
    if not isinstance(checkpoint["state_dict"], Mapping) or not isinstance(checkpoint["global_step"], int):
        return "has a malformed state_dict or global_step"
    if checkpoint.get(CONFIG_KEY) is not None:
        try:
            check_stored_config(
                checkpoint[CONFIG_KEY], file=str(path), key=CONFIG_KEY, written=checkpoint, build=()
            )
        except UserError as err:  # StoredConfigError, UnregisteredTargetError: the message names the key
            return f"is refused as data: {err}"
    return None


def resolve_ckpt_path(cfg: DictConfig) -> str | None:
    """``cfg.ckpt_path`` as a file path: null stays null, ``last`` finds the newest earlier run's last.ckpt that loads."""
    path = cfg.get("ckpt_path")
    if path is None:
        return None
    if str(path) == "last":
        return str(find_last_checkpoint(cfg.paths.log_dir, cfg.task_name, exclude=cfg.paths.output_dir))
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"ckpt_path={path}: no such checkpoint file; pass an existing .ckpt or `last`"
        )
    return str(path)


def git_revision(root: str | Path) -> str | None:
    """``git describe``-style revision of the repository at ``root`` (``<sha>`` + ``-dirty``), or None."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}-dirty" if dirty else sha


def plain(value: Any) -> Any:
    """A config node as plain Python containers; any other value as it is."""
    return OmegaConf.to_container(value) if OmegaConf.is_config(value) else value


def float_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Logged metrics (tensors or numbers) as floats, dropping absent and non-finite ones."""
    return {k: v for k, v in ((k, to_float(v)) for k, v in metrics.items()) if v is not None}


def model_fields(model: Any, choices: Mapping[str, str], compat: str | None) -> dict[str, Any]:
    """The parts of a BEVLitModule a run summary names: sampler, neck, backbone, loss, γ and compat label.

    Group options chosen on the command line (``choices``) win; otherwise the names come from the modules (the
    class name; None for a part the network does not have, e.g. the LiDAR teacher's neck and sampler).
    ``compat`` is the run config's ``compat.name``: the modules hold only the switches, not the label.
    """
    net = getattr(model, "net", None)
    loss = getattr(model, "loss", None)

    def class_name(part: str) -> str | None:
        module = getattr(net, part, None)
        return None if module is None else type(module).__name__

    return {
        "sampler": choices.get("sampler") or class_name("sampler"),
        "neck": class_name("neck"),
        "backbone": choices.get("backbone") or getattr(getattr(net, "backbone", None), "name", None),
        "loss": getattr(loss, "seg", None),
        "gamma": getattr(loss, "gamma", None),
        "compat": compat,
    }


def to_float(value: Any) -> float | None:
    """A logged metric (tensor or number) as a float; None when absent or not finite."""
    if value is None:
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


@rank_zero_only
def write_metrics(path: str | Path, record: RunRecord | Mapping[str, Any]) -> Path:
    """Write the run record (rank 0 only) through ``bev360.record.write_record``: atomic, versioned, checked.

    A plain mapping is read as a record first, so it must hold valid fields (unknown keys are kept as they are).
    """
    if not isinstance(record, RunRecord):
        record = RunRecord.from_dict(record, source=path)
    return write_record(path, record)


@rank_zero_only
def print_summary(metrics: RunRecord | Mapping[str, Any], title: str = "bev360 run") -> None:
    """Print the final table: IoU at each range, parameters, efficiency score, wall time and output paths."""
    from rich.console import Console
    from rich.table import Table

    if isinstance(metrics, RunRecord):
        metrics = metrics.to_dict()

    def fmt(value: Any, spec: str) -> str:
        return "–" if value is None else format(value, spec)

    table = Table(title=title)
    for name in ("IoU_100", "IoU_50", "IoU_20", "params (M)", "eff. score", "wall time (s)"):
        table.add_column(name, justify="right")
    table.add_row(
        fmt(metrics.get("iou_100"), ".4f"),
        fmt(metrics.get("iou_50"), ".4f"),
        fmt(metrics.get("iou_20"), ".4f"),
        fmt(metrics.get("params_m"), ".3f"),
        fmt(metrics.get("eff_score"), ".3f"),
        fmt(metrics.get("wall_time_s"), ".1f"),
    )
    console = Console()
    console.print(table)
    for key, label in (
        ("metrics_json", "metrics.json"),
        ("bev_picture", "BEV picture"),
        ("checkpoint", "checkpoint"),
    ):
        if metrics.get(key):
            console.print(f"{label}: {metrics[key]}", soft_wrap=True)


@rank_zero_only
def log_hyperparameters(cfg: DictConfig, model: L.LightningModule, loggers: list[Any]) -> None:
    """Send the resolved config, the group choices (``choice/<group>``) and parameter counts to every logger."""
    if not loggers:
        return
    params: dict[str, Any] = {
        key: _resolve(cfg, key)
        for key in ("model", "data", "trainer", "callbacks", "compat", "grid", "camera")
        if key in cfg
    }
    for key in ("task_name", "tags", "seed", "ckpt_path"):
        params[key] = plain(cfg.get(key))
    params.update({f"choice/{k}": v for k, v in hydra_choices().items()})
    n_total = count_parameters(model)
    params["model/params/total"] = n_total
    params["model/params/trainable"] = count_parameters(model, trainable_only=True)
    params["model/params_m"] = getattr(model, "params_m", n_total / 1e6)
    net = getattr(model, "net", None)
    if net is not None and hasattr(net, "param_breakdown"):
        params.update({f"model/params/{k}": v for k, v in net.param_breakdown().items()})
    for logger in loggers:
        logger.log_hyperparams(params)
