"""The non-finite guard: NaN/inf losses and gradients, injected at chosen steps, never reach the weights.

``NaNInjector`` (a callback, so it also travels into spawned DDP processes) poisons the BEVLoss output of chosen
micro-batches through a forward hook: ``loss`` adds NaN to the loss (its gradients stay finite), ``grad`` leaves
the loss finite and makes its gradients NaN, ``both`` multiplies the loss by NaN. Every training run here is the
tiny dataset with its fast overrides.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from lightning.pytorch.plugins.precision import MixedPrecision

from bev360 import registry
from bev360.guards import NonFiniteCheckpointError, NonFiniteTrainingError, non_finite_names
from bev360.train import train
from helpers.config import compose_config, fast_overrides

#: Cheap fits: no test stage, no pictures, no progress bar, one validation batch.
QUICK = [
    "data.batch_size=1",
    "logger=csv",
    "test=false",
    "model.viz_every_n_val_steps=0",
    "~callbacks.bev_picture",
    "~callbacks.rich_progress_bar",
    "trainer.enable_progress_bar=false",
    "trainer.num_sanity_val_steps=0",
    "trainer.log_every_n_steps=1",
    "trainer.limit_val_batches=1",
    "trainer.precision=32-true",
]


class _NaNGradient(torch.autograd.Function):
    """Identity forward, NaN backward: a finite loss whose gradients are not."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        return x.clone()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        return grad * float("nan")


class NaNInjector(L.Callback):
    """Poisons the loss of the chosen training micro-batches (counted over the fit) and records each step.

    Per optimizer step it records whether the module's state (weights and buffers) and the gradients are bit for
    bit those from before the step's first micro-batch; with ``out_dir`` it writes the record per rank at the end
    of the fit (for spawned processes).
    """

    def __init__(
        self,
        batches: list[int],
        kind: str = "both",
        ranks: list[int] | None = None,
        out_dir: str = "",
        record: bool = True,
    ) -> None:
        self.batches, self.kind, self.ranks = set(batches), kind, ranks
        self.out_dir, self.record = out_dir, record
        self.micro_batch = -1
        self.armed = False
        self.start: int | None = None  # global step at the first micro-batch of the step being accumulated
        self.before: dict[str, torch.Tensor] = {}
        self.grads_before: dict[str, torch.Tensor | None] = {}
        self.unchanged: dict[int, bool] = {}
        self.grads_unchanged: dict[int, bool] = {}
        self.grads_none: dict[int, bool] = {}
        self.losses: list[float] = []

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit":
            pl_module.loss.register_forward_hook(self._poison)

    def _poison(self, module: torch.nn.Module, args: Any, output: dict[str, torch.Tensor]) -> Any:
        if not (module.training and self.armed):
            return None
        loss = output["loss"]
        if self.kind == "loss":
            loss = loss + float("nan")  # d(loss + c)/dθ = dloss/dθ: finite gradients
        elif self.kind == "grad":
            loss = _NaNGradient.apply(loss)
        else:
            loss = loss * float("nan")
        return {**output, "loss": loss}

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: Any, batch: Any, batch_idx: int) -> None:
        self.micro_batch += 1
        self.armed = self.micro_batch in self.batches and (
            self.ranks is None or trainer.global_rank in self.ranks
        )
        if self.start is None and self.record:
            self.start = trainer.global_step
            self.before = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}
            self.grads_before = {n: _clone(p.grad) for n, p in pl_module.named_parameters()}

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: Any, outputs: Any, batch: Any, idx: int
    ) -> None:
        self.armed = False
        self.losses.append(float(outputs["loss"]))
        if self.start is None or trainer.global_step == self.start:
            return  # still accumulating: the step comes after a later micro-batch
        after = pl_module.state_dict()
        self.unchanged[self.start] = all(torch.equal(after[k], v) for k, v in self.before.items())
        grads = {n: p.grad for n, p in pl_module.named_parameters()}
        self.grads_unchanged[self.start] = all(_same(grads[n], g) for n, g in self.grads_before.items())
        self.grads_none[self.start] = all(g is None for g in grads.values())
        self.start = None

    def on_fit_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        if self.out_dir:
            weights = float(sum(p.double().sum() for p in pl_module.parameters()))
            out = Path(self.out_dir) / f"rank{trainer.global_rank}.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps({"unchanged": self.unchanged, "weights": weights}))


