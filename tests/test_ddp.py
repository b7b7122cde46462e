"""Two CPU processes (gloo) against one: synced metrics, unpadded held-out frames, per-rank random streams."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import lightning as L
import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch.utils.data import DistributedSampler, SequentialSampler

from bev360 import registry
from bev360.data import Dur360BEVDataModule
from bev360.data.dataset import collate_bev
from bev360.eval import evaluate
from bev360.lit_module import CONFIG_KEY
from bev360.metrics import RangeIoU
from bev360.train import train
from helpers.config import TINY_GRID, TINY_IMAGE, compose_config, fast_overrides

# Two processes: ddp_spawn pickles the module into each; the trainer/ddp.yaml node with CPU hardware keys, as its
# comment writes the recipe (sync_batchnorm stays as configured: its plugin leaves CPU batch norms per process).
DDP_CPU = [
    "trainer=ddp",
    "trainer.accelerator=cpu",
    "trainer.devices=2",
    "trainer.strategy=ddp_spawn",
    "trainer.precision=32-true",
]
RATES = [f"{k}_{r}" for k in ("precision", "recall") for r in (100, 50, 20)]
METRICS = [*(f"iou_{r}" for r in (100, 50, 20)), *RATES]
#: 9 frames with a held-out block of 3: an odd count, which DistributedSampler would pad to 4.
UNEVEN_FRAMES, UNEVEN_VAL = 9, 3


@pytest.fixture(scope="module")
def uneven_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic root whose held-out block (3 frames) does not split evenly over 2 processes."""
    from bev360.data import synthetic

    root = tmp_path_factory.mktemp("uneven") / "root"
    synthetic.generate(
        root, frames=UNEVEN_FRAMES, seed=3, val_fraction=UNEVEN_VAL / UNEVEN_FRAMES, image_size=TINY_IMAGE
    )
    return root


def test_eval_loaders_give_each_held_out_frame_to_one_rank(uneven_dataset: Path) -> None:
    # test_block: val is the held-out block too, so both evaluation loaders split the same uneven 3 frames
    datamodule = Dur360BEVDataModule(
        root=uneven_dataset, batch_size=1, image_size=TINY_IMAGE, val_source="test_block"
    )
    datamodule.setup("fit")
    datamodule.setup("test")
    assert len(datamodule.val_set) == UNEVEN_VAL
    assert isinstance(datamodule.val_dataloader().sampler, SequentialSampler)  # no trainer: one process
    seen = []
    for rank in range(2):
        datamodule.trainer = SimpleNamespace(world_size=2, global_rank=rank)
        for loader in (datamodule.val_dataloader(), datamodule.test_dataloader()):
            # a DistributedSampler already, so Lightning (use_distributed_sampler) keeps it instead of padding
            assert isinstance(loader.sampler, DistributedSampler)
            assert list(loader.sampler) == list(range(rank, UNEVEN_VAL, 2))
        seen += list(datamodule.test_dataloader().sampler)
        # training keeps Lightning's (padded, shuffled) sampler injection
        assert not isinstance(datamodule.train_dataloader().sampler, DistributedSampler)
    assert sorted(seen) == list(range(UNEVEN_VAL))
    # what Lightning would have injected: 4 frames for 3, one of them twice
    padded = [i for r in range(2) for i in DistributedSampler(datamodule.val_set, 2, r, shuffle=False)]
    assert len(padded) == 4 and len(set(padded)) == 3


def _model_and_frames(checkpoint: dict[str, Any]) -> tuple[L.LightningModule, dict[str, Any]]:
    cfg = OmegaConf.create(checkpoint[CONFIG_KEY])
    model = instantiate(cfg.model)
    model.load_state_dict(checkpoint["state_dict"])
    datamodule = instantiate(cfg.data)
    datamodule.setup("test")
    frames = collate_bev([datamodule.test_set[i] for i in range(len(datamodule.test_set))])
    return model.eval(), frames


def _rates(logits: torch.Tensor, target: torch.Tensor, grid: Any) -> dict[str, float]:
    metric = RangeIoU(grid=grid)
    metric.update(logits, target)
    return {k: float(v) for k, v in metric.compute().items()}


