"""Lightning datamodule over a Dur360BEV root: the train / val / test splits and their loaders.

The split pickle holds two blocks, ``train_indices`` and the held-out ``test_indices``, and the reference both
validates and evaluates on the held-out one (docs/reference.md#split-pickle-and-sensor-metadata,
#evaluation-run). Anything chosen on validation (the best checkpoint, the pruner's verdicts, a swept γ) would
then be chosen on the figure finally reported. ``val_source`` says where validation comes from
(docs/validation.md):

* ``train_holdout`` (the default, ``compat=clean``): ``val`` is ``val_fraction`` of the training frames in
  ``val_blocks`` evenly spaced contiguous blocks, ``train`` the other training frames less ``val_guard`` frames
  either side of each block, ``test`` the held-out block (``bev360.data.dataset.carve_splits``);
* ``test_block`` (``compat=paper``, the reference protocol): ``val`` and ``test`` are both the held-out block,
  ``train`` every training frame.

``test_dataloader`` always serves the held-out block.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence, Sized
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
from lightning.pytorch.utilities.seed import isolate_rng
from torch.utils.data import RandomSampler, Sampler
from torchdata.stateful_dataloader import StatefulDataLoader

from bev360.data import layout
from bev360.data.dataset import Dur360BEVDataset, carve_splits, check_val_options, collate_bev
from bev360.data.lidar import lidar_root_problem, synthetic_lidar_missing
from bev360.data.targets import check_class_map
from bev360.geometry.grid import BEVGrid


def _is_dataset(root: Path, version: str) -> bool:
    tree = layout.Layout(root)
    folder = tree.data_dir("image")
    return folder.is_dir() and tree.split_path(version).is_file() and any(folder.glob("*.png"))


def _same_folder(a: str | Path, b: str | Path) -> bool:
    return Path(a).expanduser().resolve() == Path(b).expanduser().resolve()


def _holds_frames(tree: layout.Layout) -> bool:
    """True when ``tree`` has frames in the Dur360BEV layout (image/data/*.png)."""
    folder = tree.data_dir("image")
    return folder.is_dir() and any(folder.glob("*.png"))


def _finished_tree(tree: layout.Layout) -> bool:
    """True when ``tree`` has frames and image/timestamps.txt: a released tree, or a finished generation (the
    synthetic writer writes the timestamp files after the last frame, so an interrupted one has none)."""
    return _holds_frames(tree) and tree.timestamps_path("image").is_file()


def check_root(
    root: str | Path,
    version: str = "initial",
    synthetic: Mapping[str, Any] | None = None,
    generate_into: str | Path | None = None,
) -> None:
    """Refuse a data root the run cannot use, naming what is missing and the way out; nothing is written.

    The synthetic set is generated on first use only into ``generate_into`` (the default root,
    ``data/synthetic``): any other root must already hold a data set, so a typo in ``data.root`` never fills a
    user's folder with half a gigabyte of frames. A root with frames in the real layout but no split file is told
    the missing file, and, when the synthetic generator was asked for, that ``data=dur360bev`` reads such a root.
    A root that holds a data set is checked in full when the data is set up.
    """
    tree = layout.Layout(Path(root))
    if _is_dataset(tree.root, version):
        return
    may_generate = synthetic is not None and generate_into is not None and _same_folder(root, generate_into)
    if may_generate:
        ours = [tree.modality_dir(m) for m in layout.MODALITIES] + [tree.metadata_dir()]
        empty = not tree.root.exists() or not any(tree.root.iterdir())
        if empty or (any(p.is_dir() for p in ours) and not _finished_tree(tree)):
            return  # first use, or an interrupted generation that generate() resumes
        if not _holds_frames(tree):
            raise layout.DatasetLayoutError(
                f"{tree.root} is not empty but holds no {version!r} data set, so the synthetic set is not generated "
                "into it; point data.root at an empty or new folder (or at a data set)",
                tree.root,
                hint=False,
            )
    split = tree.split_path(version)
    if _holds_frames(tree):
        reader = " (data=synthetic only generates; data=dur360bev reads a real root)" if synthetic else ""
        raise layout.DatasetLayoutError(
            f"{tree.root} holds frames in image/data but no split file {split}{reader}; the real release ships "
            f"it in metadata/ (`python -m bev360.data download --out {tree.root}` fetches it)",
            tree.root,
            hint=False,
        )
    what = "does not exist" if not tree.root.exists() else "holds no data set"
    ways = (
        f"make a synthetic set there with `python -m bev360.data synth --out {tree.root} --frames 48`, or download "
        f"the real one with `python -m bev360.data download --out {tree.root}` and read it with data=dur360bev"
    )
    if synthetic is not None:
        ways += " (without data.root the default synthetic set is generated on first use)"
    raise layout.DatasetLayoutError(
        f"data.root={tree.root} {what} (no {split.relative_to(tree.root)}); {ways}", tree.root, hint=False
    )


#: Key of the train loader's position in the data module's checkpoint state.
TRAIN_LOADER_KEY = "train_loader"

#: Default ``data.timeout``: seconds a loader waits for a worker's next batch before it gives up (0: no limit).
DEFAULT_TIMEOUT_S = 120.0


class DataLoaderTimeoutError(RuntimeError):
    """No batch came from the loader's worker processes within ``data.timeout`` seconds."""


class ResumableRandomSampler(RandomSampler):
    """torch's ``RandomSampler`` order (a fresh permutation per epoch), resumable in the middle of an epoch.

    Each epoch draws its seed from torch's default generator as ``RandomSampler`` does without a generator, so the
    order and the draws match a plain shuffled DataLoader; the seed is kept, and ``state_dict`` (seed, indices
    handed out) lets the loader rebuild the rest of the epoch after a restart. It stays a ``RandomSampler`` so that
    Lightning sees a shuffled loader (under DDP it swaps in its DistributedSampler, as for any shuffled loader).
    """

    def __init__(self, data_source: Sized) -> None:
        super().__init__(data_source)
        self._seed: int | None = None
        self._yielded = 0
        self._resume: tuple[int, int] | None = None

    def __iter__(self) -> Iterator[int]:
        # A generator: the seed is drawn at the first index, as RandomSampler draws it.
        if self._resume is not None:
            (seed, skip), self._resume = self._resume, None
        else:
            seed, skip = int(torch.empty((), dtype=torch.int64).random_().item()), 0
        self._seed, self._yielded = seed, skip
        generator = torch.Generator()
        generator.manual_seed(seed)
        for position, index in enumerate(RandomSampler(self.data_source, generator=generator)):
            if position >= skip:
                self._yielded = position + 1
                yield index

    def state_dict(self) -> dict[str, int | None]:
        """This epoch's seed (None before the first epoch) and how many indices it has handed out."""
        return {"seed": self._seed, "yielded": self._yielded}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Make the next epoch the rest of the stored one: its seed, less the indices already handed out."""
        seed = state.get("seed")
        self._resume = None if seed is None else (int(seed), int(state.get("yielded", 0)))


class BEVDataLoader(StatefulDataLoader):
    """A ``StatefulDataLoader``: Lightning keeps its position in checkpoints, so a resumed fit finishes the epoch.

    Two additions. An iterator rebuilt from a stored position leaves the global random generators as they were: an
    uninterrupted run draws nothing at that point, so the flips and pillars after a resume stay the same. And a
    worker that delivers nothing within ``timeout`` seconds raises ``DataLoaderTimeoutError``, naming
    ``data.timeout``.
    """

    def __iter__(self) -> Iterator[Any]:
        if self.next_iter_state is not None:
            with isolate_rng(include_cuda=False):
                iterator = super().__iter__()
        else:
            iterator = super().__iter__()
        return _TimeoutNamingIterator(iterator, float(self.timeout))


class _TimeoutNamingIterator:
    """Passes the loader's batches through; the worker timeout becomes an error naming ``data.timeout``."""

    def __init__(self, iterator: Iterator[Any], timeout: float) -> None:
        self._iterator = iterator
        self._timeout = timeout

    def __iter__(self) -> _TimeoutNamingIterator:
        return self

    def __len__(self) -> int:
        return len(self._iterator)  # type: ignore[arg-type]  # DataLoader iterators are sized

    def __next__(self) -> Any:
        try:
            return next(self._iterator)
        except RuntimeError as err:
            if self._timeout <= 0 or "timed out" not in str(err):
                raise
            raise DataLoaderTimeoutError(
                f"data.timeout={self._timeout:g}: no batch came from the DataLoader workers within "
                f"{self._timeout:g} s (a worker is stuck reading or decoding a frame, or the storage is too slow). "
                "Check the dataset's storage, or raise data.timeout (0 waits without limit)"
            ) from err


class Dur360BEVDataModule(L.LightningDataModule):
    """Train, validation and test loaders of one dataset root; can generate a synthetic root on first use.

    ``val_source``, ``val_fraction``, ``val_blocks`` and ``val_guard`` choose the validation frames (module
    docstring, docs/validation.md); ``split_stems()`` names the frames of each split.
    """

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
        class_map: Mapping[str, str | None] | None = None,
        label_limits: layout.LabelLimits | Mapping[str, float] | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        load_lidar: bool | str = False,
        val_source: str = "train_holdout",
        val_fraction: float = 0.1,
        val_blocks: int = 4,
        val_guard: int = 15,
        generate_into: str | Path | None = None,
    ) -> None:
        super().__init__()
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        if (
            isinstance(timeout, bool)
            or not isinstance(timeout, (int, float))
            or not math.isfinite(timeout)
            or timeout < 0
        ):
            raise ValueError(
                f"data.timeout={timeout!r}: must be a number of seconds >= 0 (how long a loader waits for a "
                "worker's batch; 0: no limit)"
            )
        # checked here, so a bad data.val_* value fails when the config is instantiated, before any data is read
        check_val_options(val_source, val_fraction, val_blocks, val_guard)
        if not isinstance(load_lidar, bool) and load_lidar != "train":
            raise ValueError(
                f"data.load_lidar={load_lidar!r}: must be true (every split reads its LiDAR sweeps), false (none "
                "does) or train (only the training split: distillation, whose teacher runs only in training)"
            )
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
        #: Seconds a loader waits for a worker's batch (0: no limit); without workers there is nothing to wait for.
        self.timeout = float(timeout)
        self.shuffle_train = bool(shuffle_train)
        self.drop_last = bool(drop_last)
        self.synthetic = None if synthetic is None else dict(synthetic)
        #: The one folder the synthetic set may be generated into on first use (the default root); None: anywhere.
        self.generate_into = None if generate_into is None else Path(generate_into)
        self.val_source = str(val_source)
        self.val_fraction = float(val_fraction)
        self.val_blocks = int(val_blocks)
        self.val_guard = int(val_guard)
        self.dataset_kwargs: dict[str, Any] = {
            "version": version,
            "target_mode": target_mode,
            "image_size": None if image_size is None else tuple(int(v) for v in image_size),
            "classes": tuple(classes),
            "grid": grid,
            "cache": bool(cache),
            # checked here, so a bad data.class_map or data.label_limits fails when the config is instantiated
            "class_map": check_class_map(class_map),
            "label_limits": layout.LabelLimits.of(label_limits),
        }
        #: Which splits read their LiDAR sweeps: only when a model uses them (bev360.data.lidar,
        #: docs/distillation.md); "train" for distillation, whose teacher runs only in training.
        self.lidar_splits: tuple[str, ...] = (
            ("train", "val", "test") if load_lidar is True else ("train",) if load_lidar == "train" else ()
        )
        self.train_set: Dur360BEVDataset | None = None
        self.val_set: Dur360BEVDataset | None = None
        self.test_set: Dur360BEVDataset | None = None
        #: Frame indices of each split (``split_indices``), computed once.
        self._splits: dict[str, np.ndarray] | None = None
        self._stems: list[str] = []
        #: The train loader's position from a mid-epoch checkpoint, applied to the next train loader built.
        self._train_loader_state: dict[str, Any] | None = None

    def prepare_data(self) -> None:
        """Generate the synthetic dataset into ``root`` when asked to and nothing is there yet."""
        if self.synthetic is None or (
            _is_dataset(self.root, self.version) and not synthetic_lidar_missing(self.root, self.synthetic)
        ):
            return
        if _is_dataset(self.root, self.version):  # present; only its LiDAR sweeps are to render
            from bev360.data import synthetic

            synthetic.generate(out=self.root, **self.synthetic)
            return
        # Only into the default root, and only an empty folder or an interrupted generation (check_root).
        check_root(self.root, self.version, self.synthetic, self.generate_into or self.root)
        from bev360.data import synthetic  # the generator is optional: only needed when asked for

        synthetic.generate(out=self.root, **self.synthetic)

    def split_indices(self) -> dict[str, np.ndarray]:
        """``{"train", "val", "test"}`` → frame indices (positions in the sorted stem list), from the split pickle.

        Computed once per data module (the carving is deterministic, so every process of a DDP run gets the same).
        """
        if self._splits is None:
            # a missing or broken tree is named before the pickle is read
            self._stems = layout.check_layout(self.root, self.version)
            split = layout.read_split(layout.Layout(self.root).split_path(self.version))
            self._splits = carve_splits(
                split["train_indices"],
                split["test_indices"],
                val_source=self.val_source,
                val_fraction=self.val_fraction,
                val_blocks=self.val_blocks,
                val_guard=self.val_guard,
            )
        return self._splits

    def split_stems(self) -> dict[str, list[str]]:
        """``{"train": [...], "val": [...], "test": [...]}``: the frame stems of each split, in frame order.

        ``train`` shares no frame with ``val`` or ``test``; under ``train_holdout`` ``val`` and ``test`` share none
        either, under ``test_block`` they are the same block.
        """
        splits = self.split_indices()
        return {name: [self._stems[int(i)] for i in idx] for name, idx in splits.items()}

    def split_frames(self) -> dict[str, int]:
        """Frames per split, ``{"train": n, "val": n, "test": n}`` (what the run record keeps)."""
        return {name: int(idx.size) for name, idx in self.split_indices().items()}

    def data_fingerprint(self) -> str:
        """The data set's identity for the run record: ``sha256:<split file digest, 16 hex>/<frame count>``.

        Cheap (one small file hashed, the frames only counted): two runs with the same fingerprint split the same
        frames the same way. It does not hash the frames themselves, so it misses frames edited in place.
        """
        self.split_indices()  # checks the layout and lists the frames (once)
        digest = hashlib.sha256(layout.Layout(self.root).split_path(self.version).read_bytes()).hexdigest()
        return f"sha256:{digest[:16]}/{len(self._stems)}"

    def _dataset(self, split: str) -> Dur360BEVDataset:
        return Dur360BEVDataset(
            self.root,
            split=split,
            indices=self.split_indices()[split],
            load_lidar=split in self.lidar_splits,
            **self.dataset_kwargs,
        )

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets the stage needs: ``fit``: train + val; ``validate``: val; ``test``/``predict``: test."""
        if self.lidar_splits:
            problem = lidar_root_problem(self.root, self.version, self.synthetic)
            if problem is not None:
                raise layout.DatasetLayoutError(problem, self.root, hint=False)
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self._dataset("train")
        if stage in (None, "fit", "validate") and self.val_set is None:
            self.val_set = self._dataset("val")
        if stage in (None, "test", "predict") and self.test_set is None:
            self.test_set = self._dataset("test")

    def _loader(self, dataset: Dur360BEVDataset | None, train: bool) -> BEVDataLoader:
        if dataset is None:
            raise RuntimeError("call setup() before asking for a dataloader")
        sampler: Sampler | None
        if train:
            sampler = ResumableRandomSampler(dataset) if self.shuffle_train else None
        else:
            sampler = self._eval_sampler(dataset)
        # No `shuffle=`: Lightning reads a passed shuffle flag before the sampler to decide whether its DDP sampler
        # shuffles; the sampler (a RandomSampler or not) says it.
        return BEVDataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
            collate_fn=collate_bev,
            drop_last=self.drop_last if train else False,
            # DataLoader's timeout concerns worker processes only (without workers it must be 0)
            timeout=self.timeout if self.num_workers > 0 else 0,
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

    def train_dataloader(self) -> BEVDataLoader:
        """Shuffled (by default) loader over the ``train`` split; checkpoints keep its position within the epoch."""
        loader = self._loader(self.train_set, train=True)
        if self._train_loader_state is not None:
            trainer = self.trainer
            if trainer is not None and trainer.world_size > 1:
                # Lightning rebuilds the loader around its DistributedSampler, and the position does not carry over.
                warnings.warn(
                    "resuming in the middle of an epoch under several processes: the train loader's position is "
                    "not restored, so this epoch's remaining batches are drawn afresh (the resume is not exact); "
                    "resume from an end-of-epoch checkpoint (epoch_*.ckpt) for an exact one",
                    stacklevel=2,
                )
            loader.load_state_dict(self._train_loader_state)
            self._train_loader_state = None
        return loader

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the data module: the train loader's position when written mid-epoch.

        Lightning stores that position too, but restores its copy only into a train loader built after the loop
        state is loaded; a model whose ``configure_optimizers`` reads ``trainer.estimated_stepping_batches`` (the
        OneCycle schedule) has it built earlier, and the copy is dropped (Lightning issue #20550). The data module
        is restored before that point, so ``train_dataloader`` starts the rest of the epoch from its own copy.
        """
        trainer = self.trainer
        if trainer is None:
            return {}
        loader = trainer.train_dataloader
        # No iterator yet: nothing to resume (and the loader's state_dict would start one to read its state).
        if not isinstance(loader, BEVDataLoader) or loader._iterator is None:
            return {}
        # Between epochs (all of this epoch's batches taken, e.g. a checkpoint at validation end) there is nothing to
        # resume: the next epoch starts afresh, also when limit_train_batches ended it before the loader did.
        if trainer.fit_loop.epoch_loop.batch_progress.current.ready >= trainer.num_training_batches:
            return {}
        state = loader.state_dict()
        if state.get("_iterator_finished", True):
            return {}
        return {TRAIN_LOADER_KEY: state}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Keep a stored train-loader position for the next ``train_dataloader``."""
        state = state_dict.get(TRAIN_LOADER_KEY)
        self._train_loader_state = dict(state) if isinstance(state, Mapping) else None

    def val_dataloader(self) -> BEVDataLoader:
        """In-order loader over the ``val`` split (``val_source``); under DDP split across ranks unpadded."""
        return self._loader(self.val_set, train=False)

    def test_dataloader(self) -> BEVDataLoader:
        """In-order loader over the held-out block (``test_indices``); under DDP split across ranks unpadded."""
        return self._loader(self.test_set, train=False)

    def predict_dataloader(self) -> BEVDataLoader:
        """In-order loader over the held-out block."""
        return self._loader(self.test_set, train=False)
