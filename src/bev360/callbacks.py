"""Lightning callbacks of a bev360 run: BEV pictures for the loggers, RNG state in checkpoints."""

from __future__ import annotations

import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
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
    frame = (image.clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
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
    """

    def state_dict(self) -> dict[str, Any]:
        """Current generator states."""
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

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the stored generator states (called by Lightning while it restores a checkpoint)."""
        py = state_dict.get("python")
        if py is not None:
            random.setstate((py["version"], tuple(int(x) for x in py["mt"].tolist()), py["gauss"]))
        npy = state_dict.get("numpy")
        if npy is not None:
            keys = npy["keys"].numpy().astype(np.uint32)
            np.random.set_state((npy["name"], keys, npy["pos"], npy["has_gauss"], npy["gauss"]))  # noqa: NPY002
        if state_dict.get("torch") is not None:
            torch.set_rng_state(state_dict["torch"])
        cuda = state_dict.get("cuda")
        if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