@pytest.mark.slow
def test_two_process_metrics_equal_single_process(trained_run, tmp_path: Path) -> None:
    ckpt = trained_run["summary"]["checkpoint"]
    model, frames = _model_and_frames(torch.load(ckpt, map_location="cpu", weights_only=True))
    with torch.no_grad():
        logits = model(frames["image"])["seg"]
    # not 0 == 0: the trained model predicts vehicle cells on the held-out frames, a part of the grid (at the
    # metric's own threshold, logit > 0)
    labelled = float((frames["bev_seg"] > 0.5).float().mean())
    assert 0 < labelled < 0.5
    assert 0.01 < float((logits > 0).float().mean()) < 0.9
    both = _rates(logits, frames["bev_seg"], model.grid)
    first = _rates(logits[:1], frames["bev_seg"][:1], model.grid)
    # each rank sees one of the two frames: a rank-local precision or recall would differ from the total
    assert any(abs(first[k] - both[k]) > 1e-3 for k in RATES)

    try:
        common = [f"ckpt_path={ckpt}", "data.batch_size=1", "trainer.enable_progress_bar=false"]
        single, _ = evaluate(compose_config("eval", [*common, f"paths.output_dir={tmp_path / 'one'}"]))
        double, objects = evaluate(
            compose_config("eval", [*common, f"paths.output_dir={tmp_path / 'two'}", *DDP_CPU])
        )
    finally:
        GlobalHydra.instance().clear()
    assert objects["trainer"].world_size == 2
    for name in ("iou_100", "precision_100", "recall_100"):
        assert 0 < single[f"test/{name}"] < 1, name  # predicted and hit cells: not 0 == 0
    for name in METRICS:
        assert single[f"test/{name}"] == pytest.approx(both[name], abs=1e-6)
        assert double[f"test/{name}"] == pytest.approx(single[f"test/{name}"], abs=1e-6), name
    assert double["test/loss"] == pytest.approx(single["test/loss"], rel=1e-5)


class FrameProbe(L.Callback):
    """Writes, per rank: the stems each evaluation stage saw, a weight checksum and RNG digests at fit."""

    def __init__(self, out_dir: str) -> None:
        self.out_dir = out_dir
        self.seen: dict[str, list[str]] = {"validate": [], "test": []}
        self.record: dict[str, Any] = {}

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit":  # the weights each process starts from, before DDP broadcasts rank 0's
            self.record["weights"] = float(sum(p.double().sum() for p in pl_module.net.parameters()))

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # after the module's setup (where ranks > 0 are offset), before any draw
        self.record["torch_rng"] = torch.get_rng_state().tolist()
        self.record["draw"] = torch.rand(4).tolist()
        torch.set_rng_state(torch.tensor(self.record["torch_rng"], dtype=torch.uint8))  # leave no trace

    def on_validation_batch_start(self, trainer: L.Trainer, pl_module: Any, batch: Any, *args: Any) -> None:
        if not trainer.sanity_checking:
            self.seen["validate"] += list(batch["stem"])

    def on_test_batch_start(self, trainer: L.Trainer, pl_module: Any, batch: Any, *args: Any) -> None:
        self.seen["test"] += list(batch["stem"])

    def _write(self, trainer: L.Trainer, stage: str) -> None:
        out = Path(self.out_dir) / f"{stage}_rank{trainer.global_rank}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({**self.record, "seen": self.seen}))

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._write(trainer, "fit")

    def on_test_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._write(trainer, "test")


# A target registered at run time is registered in the process that called register(): ddp_spawn's workers are new
# processes, which import this module to unpickle the probe, and the post-fit test restores a checkpoint whose stored
# config names it. Registering at import registers it in every process; the test unregisters it when done.
registry.register(FrameProbe)


