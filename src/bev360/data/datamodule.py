"""Lightning datamodule over a Dur360BEV root: the split pickle's train / held-out blocks and their loaders.

The reference calls its only held-out block ``test_indices`` and evaluates on it
(docs/reference.md#split-pickle-and-sensor-metadata, #evaluation-run); here it is the ``val`` split, served by
both ``val_dataloader`` and ``test_dataloader``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
from torch.utils.data import DataLoader, Sampler

from bev360.data import layout
from bev360.data.dataset import Dur360BEVDataset, collate_bev
from bev360.geometry.grid import BEVGrid


def _is_dataset(root: Path, version: str) -> bool:
    tree = layout.Layout(root)
    folder = tree.data_dir("image")
    return folder.is_dir() and tree.split_path(version).is_file() and any(folder.glob("*.png"))


class Dur360BEVDataModule(L.LightningDataModule):
    """Train and validation loaders of one dataset root; can generate a synthetic root on first use."""

    def __init__(
        self,
        root: str | Path,
        version: str = "initial",
        batch_size: int = 4,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        target_mode: str = "legacy",
        image_size: Sequence[int] | None = None,
        classes: Sequence[str] = ("vehicle",),
        shuffle_train: bool = True,
        drop_last: bool = False,
        synthetic: Mapping[str, Any] | None = None,
        grid: BEVGrid | Mapping[str, Any] | None = None,
        cache: bool = False,
    ) -> None:
        super().__init__()
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        if synthetic is not None and not isinstance(synthetic, Mapping):
            raise TypeError(
                f"synthetic must be a mapping of generate() arguments or None, got {type(synthetic).__name__}"
            )
        self.root = Path(root)
        self.version = version
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.pin_memory = bool(pin_memory)
        self.persistent_workers = bool(persistent_workers)
        self.shuffle_train = bool(shuffle_train)
        self.drop_last = bool(drop_last)
        self.synthetic = None if synthetic is None else dict(synthetic)
        self.dataset_kwargs: dict[str, Any] = {
            "version": version,
            "target_mode": target_mode,
            "image_size": None if image_size is None else tuple(int(v) for v in image_size),
            "classes": tuple(classes),
            "grid": grid,
            "cache": bool(cache),
        }
        self.train_set: Dur360BEVDataset | None = None
        self.val_set: Dur360BEVDataset | None = None

    def prepare_data(self) -> None:
        """Generate the synthetic dataset into ``root`` when asked to and nothing is there yet."""
        if self.synthetic is None or _is_dataset(self.root, self.version):
            return
        tree = layout.Layout(self.root)
        ours = [tree.modality_dir(m) for m in layout.MODALITIES] + [tree.metadata_dir()]
        # A partial tree is an interrupted generation, which generate() resumes; anything else is not ours to fill.
        if self.root.exists() and any(self.root.iterdir()) and not any(p.is_dir() for p in ours):
            raise layout.DatasetLayoutError(
                f"{self.root} is not empty but holds no {self.version!r} dataset; refusing to generate synthetic "
                "data into it. Delete it or point root at an empty or new folder",
                self.root,
            )
        from bev360.data import synthetic  # the generator is optional: only needed when asked for

        synthetic.generate(out=self.root, **self.synthetic)

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets the stage needs (``fit``: train + val; ``validate``/``test``/``predict``: val)."""
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = Dur360BEVDataset(self.root, split="train", **self.dataset_kwargs)
        if self.val_set is None:
            self.val_set = Dur360BEVDataset(self.root, split="val", **self.dataset_kwargs)

    def _loader(self, dataset: Dur360BEVDataset | None, train: bool) -> DataLoader:
        if dataset is None:
            raise RuntimeError("call setup() before asking for a dataloader")
        sampler = None if train else self._eval_sampler(dataset)
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=self.shuffle_train if train else False,
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
            collate_fn=collate_bev,
            drop_last=self.drop_last if train else False,
        )

    def _eval_sampler(self, dataset: Dur360BEVDataset) -> Sampler | None:
        """Under several processes, each held-out frame on exactly one rank; None (in order) otherwise.

        Lightning would inject a DistributedSampler, which pads an uneven split by repeating frames, so the
        dataset-level IoU would count them twice. Lightning keeps a sampler that already is a DistributedSampler;
        this one gives the ranks ``rank::world_size`` with no repeats (ranks may differ by one batch, which the
        summed metric states and the epoch-end syncs of validation and test allow).
        """
        trainer = self.trainer
        if trainer is None or trainer.world_size <= 1:
            return None
        return UnrepeatedDistributedSampler(
            dataset, num_replicas=trainer.world_size, rank=trainer.global_rank, shuffle=False
        )

    def train_dataloader(self) -> DataLoader:
        """Shuffled (by default) loader over ``train_indices``."""
        return self._loader(self.train_set, train=True)

    def val_dataloader(self) -> DataLoader:
        """In-order loader over the held-out block (``test_indices``); under DDP split across ranks unpadded."""
        return self._loader(self.val_set, train=False)

    def test_dataloader(self) -> DataLoader:
        """Same as ``val_dataloader`` (unpadded under DDP too): the reference has a single held-out block."""
        return self._loader(self.val_set, train=False)

    def predict_dataloader(self) -> DataLoader:
        """In-order loader over the held-out block."""
        return self._loader(self.val_set, train=False)
