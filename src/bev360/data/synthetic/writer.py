"""Writing a synthetic set in the Dur360BEV layout: atomic frame files, worker processes, resume, metadata.

Files are written to a temporary name and renamed into place, so a frame file that exists is complete; a
rerun renders only the frames whose files are missing or incomplete, after checking that the frames already
there come from the same seed, size and renderer.

One writer at a time: ``generate`` holds an exclusive lock on ``<root>/.bev360-synth.lock`` (``write_lock``) for
the whole write, so a second writer started on the same folder is refused (``SynthLockError``) instead of mixing
its frames with the first one's. The kernel drops the lock when its writer dies, however it dies; the file it
leaves behind (holding the dead writer's pid) is taken over by the next writer, with a warning, which finishes
the set.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from bev360.data import layout
from bev360.data.errors import DatasetLayoutError
from bev360.data.images import raw_to_upright, upright_to_raw
from bev360.data.synthetic.lidar import render_lidar
from bev360.data.synthetic.render import equirect_frame, render_frame
from bev360.data.synthetic.sampling import frame_scene
from bev360.data.synthetic.scene import Scene
from bev360.geometry.camera import REFERENCE_IMAGE_SIZE

__all__ = [
    "DEFAULT_ROOT",
    "DEFAULT_FRAMES",
    "VAL_START_FRACTION",
    "LOCK_FILE",
    "SynthLockError",
    "write_lock",
    "generate",
    "ensure_default",
    "is_complete",
    "read_back_upright",
]

#: Where the embedded synthetic set lives by default (relative to the working directory).
DEFAULT_ROOT = "data/synthetic"
#: Frames of the default set: enough for the CPU quickstart, generated in a few minutes on 2 cores.
DEFAULT_FRAMES = 480
#: Start of the held-out block as a fraction of the frames (real split: 11510 / 16407,
#: docs/reference.md#split-pickle-and-sensor-metadata).
VAL_START_FRACTION = 0.70


_TMP_PREFIX = ".tmp-"

#: The lock file of a set being written, in its root; it holds the writer's pid and goes when the write ends.
LOCK_FILE = ".bev360-synth.lock"

log = logging.getLogger(__name__)


class SynthLockError(DatasetLayoutError):
    """Another process is writing a synthetic set into the same folder."""


def _lock_pid(fd: int) -> int | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 32).decode("ascii", "replace").strip()
    return int(text) if text.isdigit() else None


@contextlib.contextmanager
def write_lock(root: str | Path) -> Iterator[Path]:
    """Hold the exclusive write lock of the set in ``root`` (created) for the block; yields the lock file.

    Raises :class:`SynthLockError` naming the folder, the lock and the writer's pid when another process holds
    it. A lock file nobody holds (its writer died) is taken over with a warning naming that writer's pid.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_FILE
    while True:
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _lock_pid(fd)
            os.close(fd)
            raise SynthLockError(
                f"{root} is being written by another synth process (pid {holder or 'unknown'}, lock {path}); "
                "wait for it to finish, or write into another --out folder",
                hint=False,
            ) from None
        # The writer that held it may have removed the file between our open and our lock: hold the live one.
        try:
            live = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            live = False
        if live:
            break
        os.close(fd)
    try:
        previous = _lock_pid(fd)
        if previous is not None:
            log.warning(
                f"{path}: taking over the lock of synth process {previous}, which is gone (its write was "
                "interrupted); this write finishes the set"
            )
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield path
    finally:
        path.unlink(missing_ok=True)  # before the lock goes: a writer waiting on this file sees it replaced
        os.close(fd)


