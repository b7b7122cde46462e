"""Per-rank RNG streams and checkpointed states, warn-only determinism, the float32 matmul precision option
and the BEV picture logged in validation."""

from __future__ import annotations

import os
import random
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any
from unittest.mock import MagicMock

import cv2
import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from hydra.utils import instantiate
from lightning.pytorch.loggers import WandbLogger

from bev360.callbacks import (
    BEVPictureLogger,
    RNGStateCheckpoint,
    apply_float32_matmul_precision,
    offset_rng_by_rank,
    rank_seed,
    relax_determinism,
)
from bev360.geometry.grid import BEVGrid
from bev360.runs import seed_run
from bev360.viz import TP_COLOUR, render_validation


def _draws() -> tuple[float, float, list[float]]:
    """One draw from each generator a run uses: Python, the legacy NumPy global, torch."""
    return random.random(), float(np.random.rand()), torch.rand(3).tolist()  # noqa: NPY002


@pytest.fixture
def torch_flags() -> Iterator[None]:
    """Restore the process-wide determinism and matmul-precision settings a test changes."""
    det, warn_only = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    precision = torch.get_float32_matmul_precision()
    yield
    torch.use_deterministic_algorithms(det, warn_only=warn_only)
    torch.set_float32_matmul_precision(precision)


# ---------------------------------------------------------------------------- per-rank streams
def test_rank_offset_gives_each_rank_its_own_repeatable_stream() -> None:
    seed_run(5)
    env = os.environ["PL_GLOBAL_SEED"]
    assert offset_rng_by_rank(0) is None  # rank 0 keeps the single-process stream
    rank0 = _draws()
    seed_run(5)
    assert _draws() == rank0

    streams = {}
    for rank in (1, 2):
        seed_run(5)
        assert offset_rng_by_rank(rank) == rank_seed(5, rank)
        streams[rank] = _draws()
        seed_run(5)
        offset_rng_by_rank(rank)
        assert _draws() == streams[rank]  # the same run and rank draw the same again (resumable)
    assert rank0 != streams[1] != streams[2] != rank0
    for i in range(3):  # every generator is offset, not just torch's
        assert rank0[i] != streams[1][i]
    # The environment stays: Lightning's DistributedSampler shuffles with PL_GLOBAL_SEED on every rank.
    assert os.environ["PL_GLOBAL_SEED"] == env
    assert rank_seed(5, 1) != rank_seed(6, 1) and rank_seed(5, 0) == 5


def test_module_setup_offsets_ranks_after_the_weights_exist(compose_fast) -> None:
    cfg = compose_fast(["debug=smoke"])
    weights = []
    for _ in range(2):  # what two ranks build from the same seed
        seed_run(0)
        weights.append(instantiate(cfg.model))
    draws = []
    for rank, model in enumerate(weights):
        seed_run(0)
        model._trainer = SimpleNamespace(world_size=2, global_rank=rank)  # the two fields setup() reads
        model.setup("fit")
        draws.append(_draws())
        model._trainer = None
    assert draws[0] != draws[1]
    first, second = (m.state_dict() for m in weights)
    assert all(torch.equal(first[k], second[k]) for k in first if k.startswith("net."))


# ---------------------------------------------------------------------------- per-rank checkpoint states
def _rng_worker(rank: int, world_size: int, init_file: str, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size)
    try:
        callback = RNGStateCheckpoint()
        seed_run(100 + rank)  # distinct streams, as after offset_rng_by_rank
        state = callback.state_dict()  # collective: every rank's states gathered
        expected = _draws()
        if rank == 0:  # Lightning writes rank 0's checkpoint dict
            torch.save(state, f"{out_dir}/rng.pt")
        dist.barrier()
        _draws(), _draws()  # move on
        callback.load_state_dict(torch.load(f"{out_dir}/rng.pt", weights_only=True))
        restored = _draws()
        # A checkpoint of one process (no per-rank states): rank 0 restores it, another rank keeps its stream.
        single = {k: v for k, v in torch.load(f"{out_dir}/rng.pt", weights_only=True).items() if k != "ranks"}
        seed_run(7)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            callback.load_state_dict(single)
        after_single = _draws()
        torch.save(
            {
                "expected": expected,
                "restored": restored,
                "after_single": after_single,
                "warned": [str(w.message) for w in caught],
            },
            f"{out_dir}/rank{rank}.pt",
        )
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_each_rank_saves_and_restores_its_own_rng_state(tmp_path: Path) -> None:
    # Marked slow: two gloo processes, a few seconds of start-up.
    mp.spawn(_rng_worker, args=(2, str(tmp_path / "pg_init"), str(tmp_path)), nprocs=2, join=True)
    saved = torch.load(tmp_path / "rng.pt", weights_only=True)  # what rank 0 writes into a checkpoint
    assert len(saved["ranks"]) == 2
    assert torch.equal(saved["torch"], saved["ranks"][0]["torch"])
    assert not torch.equal(saved["ranks"][0]["torch"], saved["ranks"][1]["torch"])
    got = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    assert got[0]["expected"] != got[1]["expected"]
    for r in range(2):
        assert got[r]["restored"] == got[r]["expected"]  # its own state, not rank 0's
    # single-process checkpoint: rank 0 restores it silently; rank 1 keeps its seed-7 stream and says so
    assert got[0]["after_single"] == got[0]["expected"] and not got[0]["warned"]
    seed_run(7)
    assert got[1]["after_single"] == _draws()
    assert any("no RNG state for rank 1" in w for w in got[1]["warned"])


