"""Lightning callbacks of a bev360 run: BEV pictures for the loggers, per-rank RNG state in checkpoints; and the
process-wide torch settings a run applies before fitting (warn-only determinism, float32 matmul precision,
per-rank random streams).
"""

from __future__ import annotations

import os
import random
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
import torch.distributed as dist
from lightning.pytorch.loggers import WandbLogger
from torch import Tensor

from bev360.viz import bev_overlay


def bev_picture(image: Tensor, target: Tensor, logits: Tensor) -> np.ndarray:
    """(H, R+R', 3) uint8 RGB strip: input frame | ground truth | P(vehicle) | TP/FP/FN overlay.

    ``image`` is (3, H, W) in [0, 1], ``target`` and ``logits`` are (R, C) BEV maps; a cell is predicted when
    its logit is > 0, as RangeIoU counts it. The frame is scaled to the BEV height; the overlay is
    ``bev360.viz.bev_overlay`` (TP green, FP red, FN blue, ego cell white).
    """
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"bev_picture: image must be (3, H, W), got {tuple(image.shape)}")
    if target.shape != logits.shape or target.ndim != 2:
        raise ValueError(
            f"bev_picture: target {tuple(target.shape)} and logits {tuple(logits.shape)} must be equal (R, C)"
        )
    rows, cols = target.shape
    frame: np.ndarray = (image.clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    width = max(1, round(frame.shape[1] * rows / frame.shape[0]))
    frame = cv2.resize(frame, (width, rows), interpolation=cv2.INTER_AREA)
    gt = target.numpy() > 0.5
    pred = logits.numpy() > 0
    prob = (torch.sigmoid(logits).numpy() * 255).astype(np.uint8)
    gt_img = np.repeat((gt * 255).astype(np.uint8)[..., None], 3, axis=2)
    prob_img = np.repeat(prob[..., None], 3, axis=2)
    overlay = bev_overlay(pred, gt)
    sep = np.full((rows, 2, 3), 128, dtype=np.uint8)
    return np.concatenate([frame, sep, gt_img, sep, prob_img, sep, overlay], axis=1)


class BEVPictureLogger(L.Callback):
    """Renders the BEV pictures BEVLitModule returns from validation steps (``outputs["viz"]``).

    Each picture is written as a PNG under ``dirpath`` (default: ``<trainer.default_root_dir>/bev``) and sent to
    every W&B logger with ``log_image`` under the key ``val/bev``. Rank 0 only.
    """

    def __init__(self, dirpath: str | Path | None = None) -> None:
        super().__init__()
        self.dirpath = Path(dirpath) if dirpath is not None else None
        #: Paths of the PNGs written so far, oldest first.
        self.paths: list[Path] = []

    @property
    def last_path(self) -> Path | None:
        """The most recent picture, or None."""
        return self.paths[-1] if self.paths else None

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Write the picture of this step, if the module prepared one."""
        if not trainer.is_global_zero or not isinstance(outputs, Mapping) or "viz" not in outputs:
            return
        viz = outputs["viz"]
        picture = bev_picture(viz["image"], viz["target"], viz["logits"])
        dirpath = self.dirpath or Path(trainer.default_root_dir) / "bev"
        dirpath.mkdir(parents=True, exist_ok=True)
        path = dirpath / f"val_step{trainer.global_step:06d}_batch{batch_idx:04d}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
            raise OSError(f"BEVPictureLogger could not write {path}; check callbacks.bev_picture.dirpath")
        self.paths.append(path)
        caption = f"{viz.get('stem', '')} step {trainer.global_step}: frame | GT | P(vehicle) | TP green FP red FN blue"
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                logger.log_image(key="val/bev", images=[picture], step=trainer.global_step, caption=[caption])


class RNGStateCheckpoint(L.Callback):
    """Saves the Python, NumPy and torch (CPU and CUDA) RNG states in checkpoints and restores them on resume.

    Lightning restores model, optimizer, scheduler and loop state but not the generators, so without this the
    shuffled data order and any sampling (pillars, flips, dropout) after a resume would differ from an
    uninterrupted run. States are stored as tensors, so checkpoints still load with ``weights_only=True``.

    Under several processes every rank's states are gathered into the checkpoint (``"ranks"``, one entry per
    global rank; the top-level keys are rank 0's, as in a single-process checkpoint) and each rank restores its
    own. A rank the checkpoint holds no state for (fewer processes saved it) keeps its stream and warns.
    """

    def state_dict(self) -> dict[str, Any]:
        """Current generator states; with several processes, every rank's (a collective call on all ranks)."""
        own = rng_state()
        world = dist.get_world_size() if _distributed() else 1
        if world == 1:
            return own
        # Lightning builds the checkpoint dict on every rank but only rank 0 writes it: gather to all.
        gathered: list[Any] = [None] * world
        dist.all_gather_object(gathered, own)
        return {**gathered[0], "ranks": gathered}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore this rank's stored generator states (called by Lightning while it restores a checkpoint)."""
        rank = dist.get_rank() if _distributed() else 0
        ranks = state_dict.get("ranks")
        if ranks is not None and rank < len(ranks):
            set_rng_state(ranks[rank])
        elif rank == 0:
            set_rng_state(state_dict)
        else:
            # Rank 0's states here would make this rank's draws repeat rank 0's again.
            warnings.warn(
                f"RNGStateCheckpoint: the checkpoint holds no RNG state for rank {rank} (it was saved by "
                f"{len(ranks) if ranks else 1} process(es)); this rank keeps its own stream, so the resume is "
                "not exact",
                stacklevel=2,
            )
            return
        if ranks is not None and _distributed() and len(ranks) != dist.get_world_size():
            warnings.warn(
                f"RNGStateCheckpoint: checkpoint saved by {len(ranks)} processes, resumed on "
                f"{dist.get_world_size()}; the resume is not exact",
                stacklevel=2,
            )


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def rng_state() -> dict[str, Any]:
    """The Python, legacy NumPy, torch CPU and (if initialised) CUDA generator states, as tensors and plain values."""
    # The legacy global NumPy generator is the one seed_everything seeds and libraries draw from.
    version, mt, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()  # noqa: NPY002
    state: dict[str, Any] = {
        "python": {"version": version, "mt": torch.tensor(mt, dtype=torch.int64), "gauss": gauss},
        "numpy": {
            "name": str(np_name),
            "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "gauss": float(np_gauss),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore states written by ``rng_state`` (missing parts are left as they are)."""
    py = state.get("python")
    if py is not None:
        random.setstate((py["version"], tuple(int(x) for x in py["mt"].tolist()), py["gauss"]))
    npy = state.get("numpy")
    if npy is not None:
        keys = npy["keys"].numpy().astype(np.uint32)
        np.random.set_state((npy["name"], keys, npy["pos"], npy["has_gauss"], npy["gauss"]))  # noqa: NPY002
    if state.get("torch") is not None:
        torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def rank_seed(seed: int, rank: int) -> int:
    """A 32-bit seed for global rank ``rank`` of a run seeded with ``seed``; rank 0 keeps ``seed``."""
    if rank == 0:
        return int(seed)
    # SeedSequence mixes (seed, rank) into well-separated streams; seed + rank would overlap runs seeded s, s+1.
    return int(np.random.SeedSequence([int(seed) % 2**64, int(rank)]).generate_state(1, dtype=np.uint32)[0])


def offset_rng_by_rank(rank: int, seed: int | None = None) -> int | None:
    """Reseed Python, NumPy and torch (CPU and every CUDA device) for global rank ``rank`` > 0; rank 0 is untouched.

    Every rank of a run is seeded alike (``seed_everything``), so without this all ranks draw the same flips and
    pillars. ``seed`` defaults to the run's ``PL_GLOBAL_SEED`` (else ``torch.initial_seed()``). The environment is
    left alone: Lightning's DistributedSampler shuffles with ``PL_GLOBAL_SEED`` and needs the same value on every
    rank. Returns the seed applied, or None for rank 0.
    """
    if rank == 0:
        return None
    if seed is None:
        env = os.environ.get("PL_GLOBAL_SEED")
        seed = int(env) if env is not None else torch.initial_seed()
    derived = rank_seed(seed, rank)
    random.seed(derived)
    np.random.seed(derived)  # noqa: NPY002
    torch.manual_seed(derived)  # also seeds every CUDA device
    return derived


def relax_determinism() -> bool:
    """Make ``torch.use_deterministic_algorithms(True)`` warn-only; True when it was strict and is now warn-only.

    On CUDA the backward passes of ``grid_sample`` and bilinear ``interpolate`` (used by every model here) have no
    deterministic kernel, so strict mode raises at the first backward. Warn-only still picks the deterministic
    kernel of every op that has one (all ops on CPU do, so CPU runs stay bit-exact) and warns for the others.
    """
    if (
        torch.are_deterministic_algorithms_enabled()
        and not torch.is_deterministic_algorithms_warn_only_enabled()
    ):
        torch.use_deterministic_algorithms(True, warn_only=True)
        return True
    return False


#: Values of ``float32_matmul_precision`` (``torch.set_float32_matmul_precision``); null leaves torch's setting.
FLOAT32_MATMUL_PRECISIONS = ("highest", "high", "medium")


def apply_float32_matmul_precision(value: str | None) -> str | None:
    """``torch.set_float32_matmul_precision(value)`` unless None: "high"/"medium" allow TF32 matmuls on CUDA."""
    if value is None:
        return None
    if value not in FLOAT32_MATMUL_PRECISIONS:
        raise ValueError(
            f"float32_matmul_precision={value!r}: use null or one of {list(FLOAT32_MATMUL_PRECISIONS)}"
        )
    torch.set_float32_matmul_precision(value)
    return value