def _atomic(path: Path, write: Callable[..., object], *args: object) -> None:
    """Write through ``write(tmp, *args)`` then rename, so a file that exists is complete."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{_TMP_PREFIX}{os.getpid()}-{path.name}")
    try:
        write(tmp, *args)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _frame_paths(tree: layout.Layout, s: str, lidar: bool) -> list[Path]:
    paths = [tree.image_path(s), tree.label_path(s), tree.oxts_path(s)]
    return paths + ([tree.lidar_path(s)] if lidar else [])


def _png_size(path: Path) -> tuple[int, int] | None:
    """(H, W) from a PNG header, or None when the file is not a PNG."""
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def _frame_missing(
    tree: layout.Layout, s: str, lidar: bool, image_size: tuple[int, int], n_points: int
) -> list[str]:
    """Modalities of frame ``s`` whose file is absent or incomplete (header, size or parse checks)."""
    missing = []
    for modality, path in zip(("image", "labels", "oxts", "ouster_points"), _frame_paths(tree, s, lidar)):
        if not path.is_file() or path.stat().st_size == 0:
            missing.append(modality)
            continue
        try:
            if modality == "image":
                ok = _png_size(path) == tuple(image_size)
            elif modality == "labels":
                ok = layout.read_labels(path) is not None
            elif modality == "oxts":
                ok = layout.read_oxts(path) is not None
            else:
                ok = path.stat().st_size == n_points * 4 * len(layout.LIDAR_FIELDS)
        except layout.DatasetFormatError:
            ok = False
        if not ok:
            missing.append(modality)
    return missing


def _render_raw(seed: int, index: int, image_size: tuple[int, int]) -> tuple[Scene, np.ndarray]:
    scene = frame_scene(seed, index)
    upright, _ = render_frame(scene, None, image_size)
    return scene, upright_to_raw(upright)


def _write_frame(
    root: str, seed: int, index: int, image_size: tuple[int, int], modalities: Sequence[str], os1: dict
) -> int:
    """Render frame ``index`` and write the files of ``modalities``; returns the index (worker entry point)."""
    tree = layout.Layout(Path(root))
    s = layout.stem(index)
    scene = frame_scene(seed, index)
    if "image" in modalities:
        upright, _ = render_frame(scene, None, image_size)
        _atomic(tree.image_path(s), layout.write_image, upright_to_raw(upright))
    if "labels" in modalities:
        _atomic(tree.label_path(s), layout.write_labels, scene.labels())
    if "oxts" in modalities:
        _atomic(tree.oxts_path(s), layout.write_oxts, scene.oxts)
    if "ouster_points" in modalities:
        _atomic(tree.lidar_path(s), layout.write_lidar, render_lidar(scene, os1))
    return index


def _worker_init() -> None:
    # Each worker is one process on one core; nested thread pools would only fight over the cores.
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _timestamps(n: int, modality: str) -> list[str]:
    """KITTI-raw style stamps at 10 Hz from a fixed start; the camera is triggered 12 ms after the sweep."""
    base = 1_686_650_400_000_000_000  # 2023-06-13 10:00:00 UTC in ns
    offset = {"image": 12_000_000, "ouster_points": 0, "labels": 0, "oxts": 4_000_000}[modality]
    out = []
    for i in range(n):
        ns = base + i * 100_000_000 + offset
        secs, frac = divmod(ns, 1_000_000_000)
        out.append(time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(secs)) + f".{frac:09d}")
    return out


def _frame_progress(enabled: bool) -> Progress:
    """The frames-done bar of a run, on stderr; ``enabled=False`` shows nothing."""
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("frames"),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )


def _check_existing(
    tree: layout.Layout, frames: int, seed: int, lidar: bool, image_size: tuple[int, int]
) -> None:
    """Refuse to mix frames of a different set (seed, size, frame count, LiDAR) into an existing folder."""
    root = tree.root
    if not tree.data_dir("image").is_dir():
        return
    stems = tree.list_stems("complete")
    extra = [s for s in stems if int(s) >= frames]
    if extra:
        raise DatasetLayoutError(
            f"{tree.data_dir('image')} already holds {len(stems)} frames (up to {extra[-1]}) but {frames} were "
            f"asked for; pass --frames {int(stems[-1]) + 1} or use a new --out folder",
            root,
            hint=False,
        )
    if (
        not lidar
        and tree.data_dir("ouster_points").is_dir()
        and any(tree.data_dir("ouster_points").iterdir())
    ):
        raise DatasetLayoutError(
            f"{tree.data_dir('ouster_points')} holds LiDAR frames; regenerate with lidar=True (--lidar) or use a "
            "new --out folder",
            root,
            hint=False,
        )
    # Re-render the first stored frame: a different seed, renderer or image size cannot give the same bytes.
    for s in stems:
        path = tree.image_path(s)
        if _png_size(path) is None:
            continue
        stored = layout.read_image(path) if _png_size(path) == tuple(image_size) else None
        _, raw = _render_raw(seed, int(s), image_size)
        if stored is None or not np.array_equal(stored, raw):
            raise DatasetLayoutError(
                f"{path} was not generated with seed={seed}, image_size={tuple(image_size)} by this renderer; "
                f"regenerate into a new --out folder",
                root,
                hint=False,
            )
        return


def is_complete(root: str | Path, frames: int | None = None, check_md5: bool = True) -> bool:
    """True when ``root`` is a finished synthetic set: layout valid, ``frames`` frames, md5sums matching."""
    tree = layout.Layout(Path(root))
    try:
        stems = layout.check_layout(
            tree.root, "initial", require_lidar=tree.data_dir("ouster_points").is_dir()
        )
        if frames is not None and len(stems) != frames:
            return False
        if not tree.md5_path().is_file():
            return False
        return not (check_md5 and layout.check_md5sums(tree.root))
    except (DatasetLayoutError, OSError):
        return False


def _val_block(frames: int, val_fraction: float) -> tuple[int, int]:
    val_len = min(frames - 1, max(1, round(frames * val_fraction)))
    val_start = min(int(VAL_START_FRACTION * frames), frames - val_len)
    return val_start, val_len


def generate(
    out: str | Path,
    frames: int,
    seed: int = 0,
    lidar: bool = False,
    val_fraction: float = 0.1,
    image_size: tuple[int, int] = REFERENCE_IMAGE_SIZE,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Write (or finish) a synthetic Dur360BEV set of ``frames`` frames in the official layout; returns its root."""
    frames, seed, workers = int(frames), int(seed), int(workers)
    image_size = (int(image_size[0]), int(image_size[1]))
    if frames < 2:
        raise ValueError(f"frames must be >= 2 (one training and one held-out frame), got {frames}")
    if frames > 10**6:
        raise ValueError(f"frames={frames} does not fit the initial release's 0000xxxxxx stems (max 1000000)")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    if image_size[1] != 2 * image_size[0] or image_size[0] % 2 or image_size[0] < 16:
        raise ValueError(f"image_size must be (H, 2H) with even H >= 16, like (640, 1280); got {image_size}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    root = Path(out)
    tree = layout.Layout(root)
    with write_lock(root) as lock:
        _check_existing(tree, frames, seed, lidar, image_size)
        for modality in layout.MODALITIES:  # leftovers of an interrupted run
            folder = tree.data_dir(modality)
            if folder.is_dir():
                for p in folder.glob(f"{_TMP_PREFIX}*"):
                    p.unlink()
        os1 = layout.default_os1_metadata()
        n_points = int(os1["data_format"]["pixels_per_column"]) * int(os1["data_format"]["columns_per_frame"])
        jobs = []
        for i in range(frames):
            missing = _frame_missing(tree, layout.stem(i), lidar, image_size, n_points)
            if missing:
                jobs.append((str(root), seed, i, image_size, tuple(missing), os1))
        with _frame_progress(enabled=progress and bool(jobs)) as bar:
            task = bar.add_task("synth", total=len(jobs))
            if workers == 1 or len(jobs) <= 1:
                for job in jobs:
                    _write_frame(*job)
                    bar.advance(task)
            else:
                # spawn: a forked child of a process that already ran torch ops can deadlock in its thread pool.
                ctx = multiprocessing.get_context("spawn")
                with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init) as pool:
                    # The workers only render and write; the parent advances the one bar as their frames land.
                    for _ in pool.imap_unordered(_star_write_frame, jobs):
                        bar.advance(task)

        modalities = ["image", "labels", "oxts"] + (["ouster_points"] if lidar else [])
        for modality in modalities:
            _atomic(tree.timestamps_path(modality), layout.write_timestamps, _timestamps(frames, modality))
            if modality != "image":
                _atomic(tree.dataformat_path(modality), layout.write_dataformat, modality)
        train, test = layout.contiguous_split(frames, *_val_block(frames, val_fraction))
        _atomic(tree.split_path("initial"), layout.write_split, train, test)
        _atomic(tree.os1_path(), layout.write_os1, os1)
        # Absolute: the md5 list is written relative to it. The lock file is no part of the set.
        resolved = root.resolve()
        files = [
            p
            for p in resolved.rglob("*")
            if p.is_file() and p.name != lock.name and p != layout.Layout(resolved).md5_path()
        ]
        layout.write_md5sums(resolved, files)
    return root