# ---------------------------------------------------------------------------- torch settings
def test_strict_determinism_becomes_warn_only(torch_flags: None) -> None:
    torch.use_deterministic_algorithms(True)
    assert relax_determinism()
    assert torch.are_deterministic_algorithms_enabled()
    assert torch.is_deterministic_algorithms_warn_only_enabled()
    assert not relax_determinism()  # already warn-only
    torch.use_deterministic_algorithms(False)
    assert not relax_determinism() and not torch.are_deterministic_algorithms_enabled()


def test_float32_matmul_precision_option(torch_flags: None) -> None:
    torch.set_float32_matmul_precision("highest")
    assert apply_float32_matmul_precision(None) is None
    assert torch.get_float32_matmul_precision() == "highest"
    assert apply_float32_matmul_precision("high") == "high"
    assert torch.get_float32_matmul_precision() == "high"
    with pytest.raises(ValueError, match="float32_matmul_precision"):
        apply_float32_matmul_precision("tf32")


def test_module_setup_applies_the_run_settings(compose_fast, torch_flags: None) -> None:
    cfg = compose_fast(["debug=smoke", "float32_matmul_precision=medium"])
    assert cfg.float32_matmul_precision == "medium"
    model = instantiate(cfg.model)
    model.run_config = {"float32_matmul_precision": cfg.float32_matmul_precision}
    torch.set_float32_matmul_precision("highest")
    torch.use_deterministic_algorithms(True)  # what Trainer(deterministic=True) sets
    model.setup("test")
    assert torch.is_deterministic_algorithms_warn_only_enabled()
    assert torch.get_float32_matmul_precision() == "highest"  # only fitting applies the precision
    model.setup("fit")
    assert torch.get_float32_matmul_precision() == "medium"


# ---------------------------------------------------------------------------------------- BEV picture
#: The tiny grid: 40 × 40 cells of 2.5 m (the reference 100 m square).
GRID = BEVGrid(rows=40, cols=40, resolution=2.5)


def _viz(stem: str = "0000000005") -> dict[str, Any]:
    """What BEVLitModule.validation_step returns under "viz": a TP block, an FP block, an FN block."""
    target = torch.zeros(GRID.shape)
    logits = torch.full(GRID.shape, -5.0)
    target[4:8, 26:30] = 1
    logits[4:8, 26:30] = 5.0  # TP: 35 m ahead, 20 m right
    logits[30:34, 4:8] = 5.0  # FP
    target[4:8, 4:8] = 1  # FN
    image = torch.linspace(0, 1, 3 * 64 * 128).reshape(3, 64, 128)  # the same frame every call
    return {"image": image, "target": target, "logits": logits, "stem": stem}


def _trainer(root: Path, loggers: list[Any], rank_zero: bool = True) -> Any:
    return SimpleNamespace(
        is_global_zero=rank_zero, default_root_dir=str(root), global_step=7, loggers=loggers
    )


