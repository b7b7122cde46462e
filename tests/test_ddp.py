"""Two CPU processes (gloo) give the single-process range IoU on the same checkpoint and data."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra.core.global_hydra import GlobalHydra

from bev360.eval import evaluate
from conftest import TINY_FRAMES, compose_config

# Two processes: ddp_spawn pickles the module into each; the trainer/ddp.yaml node with CPU hardware keys.
DDP_CPU = [
    "trainer=ddp",
    "trainer.accelerator=cpu",
    "trainer.devices=2",
    "trainer.strategy=ddp_spawn",
    "trainer.precision=32-true",
    "trainer.sync_batchnorm=false",
    "trainer.enable_progress_bar=false",
]


@pytest.mark.slow
def test_two_process_metric_equals_single_process(trained_run, tmp_path: Path) -> None:
    ckpt = trained_run["summary"]["checkpoint"]
    # The held-out block (2 of 8 frames) splits evenly: DistributedSampler adds no repeated frames.
    assert TINY_FRAMES == 8
    try:
        single, _ = evaluate(
            compose_config(
                "eval", [f"ckpt_path={ckpt}", f"paths.output_dir={tmp_path / 'one'}", "data.batch_size=1"]
            )
        )
        double, objects = evaluate(
            compose_config(
                "eval",
                [f"ckpt_path={ckpt}", f"paths.output_dir={tmp_path / 'two'}", "data.batch_size=1", *DDP_CPU],
            )
        )
    finally:
        GlobalHydra.instance().clear()
    assert objects["trainer"].world_size == 2
    for r in (100, 50, 20):
        assert double[f"test/iou_{r}"] == pytest.approx(single[f"test/iou_{r}"], abs=1e-7)
        assert single[f"test/iou_{r}"] == pytest.approx(trained_run["summary"]["val"][f"iou_{r}"], abs=1e-7)
