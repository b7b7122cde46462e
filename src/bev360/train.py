"""Training entry point: ``python -m bev360.train [overrides]`` (e.g. ``experiment=quickstart``)."""

from __future__ import annotations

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

from bev360.callbacks import AtomicCheckpoints, BEVPictureLogger, RNGStateCheckpoint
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
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    log_hyperparameters(cfg, model, loggers)

    val_metrics: dict[str, float] = {}
    paths: dict[str, str | None] = {"checkpoint": None, "best_checkpoint": None}
    if cfg.get("train", True):
        trainer.fit(model, datamodule=datamodule, ckpt_path=resolve_ckpt_path(cfg), weights_only=True)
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
    """The run record's ``split_frames`` and ``val_source`` from a data module that has them (ours), else none."""
    if not hasattr(datamodule, "split_frames"):
        return {}
    return {"split_frames": datamodule.split_frames(), "val_source": datamodule.val_source}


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
        image_size=plain(cfg.data.get("image_size")),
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
    """Hydra entry point; returns ``cfg.optimized_metric`` for sweepers."""
    metrics, _ = train(cfg)
    name = cfg.get("optimized_metric")
    if not name:
        return None
    if name not in metrics:
        raise KeyError(f"optimized_metric={name!r} was not logged; logged keys: {sorted(metrics)}")
    return float(metrics[name])


if __name__ == "__main__":
    sys.argv = null_group_overrides(sys.argv)
    main()