def test_bev_picture_logger_writes_the_validation_picture_and_logs_it_to_wandb(tmp_path: Path) -> None:
    wandb = MagicMock(spec=WandbLogger)
    csv = MagicMock()  # any other logger gets nothing
    callback = BEVPictureLogger()
    module = SimpleNamespace(grid=GRID)
    callback.on_validation_batch_end(_trainer(tmp_path, [csv, wandb]), module, {"viz": _viz()}, None, 3)
    path = tmp_path / "bev" / "val_step000007_batch0003.png"
    assert callback.last_path == path and callback.paths == [path]
    written = cv2.imread(str(path))[..., ::-1]
    assert written.shape == (416, 1638, 3)  # validation_picture's size, whatever the frame and grid
    expected = render_validation(_viz()["image"], _viz()["target"], _viz()["logits"], GRID)
    assert _near_colour(written, expected.pixel_of("overlay", 35.0, -20.0), TP_COLOUR)
    wandb.log_image.assert_called_once()
    kwargs = wandb.log_image.call_args.kwargs
    assert kwargs["key"] == "val/bev" and kwargs["step"] == 7
    np.testing.assert_array_equal(kwargs["images"][0], written)
    assert kwargs["caption"][0].startswith("0000000005 (step 7): input | ground truth | P(vehicle)")
    assert not csv.method_calls
    # Not rank zero, or no picture in the outputs: nothing is written.
    callback.on_validation_batch_end(
        _trainer(tmp_path, [wandb], rank_zero=False), module, {"viz": _viz()}, None, 4
    )
    callback.on_validation_batch_end(_trainer(tmp_path, [wandb]), module, {"loss": 0.0}, None, 5)
    assert callback.paths == [path] and wandb.log_image.call_count == 1


def _near_colour(image: np.ndarray, pixel: tuple[Any, Any], colour: tuple[int, int, int]) -> bool:
    row, col = (int(v) for v in pixel)
    return bool(np.abs(image[row, col].astype(int) - np.array(colour)).max() <= 3)


def test_bev_picture_logger_uses_the_module_grid_and_says_when_it_has_none(tmp_path: Path) -> None:
    callback = BEVPictureLogger(dirpath=tmp_path / "pics")
    with pytest.warns(
        UserWarning, match=r"has no grid attribute; .* 40×40 grid at 2.5 m over the reference 100 m"
    ):
        callback.on_validation_batch_end(_trainer(tmp_path, []), SimpleNamespace(), {"viz": _viz()}, None, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per callback
        callback.on_validation_batch_end(_trainer(tmp_path, []), SimpleNamespace(), {"viz": _viz()}, None, 1)
    # The fallback grid is the tiny grid itself: the same picture as with the module's grid.
    with_grid = BEVPictureLogger(dirpath=tmp_path / "grid")
    with_grid.on_validation_batch_end(
        _trainer(tmp_path, []), SimpleNamespace(grid=GRID), {"viz": _viz()}, None, 0
    )
    assert callback.paths[0].parent == tmp_path / "pics"
    np.testing.assert_array_equal(cv2.imread(str(callback.paths[0])), cv2.imread(str(with_grid.paths[0])))
    # A module grid that is not a BEVGrid, or one the maps do not lie on, is an error, not a guess.
    with pytest.raises(
        TypeError, match=r"SimpleNamespace.grid is a tuple, expected a bev360.geometry.grid.BEVGrid"
    ):
        callback.on_validation_batch_end(
            _trainer(tmp_path, []), SimpleNamespace(grid=(40, 40)), {"viz": _viz()}, None, 2
        )
    with pytest.raises(
        ValueError, match=r"validation_picture: target has shape \(40, 40\) but the grid is 200×200"
    ):
        callback.on_validation_batch_end(
            _trainer(tmp_path, []), SimpleNamespace(grid=BEVGrid()), {"viz": _viz()}, None, 3
        )
    assert len(callback.paths) == 2


def test_rng_state_round_trips_through_a_weights_only_checkpoint(tmp_path: Path) -> None:
    seed_run(3)
    callback = RNGStateCheckpoint()
    torch.save(callback.state_dict(), tmp_path / "rng.pt")
    legacy = np.random  # the global NumPy generator is what seed_everything seeds and the callback keeps
    expected = (random.random(), float(legacy.rand()), torch.rand(3))  # noqa: NPY002
    random.random(), legacy.rand(), torch.rand(5)  # move on  # noqa: NPY002
    callback.load_state_dict(torch.load(tmp_path / "rng.pt", weights_only=True))
    got = (random.random(), float(legacy.rand()), torch.rand(3))  # noqa: NPY002
    assert got[0] == expected[0] and got[1] == expected[1] and torch.equal(got[2], expected[2])
