"""Training entry point: ``python -m bev360.train [overrides]`` (e.g. ``experiment=quickstart``)."""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import hydra
import lightning as L
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor
from omegaconf import DictConfig, OmegaConf, open_dict

from bev360.callbacks import (
    AtomicCheckpoints,
    BEVPictureLogger,
    InterruptCheckpoint,
    RNGStateCheckpoint,
    StopRequested,
    TrainingInterrupted,
)
from bev360.cli import check_train_config, hydra_command
from bev360.config import check_config
from bev360.record import HEADLINE_FIELDS, RunRecord
from bev360.runs import (
    CHOICES_KEY,
    CONFIG_DIR,
    METRICS_FILE,
    RankedLogger,
    float_metrics,
    git_revision,
    hydra_choices,
    instantiate_callbacks,
    instantiate_loggers,
    log_hyperparameters,
    model_fields,
    null_group_overrides,
    plain,
    print_summary,
    resolve_ckpt_path,
    resolved_config,
    seed_run,
    task_wrapper,
    user_errors,
    write_metrics,
)

if TYPE_CHECKING:
    from bev360.lit_module import BEVLitModule

log = RankedLogger(__name__)


@task_wrapper
def train(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fit (``cfg.train``), then test the best checkpoint (``cfg.test``); write metrics.json in the run dir.

    Returns the logged metrics merged with the run summary, and the objects built (cfg, datamodule, model,
    callbacks, loggers, trainer, summary).
    """
    start = time.perf_counter()
    seed = seed_run(cfg.get("seed"))
    with open_dict(cfg):
        cfg.seed = seed  # the seed actually used, also when drawn at random
    log.info(f"data <{cfg.data._target_}>, model <{cfg.model._target_}>, seed {seed}")
    # Before anything is built: every _target_ registered, every value of its declared type.
    check_config(cfg, source="the composed train config")
    datamodule: L.LightningDataModule = instantiate(cfg.data)
    model: BEVLitModule = instantiate(cfg.model)
    # The resolved config plus the chosen group options, so eval can name the run's parts the same way.
    model.run_config = {**resolved_config(cfg), CHOICES_KEY: hydra_choices()}

    loggers = instantiate_loggers(cfg.get("logger"))
    callbacks = instantiate_callbacks(cfg.get("callbacks"))
    if not loggers and any(isinstance(c, LearningRateMonitor) for c in callbacks):
        log.warning("no logger configured: dropping LearningRateMonitor")
        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    # Always on: resuming must continue the data order and sampling exactly, whatever callbacks are chosen.
    callbacks.append(RNGStateCheckpoint())
    # Always on: a killed or full-disk write never replaces a good checkpoint with a torn one.
    callbacks.append(AtomicCheckpoints())
    # Always on: Ctrl-C / SIGTERM saves a resume point at the current step and stops (TrainingInterrupted).
    interrupt = InterruptCheckpoint()
    callbacks.append(interrupt)
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    log_hyperparameters(cfg, model, loggers)

    val_metrics: dict[str, float] = {}
    paths: dict[str, str | None] = {"checkpoint": None, "best_checkpoint": None}
    if cfg.get("train", True):
        try:
            trainer.fit(model, datamodule=datamodule, ckpt_path=resolve_ckpt_path(cfg), weights_only=True)
        except StopRequested as stop:
            # no metrics.json: the run is not done; the overrides are for the resume command it prints
            stop.interrupted.overrides = command_line_overrides()
            raise stop.interrupted from None
        val_metrics = float_metrics(trainer.callback_metrics)
        # Read now: testing a checkpoint restores the callback state stored in it, with older paths.
        callback = trainer.checkpoint_callback
        paths["checkpoint"] = getattr(callback, "last_model_path", "") or None
        paths["best_checkpoint"] = _best_checkpoint(trainer)

    test_metrics: dict[str, float] = {}
    if cfg.get("test", False):
        ckpt = paths["best_checkpoint"] if cfg.get("train", True) else resolve_ckpt_path(cfg)
        if ckpt is None:
            log.warning(
                "no best checkpoint (no ModelCheckpoint, or nothing saved): testing the current weights"
            )
        trainer.test(model, datamodule=datamodule, ckpt_path=ckpt, weights_only=True)
        test_metrics = float_metrics(trainer.callback_metrics)

    record = run_summary(
        cfg,
        model,
        trainer,
        val_metrics,
        test_metrics,
        time.perf_counter() - start,
        checkpoints=paths,
        splits=split_fields(datamodule),
    )
    if interrupt.resumed_from is not None:  # the record names the run it continues
        record.extra["resumed_from"] = interrupt.resumed_from
    assert record.metrics_json is not None  # run_summary always sets it
    write_metrics(record.metrics_json, record)
    publish_wandb_summary(loggers, record)
    if test_metrics or val_metrics:
        print_summary(record, title=f"bev360 {cfg.task_name}")
    summary = record.to_dict()
    metrics = {**val_metrics, **test_metrics, **{k: v for k, v in summary.items() if not isinstance(v, dict)}}
    objects = {
        "cfg": cfg,
        "datamodule": datamodule,
        "model": model,
        "callbacks": callbacks,
        "loggers": loggers,
        "trainer": trainer,
        "summary": summary,
        "record": record,
    }
    return metrics, objects


def _best_checkpoint(trainer: L.Trainer) -> str | None:
    callback = trainer.checkpoint_callback
    path = getattr(callback, "best_model_path", "") if callback is not None else ""
    return path or None


#: Run-record fields copied into each W&B run's summary (as ``final/<field>``) so a workspace or a sweep's group
#: table sorts and compares runs by IoU per range and efficiency score with no extra set-up.
WANDB_SUMMARY_KEYS = HEADLINE_FIELDS


def publish_wandb_summary(loggers: list, record: RunRecord) -> None:
    """Write the run's headline figures into the summary of every W&B logger (rank 0 only)."""
    from lightning.pytorch.loggers import WandbLogger

    values = {f"final/{k}": v for k, v in record.headline(WANDB_SUMMARY_KEYS).items()}
    for logger in loggers:
        # rank_zero_only.rank is set on the function at import time by lightning_utilities, not declared.
        rank = L.fabric.utilities.rank_zero.rank_zero_only.rank  # type: ignore[attr-defined]
        if isinstance(logger, WandbLogger) and rank == 0:
            logger.experiment.summary.update(values)


def split_fields(datamodule: Any) -> dict[str, Any]:
    """The run record's data fields from a data module that has them (ours), else none: ``split_frames``,
    ``val_source``, ``data_root`` (resolved) and ``data_fingerprint`` (split file digest and frame count)."""
    if not hasattr(datamodule, "split_frames"):
        return {}
    fields = {"split_frames": datamodule.split_frames(), "val_source": datamodule.val_source}
    if hasattr(datamodule, "data_fingerprint"):
        fields["data_root"] = str(Path(datamodule.root).expanduser().resolve())
        fields["data_fingerprint"] = datamodule.data_fingerprint()
    return fields


def run_summary(
    cfg: DictConfig,
    model: L.LightningModule,
    trainer: L.Trainer,
    val: dict[str, float],
    test: dict[str, float],
    wall_time_s: float,
    checkpoints: Mapping[str, str | None] | None = None,
    splits: Mapping[str, Any] | None = None,
) -> RunRecord:
    """The run record (metrics.json) of one run: headline IoUs (test if run, else last validation), provenance.

    ``checkpoints`` holds the ``checkpoint`` (last) and ``best_checkpoint`` paths of the fit, if any; ``splits``
    the ``split_frames`` and ``val_source`` fields (``split_fields``).
    """
    stage = "test" if test else "val"
    source = test if test else val
    headline = {name: source.get(f"{stage}/{name}") for name in ("iou_100", "iou_50", "iou_20")}
    params_m = getattr(model, "params_m", None)
    choices = hydra_choices()
    # Trainer.callbacks is assigned by Lightning's callback connector in Trainer.__init__, not declared.
    callbacks = trainer.callbacks  # type: ignore[attr-defined]
    pictures = [c for c in callbacks if isinstance(c, BEVPictureLogger)]
    picture = pictures[0].last_path if pictures else None
    paths = dict(checkpoints or {})
    last, best = paths.get("checkpoint"), paths.get("best_checkpoint")
    output_dir = str(cfg.paths.output_dir)
    return RunRecord(
        task_name=cfg.get("task_name"),
        kind="train",
        experiment=choices.get("experiment"),
        stage=stage,
        iou_100=headline["iou_100"],
        iou_50=headline["iou_50"],
        iou_20=headline["iou_20"],
        params_m=params_m,
        eff_score=source.get(f"{stage}/eff_score"),
        val={k.removeprefix("val/"): v for k, v in val.items() if k.startswith("val/")},
        test={k.removeprefix("test/"): v for k, v in test.items() if k.startswith("test/")},
        **dict(splits or {}),
        **model_fields(model, choices, OmegaConf.select(cfg, "compat.name")),
        seed=cfg.get("seed"),
        steps=int(trainer.global_step),
        epochs=int(trainer.current_epoch),
        precision=str(trainer.precision),
        # the size the network saw: data.image_size, or the camera's frame size when that is null (native frames)
        image_size=plain(cfg.data.get("image_size")) or plain(OmegaConf.select(cfg, "camera.image_size")),
        batch_size=cfg.data.get("batch_size"),
        wall_time_s=round(wall_time_s, 2),
        git_rev=git_revision(Path(__file__).resolve().parent),
        output_dir=output_dir,
        run_dir=output_dir,
        ckpt_path=best or last,
        checkpoint=last,
        best_checkpoint=best,
        metrics_json=str(Path(output_dir) / METRICS_FILE),
        bev_picture=str(picture) if picture is not None else None,
        # fields a model adds beyond the schema, e.g. a distilled student's `teacher` (bev360.distill)
        extra=dict(getattr(model, "record_extra", None) or {}),
    )


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry point; returns ``cfg.optimized_metric`` for sweepers. Bad input is one line and exit 2 (a
    multirun job raises it instead, for its sweeper to record)."""
    with user_errors():
        metrics, _ = train(cfg)
    name = cfg.get("optimized_metric")
    if not name:
        return None
    if name not in metrics:
        raise KeyError(f"optimized_metric={name!r} was not logged; logged keys: {sorted(metrics)}")
    return float(metrics[name])


def command_line_overrides() -> list[str] | None:
    """The overrides this run was started with (Hydra's task overrides), or None outside a Hydra run."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return [str(o) for o in HydraConfig.get().overrides.task]


def _quoted_override(key: str, value: str | Path) -> str:
    """``key='value'``: a path as one Hydra value, whatever it holds (commas, spaces, ``=``)."""
    # Hydra keeps a backslash as it is, except before a quote or the closing quote, where it escapes
    text = re.sub(r"(\\*)('|$)", lambda m: m.group(1) * 2 + ("\\'" if m.group(2) else ""), str(value))
    return f"{key}='{text}'"


def checkpoint_run_dir(ckpt: Path) -> Path | None:
    """The run folder a checkpoint belongs to (``<run>/checkpoints/<file>.ckpt`` with ``<run>/.hydra``), else None."""
    run = ckpt.resolve().parent.parent
    if ckpt.resolve().parent.name != "checkpoints" or not (run / ".hydra").is_dir():
        return None
    return run


def finished_message(ckpt: Path, checkpoint: Mapping[str, Any], cfg: DictConfig) -> str | None:
    """Why resuming ``ckpt`` under ``cfg`` would train nothing (its run is finished), else None.

    Finished: the checkpoint has done the epochs or steps ``cfg.trainer`` asks for, or its run folder holds
    metrics.json and ``cfg`` asks for no more epochs or steps than the run was trained with.
    """
    from bev360.callbacks import training_progress
    from bev360.lit_module import CONFIG_KEY

    epochs, steps = training_progress(checkpoint)
    max_epochs = OmegaConf.select(cfg, "trainer.max_epochs", default=None)
    max_steps = OmegaConf.select(cfg, "trainer.max_steps", default=-1)
    steps_done = max_steps is not None and max_steps >= 0 and steps >= max_steps
    epochs_done = max_epochs is not None and max_epochs >= 0 and epochs >= max_epochs
    run = checkpoint_run_dir(ckpt)
    metrics = run / METRICS_FILE if run is not None else None
    stored = checkpoint.get(CONFIG_KEY)
    trained = stored.get("trainer") if isinstance(stored, Mapping) else None
    budget_raised = isinstance(trained, Mapping) and (
        (max_epochs, max_steps) != (trained.get("max_epochs"), trained.get("max_steps", -1))
    )
    recorded = metrics is not None and metrics.is_file() and not budget_raised
    if not (steps_done or epochs_done or recorded):
        return None
    where = run if run is not None else ckpt
    of = f"epoch {epochs}" + (f" of {max_epochs}" if max_epochs is not None and max_epochs >= 0 else "")
    if steps_done and not epochs_done:
        of = f"step {steps} of {max_steps}"
    shown = f"metrics: {metrics}" if metrics is not None and metrics.is_file() else f"checkpoint: {ckpt}"
    raise_key = "trainer.max_steps" if steps_done and not epochs_done else "trainer.max_epochs"
    return (
        f"{where} already finished ({of}, {shown}); nothing to resume — start a new run without ckpt_path, "
        f"or raise {raise_key}"
    )


def resume_in_place(args: list[str]) -> list[str]:
    """A plain command line with ``ckpt_path`` continues the run folder of its checkpoint; a finished one stops.

    ``ckpt_path=last`` (or a path) whose checkpoint lies in a run folder becomes that file, with
    ``hydra.run.dir=<that folder>``, so the resumed run writes its checkpoints, logs and one metrics.json where it
    left off (Lightning sees the same checkpoint folder). A checkpoint whose run is finished
    (:func:`finished_message`) prints one line and exits 0, writing nothing. Command lines with Hydra flags, a
    run dir of their own, or that do not compose are left as they are (the front door reports what is wrong).
    """
    from hydra.core.global_hydra import GlobalHydra

    from bev360.config import compose_config
    from bev360.runs import CheckpointReadError, checkpoint_problem, find_last_checkpoint, read_checkpoint

    given = [a for a in args if _override_key(a) == "ckpt_path"]
    own_dir = any(_override_key(a) in ("hydra.run.dir", "paths.output_dir") for a in args)
    if not given or any(a.startswith("-") for a in args):
        return args
    value = given[-1].partition("=")[2].strip("'\"")
    if value in ("", "null", "None", "~"):
        return args
    try:
        cfg = compose_config("train", args)
        log_dir, task_name = str(cfg.paths.log_dir), str(cfg.task_name)
    except Exception:  # noqa: BLE001  the front door composes again and says what is wrong
        return args
    finally:
        GlobalHydra.instance().clear()
    ckpt = find_last_checkpoint(log_dir, task_name) if value == "last" else Path(value)
    if not ckpt.is_file():
        return args  # resolve_ckpt_path names the missing file
    problem = checkpoint_problem(ckpt)
    if problem is not None:  # before Hydra makes a run folder or anything is built
        raise CheckpointReadError(f"ckpt_path={ckpt} cannot resume a run: it {problem}", problem)
    message = finished_message(ckpt, read_checkpoint(ckpt), cfg)
    if message is not None:
        print(message, flush=True)
        raise SystemExit(0)
    run = checkpoint_run_dir(ckpt)
    if run is None or own_dir:
        return args
    rest = [a for a in args if _override_key(a) != "ckpt_path"]
    return [*rest, _quoted_override("ckpt_path", ckpt.resolve()), _quoted_override("hydra.run.dir", run)]


def _override_key(override: str) -> str:
    return override.partition("=")[0].lstrip("+~")


def cli(argv: list[str] | None = None) -> None:
    """``python -m bev360.train [overrides]``: resume in place (:func:`resume_in_place`), run behind the front door;
    a run stopped by SIGINT / SIGTERM prints its resume command and exits 130 / 143."""
    args = null_group_overrides(list(sys.argv[1:] if argv is None else argv))
    try:
        with user_errors():
            args = resume_in_place(args)
        hydra_command(main, "train", checks=(check_train_config,), argv=args)
    except TrainingInterrupted as stop:
        print(stop.hint, file=sys.stderr, flush=True)
        raise SystemExit(stop.exit_status) from None


if __name__ == "__main__":
    cli()
