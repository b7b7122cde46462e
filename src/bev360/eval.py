"""Evaluation entry point: ``python -m bev360.eval ckpt_path=PATH`` (one device, writes metrics.json)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from bev360.cli import check_device, hydra_command
from bev360.config import check_config
from bev360.errors import ConfigKeyError
from bev360.lit_module import CONFIG_KEY, BEVLitModule
from bev360.record import RunRecord
from bev360.registry import check_stored_config
from bev360.runs import (
    CHOICES_KEY,
    CONFIG_DIR,
    METRICS_FILE,
    RankedLogger,
    float_metrics,
    git_revision,
    instantiate_callbacks,
    instantiate_loggers,
    model_fields,
    plain,
    print_summary,
    read_checkpoint,
    resolve_ckpt_path,
    seed_run,
    task_wrapper,
    user_errors,
    write_metrics,
)
from bev360.train import split_fields

log = RankedLogger(__name__)


def run_config_for(
    cfg: DictConfig, checkpoint: dict[str, Any], ckpt_path: str | Path | None = None
) -> DictConfig:
    """The config to rebuild from: model, grid, camera and data from the checkpoint, the rest from ``cfg``.

    A ``data=...`` group override evaluates on that data instead; ``data.<key>=...`` overrides are applied on top
    of the checkpoint's data node. Checkpoints without a stored config use ``cfg`` as composed. The stored config
    is data: before anything is read from it, it is refused unless it is plain resolved data, written by a bev360
    no newer than this one, naming registered ``_target_``\\s only, with values that fit
    (:func:`bev360.registry.check_stored_config`).
    """
    path = ckpt_path if ckpt_path is not None else cfg.ckpt_path
    stored = checkpoint.get(CONFIG_KEY)
    if stored is None:
        log.warning(f"{path} carries no run config: building the model from the eval config")
        return cfg
    overrides = _task_overrides()
    data_group = any(o.lstrip("+~").split("=")[0] == "data" for o in overrides)
    keys = ("model", "grid", "camera") + (() if data_group else ("data",))
    check_stored_config(stored, file=f"checkpoint {path}", key=CONFIG_KEY, written=checkpoint, build=keys)
    # No interpolation is left (refused above), so this creates plain values: nothing resolves later.
    stored_cfg = OmegaConf.create(stored)
    merged = cfg.copy()
    for key in keys:
        if key not in stored_cfg:
            raise ConfigKeyError(
                f"checkpoint {path} config lacks `{key}`; it was not written by bev360.train"
            )
        OmegaConf.update(merged, key, stored_cfg[key], merge=False, force_add=True)
    if not data_group:
        for o in overrides:
            key = o.lstrip("+~").split("=")[0]
            if key.startswith("data."):
                OmegaConf.update(merged, key, OmegaConf.select(cfg, key), merge=False, force_add=True)
    return merged


def _task_overrides() -> list[str]:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return []
    return list(HydraConfig.get().overrides.task)


@task_wrapper
def evaluate(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Test the checkpoint ``cfg.ckpt_path`` on its held-out data; write metrics.json in the run dir.

    The data module's ``test`` split is evaluated: the held-out block, whatever ``data.val_source`` the run
    validated on (docs/validation.md). The record counts the frames of every split of that data.
    """
    start = time.perf_counter()
    ckpt_path = resolve_ckpt_path(cfg)
    if ckpt_path is None:
        raise ValueError("eval needs ckpt_path=/path/to/file.ckpt")
    checkpoint = read_checkpoint(ckpt_path)
    run_cfg = run_config_for(cfg, checkpoint, ckpt_path)
    # Before anything is built: every _target_ registered (eval.yaml's own parts too), every value of its type.
    check_config(run_cfg, source=f"the eval config rebuilt from checkpoint {ckpt_path}")
    seed = seed_run(cfg.get("seed"))
    datamodule: L.LightningDataModule = instantiate(run_cfg.data)
    model: BEVLitModule = instantiate(run_cfg.model)
    try:
        model.load_state_dict(checkpoint["state_dict"])
    except (RuntimeError, KeyError) as err:
        raise RuntimeError(
            f"checkpoint {ckpt_path} does not fit the model built from its config (model.backbone / "
            f"model.sampler / grid changed?): {str(err)[:600]}"
        ) from err
    model.run_config = checkpoint.get(CONFIG_KEY)
    loggers = instantiate_loggers(cfg.get("logger"))
    callbacks = instantiate_callbacks(cfg.get("callbacks"))
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    trainer.test(model, datamodule=datamodule)
    test = float_metrics(trainer.callback_metrics)

    stored = checkpoint.get(CONFIG_KEY) or {}
    choices = stored.get(CHOICES_KEY) or {}
    # The label of the run that trained the weights: eval.yaml's own `compat` builds nothing when a config is stored.
    compat_name = (stored.get("compat") or {}).get("name") if stored else OmegaConf.select(cfg, "compat.name")
    output_dir = str(cfg.paths.output_dir)
    # The size the network saw: data.image_size, or the camera's frame size when that is null (native frames).
    image_size = plain(run_cfg.data.get("image_size") or OmegaConf.select(run_cfg, "camera.image_size"))
    record = RunRecord(
        task_name=cfg.get("task_name"),
        kind="eval",
        stage="test",
        iou_100=test.get("test/iou_100"),
        iou_50=test.get("test/iou_50"),
        iou_20=test.get("test/iou_20"),
        params_m=getattr(model, "params_m", None),
        eff_score=test.get("test/eff_score"),
        test={k.removeprefix("test/"): v for k, v in test.items() if k.startswith("test/")},
        **split_fields(datamodule),
        experiment=choices.get("experiment"),
        **model_fields(model, choices, compat_name),
        seed=seed,
        train_seed=stored.get("seed"),
        steps=int(checkpoint.get("global_step", 0)),
        epochs=int(checkpoint.get("epoch", 0)),
        precision=str(trainer.precision),
        image_size=image_size,
        batch_size=run_cfg.data.get("batch_size"),
        wall_time_s=round(time.perf_counter() - start, 2),
        git_rev=git_revision(Path(__file__).resolve().parent),
        output_dir=output_dir,
        run_dir=output_dir,
        checkpoint=str(ckpt_path),
        ckpt_path=str(ckpt_path),
        evaluated_ckpt=str(Path(ckpt_path).resolve()),
        bev_picture=None,
        metrics_json=str(Path(output_dir) / METRICS_FILE),
    )
    assert record.metrics_json is not None  # set just above
    write_metrics(record.metrics_json, record)
    print_summary(record, title=f"bev360 eval of {Path(ckpt_path).name}")
    summary = record.to_dict()
    metrics = {**test, **{k: v for k, v in summary.items() if not isinstance(v, dict)}}
    objects = {
        "cfg": run_cfg,
        "datamodule": datamodule,
        "model": model,
        "trainer": trainer,
        "summary": summary,
        "record": record,
    }
    return metrics, objects


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="eval")
def main(cfg: DictConfig) -> None:
    """Hydra entry point: bad input (a crafted or missing checkpoint, a bad data root) is one line and exit 2."""
    with user_errors():
        evaluate(cfg)


if __name__ == "__main__":
    hydra_command(main, "eval", checks=(check_device,))