def _star_write_frame(args: tuple) -> int:
    return _write_frame(*args)


def ensure_default(
    root: str | Path = DEFAULT_ROOT, frames: int = DEFAULT_FRAMES, seed: int = 0, **kwargs
) -> Path:
    """Return ``root`` once it holds a complete synthetic set of ``frames`` frames, generating what is missing."""
    if is_complete(root, frames):
        return Path(root)
    return generate(root, frames, seed=seed, **kwargs)


def read_back_upright(root: str | Path, index: int) -> np.ndarray:
    """Upright RGB frame of ``index`` as stored (raw PNG → ``raw_to_upright``), for checks and viewers."""
    tree = layout.Layout(Path(root))
    return raw_to_upright(layout.read_image(tree.image_path(layout.stem(index))))


def write_equirect(
    root: str | Path,
    seed: int = 0,
    height: int = 512,
    out: str | Path | None = None,
    frames: int | None = None,
    progress: bool = True,
    lens_vignetting: bool = False,
) -> Path:
    """Ray-cast 2:1 equirectangular panoramas (``height`` × 2·``height``) of a generated set's frames.

    Each frame ``<stem>`` of ``root`` is rendered again from ``(seed, index)`` with the panorama camera
    (:func:`~bev360.data.synthetic.render.render_equirect`) and written as ``out/<stem>.png`` (default
    ``root/equirect``), atomically; frames whose panorama exists are skipped, so an interrupted run resumes. The
    set must have been generated with ``seed``: frame 0's label file is compared with the one that seed gives,
    and a mismatch is refused (the panoramas would show other scenes than the labels). ``lens_vignetting``
    darkens each direction as the frames' lens darkens the pixel that sees it.
    """
    tree = layout.Layout(Path(root))
    stems = tree.list_stems("complete")
    if not stems:
        raise DatasetLayoutError(
            f"{tree.data_dir('image')} holds no frames; generate the set first with `python -m bev360.data synth`",
            root,
            hint=False,
        )
    with tempfile.TemporaryDirectory() as tmp:
        expected = Path(tmp) / "labels.txt"
        layout.write_labels(expected, frame_scene(seed, int(stems[0])).labels())
        stored = tree.label_path(stems[0])
        if not stored.is_file() or stored.read_bytes() != expected.read_bytes():
            raise ValueError(
                f"{stored} is not the label file seed {seed} gives for frame {stems[0]}: {root} was generated "
                "with another seed (pass the one `synth --seed` used) or is not a synthetic set"
            )
    folder = Path(out) if out is not None else tree.root / "equirect"
    todo = [
        s
        for s in stems[: frames if frames is not None else len(stems)]
        if not (folder / f"{s}.png").is_file()
    ]
    with _frame_progress(progress) as bar:
        task = bar.add_task("panoramas", total=len(todo))
        for s in todo:
            pano = equirect_frame(seed, int(s), (int(height), 2 * int(height)), lens_vignetting)
            _atomic(folder / f"{s}.png", layout.write_image, pano)
            bar.advance(task)
    return folder