@pytest.mark.slow
def test_two_process_fit_and_post_fit_test(uneven_dataset: Path, tmp_path: Path) -> None:
    probe = tmp_path / "probe"
    overrides = [
        *fast_overrides(uneven_dataset, tmp_path / "run", tmp_path / "logs"),
        *TINY_GRID,
        *DDP_CPU,
        "data.batch_size=1",
        # no CSV logger: under ddp_spawn the test stage's fresh rank-0 logger rewrites the fit's metrics.csv
        # with its own header only and fails (a Lightning CSVLogger limitation, not ours)
        "logger=none",
        "~callbacks.rich_progress_bar",
        "trainer.enable_progress_bar=false",
        "trainer.max_epochs=1",
        "trainer.num_sanity_val_steps=0",
        "model.viz_every_n_val_steps=0",
        "test=true",
        f"+callbacks.probe._target_={registry.register(FrameProbe)}",  # a config names only registered classes
        f"+callbacks.probe.out_dir={probe}",
    ]
    try:
        metrics, objects = train(compose_config("train", overrides))
    finally:
        GlobalHydra.instance().clear()
    assert objects["trainer"].world_size == 2
    fit = [json.loads((probe / f"fit_rank{r}.json").read_text()) for r in range(2)]
    test = [json.loads((probe / f"test_rank{r}.json").read_text()) for r in range(2)]

    # data.val_source=test_block, as the run's fast overrides: validation and test both see the held-out block
    datamodule = Dur360BEVDataModule(root=uneven_dataset, val_source="test_block")
    datamodule.setup("test")
    stems = sorted(datamodule.test_set.stems[i] for i in datamodule.test_set.indices)
    assert len(stems) == UNEVEN_VAL
    for stage, records in (("validate", fit), ("test", test)):
        seen = [s for rec in records for s in rec["seen"][stage]]
        assert sorted(seen) == stems, f"{stage}: every held-out frame once, none repeated"

    # initial weights identical on both ranks, random streams (flips, pillars) not
    assert fit[0]["weights"] == fit[1]["weights"]
    assert fit[0]["torch_rng"] != fit[1]["torch_rng"] and fit[0]["draw"] != fit[1]["draw"]

    # the checkpoint holds each rank's RNG states
    # (under ddp_spawn the parent's ModelCheckpoint only learns best_model_path back, so read last.ckpt by path)
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    ranks = ckpt["callbacks"]["RNGStateCheckpoint"]["ranks"]
    assert len(ranks) == 2 and not torch.equal(ranks[0]["torch"], ranks[1]["torch"])

    # the post-fit test over 2 processes equals one process on the same checkpoint and frames
    try:
        single, _ = evaluate(
            compose_config(
                "eval",
                [
                    f"ckpt_path={objects['summary']['best_checkpoint']}",
                    f"paths.output_dir={tmp_path / 'eval'}",
                    "data.batch_size=1",
                    "trainer.enable_progress_bar=false",
                ],
            )
        )
    finally:
        GlobalHydra.instance().clear()
        registry.unregister(FrameProbe)  # the checkpoint's stored config names it too
    # the mean loss over 3 frames: with a frame repeated (4 of 3) it would differ
    assert metrics["test/loss"] == pytest.approx(single["test/loss"], rel=1e-5)
    # not 0 == 0: the model trained over 2 processes predicts vehicle cells, some of them right
    for name in ("iou_100", "precision_100", "recall_100"):
        assert 0 < single[f"test/{name}"] < 1, name
    for name in METRICS:
        assert metrics[f"test/{name}"] == pytest.approx(single[f"test/{name}"], abs=1e-6), name


@pytest.mark.slow
def test_the_ddp_recipe_in_the_trainer_config_runs_as_written(tmp_path, tiny_dataset):
    """The command in conf/trainer/ddp.yaml's comment fits and tests on two CPU processes (coarse/fine sampler,
    sync_batchnorm as configured), writing one run record."""
    import re
    import subprocess
    import sys

    from bev360.config import CONFIG_DIR
    from bev360.record import read_record

    comment = (CONFIG_DIR / "trainer" / "ddp.yaml").read_text()
    recipe = re.search(r"`python -m (bev360\.train [^`]+)`", comment).group(1).split()
    assert recipe[:2] == ["bev360.train", "debug=smoke"] and "trainer=ddp" in recipe
    data = [f"data.root={tiny_dataset}", "data.synthetic=null", *TINY_GRID, "sampler=coarse_fine"]
    # the tiny set's 6 training frames leave no val block for two processes: validate on the held-out block
    data += ["data.val_source=test_block"]
    data += ["model.sampler.n_coarse=400", "model.sampler.n_anchor=20", "model.sampler.n_fine=400"]
    cmd = [
        sys.executable,
        "-m",
        *recipe,
        *data,
        f"paths.log_dir={tmp_path}",
        "hydra.run.dir=" + str(tmp_path / "run"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = read_record(tmp_path / "run" / "metrics.json", legacy=False)
    assert record.stage == "test" and record.sampler == "coarse_fine" and record.steps > 0
