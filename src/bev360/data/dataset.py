"""The Dur360BEV dataset: upright dual-fisheye image + BEV targets per frame, camera-only by default.

Facts: docs/reference.md (#dataset-layout: layout, split pickle; #reference-loader: loader behaviour and its
quirks). Differences from the reference, on purpose: ``len`` is the number of split items, not timestamp lines
(#quirk-length-counts-timestamp-lines); empty frames give ``boxes`` of shape (0, 7), not (0, 9)
(#quirk-empty-frame-box-shape); LiDAR and oxts are read only when asked (#quirk-lidar-loaded-every-sample).

Construction reads every label file of the split once: each line must pass the plausibility check
(``layout.LabelLimits``), so a bad line stops the run before training with its file and line, and the class
names are counted, so names the class map does not list are reported in one warning per split
(``UnknownLabelClassWarning``) instead of silently emptying targets frame after frame. The scan costs about
0.2 ms per frame (90 ms for the 480-frame synthetic set on a busy 2-core machine; some 3 s for the 16,407 frames
of the initial release, more from a cold disk), and unlike counting during the first epoch it needs no
bookkeeping across loader workers and reports before training starts. A frame that fails later (a corrupt PNG,
a file changed since) raises ``FrameLoadError`` naming its stem, split and file.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from bev360.data import layout
from bev360.data.errors import FrameLoadError, UnknownLabelClassWarning
from bev360.data.images import raw_to_upright
from bev360.data.targets import (
    CLASS_GROUPS,
    MODES,
    ClassMap,
    check_class_map,
    class_boxes,
    describe_unknown,
    rasterize_labels,
    unknown_classes,
)
from bev360.geometry.grid import BEVGrid

SPLITS = ("train", "val", "test", "all")
#: The split pickle's blocks. The reference calls its only held-out block ``test_indices`` and validates on it
#: (docs/reference.md#split-pickle-and-sensor-metadata), so without explicit ``indices`` the ``val`` split is that
#: block, as is ``test``; the data module carves a validation set apart from it (``carve_splits``).
_SPLIT_KEY = {"train": "train_indices", "val": "test_indices", "test": "test_indices"}

#: Where the validation frames come from (``data.val_source``): ``train_holdout`` carves blocks out of the
#: training frames (docs/validation.md); ``test_block`` validates on the held-out test block, as the reference.
VAL_SOURCES = ("train_holdout", "test_block")


def carve_splits(
    train_indices: np.ndarray,
    test_indices: np.ndarray,
    val_source: str = "train_holdout",
    val_fraction: float = 0.1,
    val_blocks: int = 4,
    val_guard: int = 15,
) -> dict[str, np.ndarray]:
    """The ``train`` / ``val`` / ``test`` frame indices of a split pickle's two blocks (docs/validation.md).

    ``test`` is always the held-out block (``test_indices``). Under ``test_block`` (the reference protocol) ``val``
    is that same block and ``train`` every training frame. Under ``train_holdout`` ``val`` is
    ``round(val_fraction × training frames)`` frames (at least one) in ``min(val_blocks, that count)`` contiguous
    blocks of equal size (±1), and ``train`` the rest of the training frames less a guard of ``val_guard`` frames
    either side of every val block:

    * The blocks are evenly spaced over the sorted training frames: block ``j`` of ``k`` is centred on position
      ``(j + ½) · n / k``. No random generator is involved, so the same pickle always gives the same split.
    * A block is a run of consecutive frame numbers: one that would reach across a gap in the training frames
      (the held-out block sits between training frames) is slid into the stretch that holds its centre, so it
      is never two pieces either side of the test block (unless that stretch is too short to hold it).
    * Neighbouring frames of a drive show almost the same scene, so a training frame next to a val frame would
      leak it; every training frame within ``val_guard`` frame numbers of a val frame is dropped from ``train``
      (it is in no split).

    Raises ValueError naming ``data.val_source`` / ``data.val_fraction`` / ``data.val_blocks`` /
    ``data.val_guard`` for a bad value, or for a carving that leaves no training frame.
    """
    train = np.asarray(train_indices, dtype=np.int64).reshape(-1)
    test = np.asarray(test_indices, dtype=np.int64).reshape(-1)
    check_val_options(val_source, val_fraction, val_blocks, val_guard)
    if val_source == "test_block":
        return {"train": train, "val": test, "test": test}
    n = int(train.size)
    n_val = max(1, round(float(val_fraction) * n))
    if n == 0 or n_val >= n:
        raise ValueError(
            f"data.val_fraction={val_fraction!r}: {n} training frame(s) cannot give {n_val} validation frame(s) "
            "and keep any for training; lower data.val_fraction, or validate on the held-out block with "
            "data.val_source=test_block (for very small sets)"
        )
    k = min(int(val_blocks), n_val)
    sizes = [n_val // k + (1 if j < n_val % k else 0) for j in range(k)]
    # Stretches of consecutive frame numbers, as [start, end) positions in `train`.
    breaks = np.flatnonzero(np.diff(train) != 1) + 1
    stretch_starts = np.concatenate(([0], breaks))
    stretch_ends = np.concatenate((breaks, [n]))
    is_val = np.zeros(n, dtype=bool)
    for j, size in enumerate(sizes):
        centre = (2 * j + 1) * n / (2 * k)
        start = min(max(round(centre - size / 2), 0), n - size)
        s = int(np.searchsorted(stretch_ends, int(centre), side="right"))
        lo, hi = int(stretch_starts[s]), int(stretch_ends[s])
        if hi - lo >= size:  # keep the block inside the stretch of its centre
            start = min(max(start, lo), hi - size)
        is_val[start : start + size] = True
    val = train[is_val]
    # Distance of each training frame to the nearest val frame, in frame numbers.
    right = np.searchsorted(val, train).clip(max=val.size - 1)
    left = (right - 1).clip(min=0)
    distance = np.minimum(np.abs(train - val[right]), np.abs(train - val[left]))
    kept = train[~is_val & (distance > int(val_guard))]
    if kept.size == 0:
        raise ValueError(
            f"data.val_guard={val_guard!r}: the guard gaps around the {k} validation block(s) leave none of the "
            f"{n} training frames; lower data.val_guard or data.val_fraction, or use data.val_source=test_block"
        )
    return {"train": kept, "val": val, "test": test}


def check_val_options(val_source: Any, val_fraction: Any, val_blocks: Any, val_guard: Any) -> None:
    """Refuse a bad ``data.val_source`` / ``val_fraction`` / ``val_blocks`` / ``val_guard``, naming the key."""
    if val_source not in VAL_SOURCES:
        raise ValueError(
            f"data.val_source={val_source!r}: expected one of {', '.join(VAL_SOURCES)} (train_holdout: validate "
            "on blocks carved from the training frames; test_block: on the held-out test block, as the reference)"
        )
    if (
        isinstance(val_fraction, bool)
        or not isinstance(val_fraction, (int, float))
        or not 0.0 < float(val_fraction) <= 0.5
    ):
        raise ValueError(
            f"data.val_fraction={val_fraction!r}: must be a fraction of the training frames in (0, 0.5], "
            "e.g. data.val_fraction=0.1"
        )
    for key, value, least, meaning in (
        ("val_blocks", val_blocks, 1, "how many contiguous validation blocks"),
        ("val_guard", val_guard, 0, "frames dropped from training either side of each validation block"),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise ValueError(f"data.{key}={value!r}: must be a whole number >= {least} ({meaning})")


def _as_grid(grid: BEVGrid | Mapping[str, Any] | None) -> BEVGrid:
    if grid is None or isinstance(grid, BEVGrid):
        return grid or BEVGrid()
    if isinstance(grid, Mapping):
        return BEVGrid(**{k: v for k, v in grid.items() if k != "_target_"})
    raise TypeError(f"grid must be a BEVGrid or a mapping of its fields, got {type(grid).__name__}")


def _as_image_size(image_size: Sequence[int] | None) -> tuple[int, int] | None:
    if image_size is None:
        return None
    size = tuple(int(v) for v in image_size)
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"image_size must be (height, width) with positive values, got {image_size}")
    return size


class Dur360BEVDataset(Dataset):
    """Frames of one split of a Dur360BEV root; validates the layout on construction.

    Items: ``image`` float32 (3, H, W) in [0, 1], upright (640 × 1280 for the real data, or ``image_size``);
    ``bev_seg`` (len(classes), R, C), ``center`` (1, R, C), ``offset`` (2, R, C) float32; ``boxes`` float32
    (N, 7) vehicle boxes; ``stem`` str; ``index`` int (position in the sorted stem list, the split-pickle
    index); ``points`` float32 (N, 9) if ``load_lidar``; ``oxts`` float64 (6,) if ``load_oxts`` (float64 keeps
    GPS precision, docs/reference.md#quirk-gps-stored-as-float32).

    ``cache=True`` keeps every item after its first load (the resized image as uint8, the targets as rasterised)
    and serves later epochs from memory: for small sets (the synthetic default needs about 1 MB per frame at
    256 × 512) on machines where decoding competes with training for the cores. Each loader worker holds the
    items it loaded, so pair it with ``persistent_workers``. Items share their cached tensors: do not modify
    them in place.

    ``indices`` (positions in the sorted stem list) replaces the split pickle's block: the data module passes its
    carved ``train`` / ``val`` frames (``carve_splits``), and ``split`` then only names them in messages.

    ``class_map`` (label name → class group or None; default ``targets.DEFAULT_CLASS_MAP``) and ``label_limits``
    (``layout.LabelLimits`` or a mapping of its fields) are the config's ``data.class_map`` and
    ``data.label_limits``. After construction ``class_counts`` holds the objects per label name in the split and
    ``unknown_classes`` those the class map does not list.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        version: str = "initial",
        load_lidar: bool = False,
        load_oxts: bool = False,
        target_mode: str = "legacy",
        classes: Sequence[str] = ("vehicle",),
        image_size: Sequence[int] | None = None,
        grid: BEVGrid | Mapping[str, Any] | None = None,
        cache: bool = False,
        class_map: ClassMap | None = None,
        label_limits: layout.LabelLimits | Mapping[str, Any] | None = None,
        indices: Sequence[int] | np.ndarray | None = None,
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
        if version not in layout.VERSIONS:
            raise ValueError(f"unknown dataset version {version!r}; expected one of {layout.VERSIONS}")
        if target_mode not in MODES:
            raise ValueError(f"unknown target_mode {target_mode!r}; expected one of {MODES}")
        self.classes = tuple(classes)
        unknown = [c for c in self.classes if c not in CLASS_GROUPS]
        if not self.classes or unknown or len(set(self.classes)) != len(self.classes):
            raise ValueError(
                f"classes must be distinct groups from {tuple(CLASS_GROUPS)}, got {self.classes}"
            )
        self.layout = layout.Layout(Path(root))
        self.split, self.version = split, version
        self.load_lidar, self.load_oxts = bool(load_lidar), bool(load_oxts)
        self.target_mode = target_mode
        self.image_size = _as_image_size(image_size)
        self.grid = _as_grid(grid)
        self.cache = bool(cache)
        self.class_map = check_class_map(class_map)
        self.label_limits = layout.LabelLimits.of(label_limits)
        self._items: dict[int, dict[str, Any]] = {}

        self.stems = layout.check_layout(
            self.layout.root,
            version,
            require_lidar=self.load_lidar,
            require_oxts=self.load_oxts,
            require_split=split != "all" and indices is None,
        )
        if indices is not None:
            # the data module's carved split (carve_splits); `split` only names it
            self.indices = np.asarray(indices, dtype=np.int64).reshape(-1)
            if self.indices.size and (self.indices.min() < 0 or self.indices.max() >= len(self.stems)):
                raise ValueError(
                    f"indices of the {split!r} split run from {int(self.indices.min())} to "
                    f"{int(self.indices.max())}, outside the {len(self.stems)} frames of {self.layout.root}"
                )
        elif split == "all":
            self.indices = np.arange(len(self.stems), dtype=np.int64)
        else:
            split_path = self.layout.split_path(version)
            self.indices = layout.read_split(split_path)[_SPLIT_KEY[split]]
            if self.indices.size and self.indices.max() >= len(self.stems):
                raise layout.DatasetLayoutError(
                    f"{split_path}: {_SPLIT_KEY[split]} index {int(self.indices.max())} is out of range for "
                    f"{len(self.stems)} frames",
                    self.layout.root,
                )
        self.class_counts = self._count_classes()
        self.unknown_classes = unknown_classes(self.class_counts, self.class_map)
        if self.unknown_classes:
            n = sum(self.unknown_classes.values())
            warnings.warn(
                f"{n} labelled object(s) in the {split!r} split of {self.layout.root} have a class name that the "
                f"class map (data.class_map) does not list, and are ignored: "
                f"{describe_unknown(self.unknown_classes, self.class_map)}. Map each name to a class group "
                f"(e.g. +data.class_map.{next(iter(self.unknown_classes))}=vehicle) or to null to ignore it "
                "without this warning",
                UnknownLabelClassWarning,
                stacklevel=2,
            )

    def _count_classes(self) -> Counter[str]:
        """Objects per label name over the split; checks every line (errors name the file and line)."""
        counts: Counter[str] = Counter()
        for index in self.indices:
            path = self.layout.label_path(self.stems[int(index)])
            counts.update(obj.cls for obj in layout.read_labels(path, self.label_limits))
        return counts

    def __len__(self) -> int:
        return int(self.indices.size)

    def _load_image(self, stem: str) -> torch.Tensor:
        """(3, H, W) uint8, upright, resized to ``image_size``."""
        img = raw_to_upright(layout.read_image(self.layout.image_path(stem)))
        if self.image_size is not None:
            h, w = self.image_size
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)

    def __getitem__(self, i: int) -> dict[str, Any]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"item {i} out of range for the {self.split!r} split of {n} frames")
        index = int(self.indices[i])
        item = self._items.get(index) if self.cache else None
        if item is None:
            item = self._load(index)
            if self.cache:
                self._items[index] = item
        return {**item, "image": item["image"].float().div_(255.0)}

    def _load(self, index: int) -> dict[str, Any]:
        """Frame ``index`` of the sorted stems, image still uint8; any failure → FrameLoadError naming it."""
        stem = self.stems[index]
        path = self.layout.label_path(stem)  # the file being read, for the error
        try:
            objects = layout.read_labels(path, self.label_limits)
            targets = rasterize_labels(
                objects, mode=self.target_mode, classes=self.classes, grid=self.grid, class_map=self.class_map
            )
            boxes = class_boxes(objects, "vehicle", self.class_map).astype(np.float32)
            path = self.layout.image_path(stem)
            item: dict[str, Any] = {
                "image": self._load_image(stem),
                "bev_seg": torch.from_numpy(targets["bev_seg"]),
                "center": torch.from_numpy(targets["center"]),
                "offset": torch.from_numpy(targets["offset"]),
                "boxes": torch.from_numpy(boxes),
                "stem": stem,
                "index": index,
            }
            if self.load_lidar:
                path = self.layout.lidar_path(stem)
                item["points"] = torch.from_numpy(layout.read_lidar(path))
            if self.load_oxts:
                path = self.layout.oxts_path(stem)
                item["oxts"] = torch.from_numpy(layout.read_oxts(path))
        except MemoryError:
            raise
        except Exception as err:
            raise FrameLoadError(
                f"frame {stem} of the {self.split!r} split could not be loaded from {path}: "
                f"{type(err).__name__}: {err}. Fix or regenerate that file; `python -m bev360.data verify "
                f"{self.layout.root}` checks the layout, every label line and the md5 sums",
                stem=stem,
                split=self.split,
                path=path,
                index=index,
            ) from err
        return item

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={str(self.layout.root)!r}, split={self.split!r}, version={self.version!r}, "
            f"frames={len(self)}, target_mode={self.target_mode!r})"
        )


#: Keys whose per-item sizes vary and so stay lists in a batch.
_LIST_KEYS = ("boxes", "stem", "points")


def collate_bev(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Batch dataset items: stack fixed-size tensors, keep ``boxes``/``stem``/``points`` as lists."""
    if not items:
        raise ValueError("collate_bev got an empty batch")
    keys = set(items[0])
    for k, item in enumerate(items[1:], start=1):
        if set(item) != keys:
            raise ValueError(f"batch item {k} has keys {sorted(item)}, item 0 has {sorted(keys)}")
    batch: dict[str, Any] = {}
    for key in items[0]:
        values = [item[key] for item in items]
        if key in _LIST_KEYS:
            batch[key] = values
        elif key == "index":
            batch[key] = torch.as_tensor(values, dtype=torch.int64)
        elif isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(f"cannot stack {key!r}: items have shapes {sorted(shapes)}")
            batch[key] = torch.stack(values)
        else:
            batch[key] = values
    return batch
