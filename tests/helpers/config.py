"""The real Hydra config composed with small, fast overrides: the tiny dataset's sizes and the compose wrapper."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from omegaconf import DictConfig

from bev360 import config

#: Frame size of the tiny dataset (H, 2H, divisible by 16).
TINY_IMAGE = (64, 128)
#: 8 frames: 6 train, 2 held out (an even count, so 2-process DDP splits it without padding).
TINY_FRAMES = 8
#: A 40 × 40 grid at 2.5 m covers the same 100 m as the reference grid at 1/25 of the BEV cost.
TINY_GRID = ["grid.rows=40", "grid.cols=40", "grid.resolution=2.5"]
#: Pillar budgets that fit a 40 × 40 grid (the defaults need 2,500 cells).
TINY_COARSE_FINE = ["model.sampler.n_coarse=400", "model.sampler.n_anchor=20", "model.sampler.n_fine=400"]

ComposeFn = Callable[..., DictConfig]


def fast_overrides(dataset: Path, output_dir: Path, log_dir: Path) -> list[str]:
    """Overrides that point a config at the tiny dataset and a temporary run dir and keep it cheap."""
    return [
        f"data.root={dataset}",
        "data.synthetic=null",
        f"data.image_size=[{TINY_IMAGE[0]},{TINY_IMAGE[1]}]",
        "data.batch_size=2",
        "data.num_workers=0",
        "data.pin_memory=false",
        "data.persistent_workers=false",
        # 6 training frames are too few to carve a validation block with guard gaps from: validate on the held-out
        # block, as the reference (tests/data/test_val_split.py covers data.val_source=train_holdout)
        "data.val_source=test_block",
        *TINY_GRID,
        f"paths.output_dir={output_dir}",
        f"paths.log_dir={log_dir}",
        "trainer.enable_model_summary=false",
    ]


def compose_config(
    config_name: str,
    overrides: Sequence[str],
    dataset: Path | None = None,
    output_dir: Path | None = None,
    log_dir: Path | None = None,
) -> DictConfig:
    """``bev360.config.compose_config`` with the fast overrides first when a dataset is given."""
    base = fast_overrides(dataset, output_dir, log_dir) if dataset is not None else []
    return config.compose_config(config_name, [*base, *overrides])


#: One short training run shared by the eval and DDP tests: 1 epoch of 3 batches, dense sampler.
TRAINED_RUN_OVERRIDES = [
    "logger=csv",
    "trainer.max_epochs=1",
    "trainer.num_sanity_val_steps=0",
    "trainer.log_every_n_steps=1",
    "model.viz_every_n_val_steps=1",
]


#: Steps of ``CONFIDENT_RUN_OVERRIDES``: epochs of the tiny set's 6 training frames, 3 batches of 2 each.
CONFIDENT_EPOCHS = 20
#: A run whose model finds the tiny set's vehicles with confidence (probabilities near 0 and 1), for tests that
#: compare thresholded maps: BCE with positives weighted ×10 and a constant lr of 3e-3 (the recipe of
#: tests/test_overfit.py, which learns in tens of steps where the focal loss first predicts no cell at all), on a
#: slimmer neck and BEV decoder than the default, no validation, no test.
CONFIDENT_RUN_OVERRIDES = [
    "logger=csv",
    f"trainer.max_epochs={CONFIDENT_EPOCHS}",
    "trainer.num_sanity_val_steps=0",
    f"trainer.check_val_every_n_epoch={CONFIDENT_EPOCHS + 1}",
    "test=false",
    "model.viz_every_n_val_steps=0",
    "model.optimizer.lr=3e-3",
    "model.scheduler=null",
    "loss=bce",
    "+model.loss.pos_weight=10",
    "neck=upsample_concat",
    "model.neck.mid_channels=128",
    "model.neck.out_channels=32",
    "+model.sampler.bev_channels=64",
    "+model.sampler.head_channels=32",
]
