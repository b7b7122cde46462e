"""Tiny writer of valid Dur360BEV trees for the data-layer tests, built only on the layout writers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from bev360.data import layout


def frame_objects(frame: int) -> list[layout.LabelObject]:
    """Deterministic labels for a frame: a few vehicles around the ego car, a pedestrian, an ignored class."""
    rng = np.random.default_rng(frame)
    objects = []
    for k in range(frame % 3):  # frames 0, 3, 6, … have no vehicles at all
        cls = ("Car", "Bus", "Truck")[k % 3]
        box = [rng.uniform(-30, 30), rng.uniform(-30, 30), -0.5, 4.5, 1.8, 1.5, rng.uniform(-np.pi, np.pi)]
        objects.append(layout.LabelObject(cls, np.array(box)))
    objects.append(layout.LabelObject("Pedestrian", np.array([3.0, 2.0, -0.8, 0.6, 0.6, 1.7, 0.0])))
    objects.append(layout.LabelObject("Cyclist", np.array([-6.0, 4.0, -0.8, 1.8, 0.6, 1.7, 0.3])))
    return objects


def frame_image(frame: int, hw: tuple[int, int]) -> np.ndarray:
    """Raw RGB frame whose pixel values encode the frame number and position (so mix-ups are visible)."""
    h, w = hw
    rows, cols = np.mgrid[0:h, 0:w]
    img = np.stack(
        ((rows * 7 + frame) % 256, (cols * 3) % 256, np.full_like(rows, (frame * 37) % 256)), axis=-1
    )
    return img.astype(np.uint8)


def write_dataset(
    root: Path,
    n_frames: int = 6,
    val: tuple[int, int] = (2, 2),
    image_hw: tuple[int, int] = (16, 32),
    version: str = "initial",
    lidar: bool = False,
    oxts: bool = False,
    objects: Callable[[int], Sequence[layout.LabelObject]] = frame_objects,
    points_per_frame: int = 8,
) -> Path:
    """Write a complete, valid tree of ``n_frames`` frames with a contiguous validation block."""
    tree = layout.Layout(root)
    first = 0 if version == "initial" else 10**9  # extended stems start with "1000"
    stems = [layout.stem(first + k) for k in range(n_frames)]
    for k, s in enumerate(stems):
        layout.write_image(tree.image_path(s), frame_image(k, image_hw))
        layout.write_labels(tree.label_path(s), objects(k))
        if lidar:
            pts = np.random.default_rng(k).normal(size=(points_per_frame, len(layout.LIDAR_FIELDS)))
            layout.write_lidar(tree.lidar_path(s), pts)
        if oxts:
            layout.write_oxts(tree.oxts_path(s), [54.77 + k * 1e-6, -1.57, 60.0, 0.01, -0.02, 1.5])
    present = ["image", "labels"] + (["ouster_points"] if lidar else []) + (["oxts"] if oxts else [])
    for modality in present:
        layout.write_timestamps(
            tree.timestamps_path(modality), [f"2023-05-01 12:00:{k:09.6f}" for k in range(n_frames)]
        )
        if modality != "image":
            layout.write_dataformat(tree.dataformat_path(modality), modality)
    layout.write_os1(tree.os1_path(), layout.default_os1_metadata())
    layout.write_split(tree.split_path(version), *layout.contiguous_split(n_frames, *val))
    layout.write_md5sums(root)
    return Path(root)