def _clone(t: torch.Tensor | None) -> torch.Tensor | None:
    return None if t is None else t.detach().clone()


def _same(a: torch.Tensor | None, b: torch.Tensor | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and torch.equal(a, b))


def _fit(
    cfg: Any, tmp_path: Path, callbacks: list[L.Callback], **trainer_kwargs: Any
) -> tuple[L.LightningModule, L.Trainer]:
    """Fit the configured model and data with a plain Trainer (no checkpoints) and a CSV logger in tmp_path/run."""
    model = instantiate(cfg.model)
    trainer = instantiate(
        cfg.trainer,
        **trainer_kwargs,
        callbacks=callbacks,
        logger=L.pytorch.loggers.CSVLogger(tmp_path / "run", name="csv", version=""),
        enable_checkpointing=False,
    )
    trainer.fit(model, datamodule=instantiate(cfg.data))
    return model, trainer


def _skipped_steps(run_dir: Path) -> list[float]:
    """The logged ``train/skipped_steps`` of each step, in step order."""
    with open(run_dir / "csv" / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/skipped_steps")]
    return [float(r["train/skipped_steps"]) for r in sorted(rows, key=lambda r: int(r["step"]))]


def _assert_checkpoints_finite(folder: Path) -> list[Path]:
    """Load every checkpoint in ``folder``; assert that no weight, buffer or optimizer state is NaN/inf."""
    paths = sorted(folder.glob("*.ckpt"))
    for path in paths:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        # (not the whole file: ModelCheckpoint's own state holds an inf by design when it monitors nothing)
        assert ckpt["state_dict"] and non_finite_names(ckpt["state_dict"], "state_dict") == [], path
        assert non_finite_names(ckpt["optimizer_states"], "optimizer_states") == [], path
    return paths


@pytest.mark.parametrize(
    ("kind", "batches", "limit", "extra", "bad", "steps", "kept_grads"),
    [
        # a NaN loss whose gradients are finite (only the loss check sees it): isolated steps 1 and 3 of 5
        ("loss", [1, 3], ["trainer.limit_train_batches=5"], [], {1, 3}, 5, False),
        # NaN gradients of a finite loss in the first of two accumulated micro-batches (steps: {0,1} {2,3} {4,5}),
        # with the reference's never-zeroed gradients, which the skipped step must put back
        ("grad", [2], [], ["trainer.accumulate_grad_batches=2", "compat.zero_grad=false"], {1}, 3, True),
    ],
)
def test_isolated_non_finite_steps_are_skipped(
    compose_fast, tmp_path, kind, batches, limit, extra, bad, steps, kept_grads
):
    injector = NaNInjector(batches, kind=kind)
    cfg = compose_fast([*QUICK, "trainer.max_epochs=1", "trainer.limit_val_batches=0", *limit, *extra])
    model, trainer = _fit(cfg, tmp_path, [injector])

    assert trainer.global_step == steps  # training went on after each isolated bad step
    assert sorted(injector.unchanged) == list(range(steps))
    for step, unchanged in injector.unchanged.items():
        # weights and buffers (batch-norm statistics) bit for bit as before a skipped step; every other step moves them
        assert unchanged == (step in bad), step
    for step in bad:
        # kept gradients put back as they were; otherwise cleared (the next step zeroes them anyway)
        assert injector.grads_unchanged[step] if kept_grads else injector.grads_none[step], step
    if kept_grads:
        assert not any(injector.grads_none.values())  # gradients persist across the other steps
    counts = [sum(s <= i for s in bad) for i in range(steps)]
    assert _skipped_steps(tmp_path / "run") == counts  # the running count, logged at every step
    if kind == "grad":
        assert all(math.isfinite(v) for v in injector.losses)  # the loss itself was finite
    assert non_finite_names(model.state_dict()) == []


@pytest.fixture
def injector_target():
    """``test_nonfinite.NaNInjector`` registered, so a train config may name it (bev360.registry)."""
    target = registry.register(NaNInjector)
    yield target
    registry.unregister(target)


def test_consecutive_non_finite_steps_stop_the_run(compose_fast, tmp_path, injector_target):
    # step 0 fine, then 1, 2, 3 all NaN: the third stops the run at step 3; the mid-epoch last.ckpt written after
    # step 1, inside the bad streak (without the guard its weights would be NaN), is loaded and checked
    cfg = compose_fast(
        [
            *QUICK,
            "trainer.max_epochs=1",
            f"+callbacks.nan._target_={injector_target}",
            "+callbacks.nan.batches=[1,2,3]",
            "+callbacks.nan.record=false",
            "++callbacks.model_checkpoint.every_n_train_steps=2",
        ]
    )
    try:
        with pytest.raises(NonFiniteTrainingError, match="stopped at global step 3") as err:
            train(cfg)
    finally:
        GlobalHydra.instance().clear()
    message = str(err.value)
    assert (
        "3 optimizer steps in a row (global steps 1-3" in message and "model.optimizer.lr=0.0005" in message
    )
    assert "bad input data" in message and "fp16" in message
    written = _assert_checkpoints_finite(tmp_path / "run" / "checkpoints")
    assert [p.name for p in written] == ["last.ckpt"]
    saved = torch.load(written[0], map_location="cpu", weights_only=True)
    assert saved["global_step"] == 2 and saved["bev360_step_guard"] == {"skipped": 1, "consecutive": 1}


def test_a_checkpoint_with_a_non_finite_tensor_is_refused(compose_fast, tmp_path):
    cfg = compose_fast([*QUICK, "trainer.max_steps=1", "trainer.limit_val_batches=0"])
    model, trainer = _fit(cfg, tmp_path, [])
    trainer.save_checkpoint(tmp_path / "good.ckpt")
    assert _assert_checkpoints_finite(tmp_path) == [tmp_path / "good.ckpt"]
    with torch.no_grad():
        next(model.net.parameters())[0].fill_(float("inf"))  # what the guard keeps out, put in by hand
    with pytest.raises(NonFiniteCheckpointError, match=r"non-finite tensors \(1: state_dict\.net\."):
        trainer.save_checkpoint(tmp_path / "bad.ckpt")
    assert not (tmp_path / "bad.ckpt").exists()


def test_max_consecutive_skipped_steps_is_checked(compose_fast):
    cfg = compose_fast(["model.max_consecutive_skipped_steps=0"])
    with pytest.raises(Exception, match="model.max_consecutive_skipped_steps must be an integer >= 1"):
        instantiate(cfg.model)


@pytest.mark.slow
def test_a_learning_rate_of_1e8_stops_the_cli_run(tiny_dataset, tmp_path):
    """`python -m bev360.train debug=smoke model.optimizer.lr=1e8` on the tiny data: exit 1, the error, no NaN file."""
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "bev360.train",
        "debug=smoke",
        "model.optimizer.lr=1e8",
        *fast_overrides(tiny_dataset, out, tmp_path / "logs"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "bev360.guards.NonFiniteTrainingError" in proc.stderr
    assert "non-finite" in proc.stderr and "model.optimizer.lr=1e+08" in proc.stderr
    assert "IoU_100" not in proc.stdout  # no results table for a broken run
    _assert_checkpoints_finite(out / "checkpoints")
    assert not (out / "metrics.json").exists()


@pytest.mark.slow
def test_every_ddp_rank_skips_a_step_that_one_rank_finds_non_finite(tiny_dataset, tmp_path, injector_target):
    """2 CPU processes: rank 1 alone gets a NaN loss (finite gradients, so DDP's averaged gradients stay finite) at
    step 1; both ranks skip it, so the replicas stay identical."""
    from test_ddp import DDP_CPU

    probe = tmp_path / "probe"
    overrides = [
        *fast_overrides(tiny_dataset, tmp_path / "run", tmp_path / "logs"),
        *DDP_CPU,
        *QUICK,
        "logger=none",
        "~callbacks.model_checkpoint",
        "~callbacks.lr_monitor",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=3",
        "trainer.limit_val_batches=0",
        f"+callbacks.nan._target_={injector_target}",
        "+callbacks.nan.batches=[1]",
        "+callbacks.nan.kind=loss",
        "+callbacks.nan.ranks=[1]",
        f"+callbacks.nan.out_dir={probe}",
    ]
    try:
        _, objects = train(compose_config("train", overrides))
    finally:
        GlobalHydra.instance().clear()
    assert objects["trainer"].world_size == 2
    ranks = [json.loads((probe / f"rank{r}.json").read_text()) for r in range(2)]
    for rank in ranks:
        assert rank["unchanged"] == {"0": False, "1": True, "2": False}  # step 1 skipped on rank 0 as well
    assert ranks[0]["weights"] == ranks[1]["weights"]


@pytest.mark.slow
def test_fp16_scaler_skips_are_not_counted_twice(compose_fast, tmp_path):
    """Under 16-mixed the GradScaler skips a step with inf/NaN gradients itself (and lowers its scale): the guard
    leaves those to it and counts nothing, while the weights still do not move."""
    injector = NaNInjector([1], kind="grad")
    cfg = compose_fast(
        [*QUICK, "trainer.precision=null", "trainer.max_steps=2", "trainer.limit_val_batches=0"]
    )
    # the plugin itself: Trainer(precision="16-mixed") on CPU falls back to bf16-mixed, which has no scaler
    fp16 = MixedPrecision("16-mixed", "cpu")
    model, trainer = _fit(cfg, tmp_path, [injector], plugins=[fp16])
    scaler = trainer.precision_plugin.scaler
    assert scaler is not None and scaler.get_scale() < 2.0**16  # the scaler saw the NaN step and backed off
    # step 1 skipped by the scaler, weights and batch-norm statistics as before (step 0 may be skipped by it as
    # well, for an overflow of its initial scale)
    assert sorted(injector.unchanged) == [0, 1] and injector.unchanged[1]
    assert _skipped_steps(tmp_path / "run") == [0, 0]


def test_an_update_that_makes_a_weight_non_finite_stops_the_run():
    """An optimizer step on finite gradients that overflows a weight (e.g. SGD at lr 1e38) cannot be undone."""
    from bev360.guards import finite_or_raise

    net = torch.nn.Linear(2, 2)
    finite_or_raise(net, 7, 1e38, "16-mixed")  # finite weights: nothing
    with torch.no_grad():
        net.bias[1] = float("inf")
    with pytest.raises(
        NonFiniteTrainingError, match=r"global step 7 made 1 weight tensors non-finite \(first: bias\)"
    ):
        finite_or_raise(net, 7, 1e38, "16-mixed")


@pytest.mark.parametrize("state", [{"skipped": -1}, {"consecutive": "2"}, {"skipped": 1.5}, ["skipped"]])
def test_damaged_skip_counters_in_a_checkpoint_are_refused_naming_the_entry(state: Any) -> None:
    from bev360.guards import StepGuard

    guard = StepGuard(limit=3)
    with pytest.raises(ValueError, match="bev360_step_guard"):
        guard.load_state_dict(state)
    guard.load_state_dict({"skipped": 4, "consecutive": 1})
    assert (guard.skipped, guard.consecutive) == (4, 1)
