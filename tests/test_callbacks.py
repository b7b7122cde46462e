"""Per-rank RNG streams and checkpointed states, warn-only determinism, the float32 matmul precision option
and the BEV picture logged in validation."""

from __future__ import annotations

import os
import random
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from hydra.utils import instantiate

from bev360.callbacks import (
    RNGStateCheckpoint,
    apply_float32_matmul_precision,
    bev_picture,
    offset_rng_by_rank,
    rank_seed,
    relax_determinism,
)
from bev360.runs import seed_run
from bev360.viz import BEV_BACKGROUND, FN_COLOUR, FP_COLOUR, TP_COLOUR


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
def test_bev_picture_colours_tp_fp_fn() -> None:
    target = torch.zeros(8, 8)
    logits = torch.full((8, 8), -5.0)
    target[0, 0] = 1
    logits[0, 0] = 5  # TP
    logits[1, 1] = 5  # FP
    target[7, 7] = 1  # FN
    image = torch.rand(3, 16, 32)
    pic = bev_picture(image, target, logits)
    assert pic.dtype == np.uint8 and pic.shape == (8, 16 + 2 + 8 + 2 + 8 + 2 + 8, 3)
    overlay = pic[:, -8:]
    assert tuple(overlay[0, 0]) == TP_COLOUR and tuple(overlay[1, 1]) == FP_COLOUR
    assert tuple(overlay[7, 7]) == FN_COLOUR and tuple(overlay[0, 7]) == BEV_BACKGROUND
    gt_panel = pic[:, 18:26]
    assert gt_panel[0, 0].tolist() == [255] * 3 and gt_panel[1, 1].tolist() == [0] * 3
    prob_panel = pic[:, 28:36]
    assert prob_panel[0, 0, 0] > 250 and prob_panel[7, 7, 0] < 5  # sigmoid(±5)
    with pytest.raises(ValueError, match="equal"):
        bev_picture(image, target, logits[:4])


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
