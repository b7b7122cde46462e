"""The frames ``python -m bev360.predict`` runs on: one image, a folder of images or a video, as network inputs.

An input is one of:

* an image file (any extension in ``IMAGE_EXTENSIONS``, the formats OpenCV decodes);
* a folder: its image files (not its sub-folders), sorted by name; other files are listed in the log and left out;
* any other file is read as a video with ``cv2.VideoCapture`` (mp4, avi, mov, mkv, …: what the installed FFmpeg
  backend reads); its frames are named ``<video-stem>_<frame number, 6 digits>`` and its frame rate is the
  container's.

Each frame is made into the network input exactly as ``Dur360BEVDataset`` makes a stored frame, so a frame of the
dataset gives the same tensor either way:

* ``input_format="dual_fisheye"``: the frame as the camera records it and the dataset stores it (two square lens
  images side by side, e.g. 1280 × 640) → ``raw_to_upright`` → ``cv2.resize(..., INTER_AREA)`` to the model's
  ``image_size`` → float32 / 255;
* ``input_format="equirect"``: a 2:1 equirectangular panorama (e.g. 2048 × 1024) → remapped through the camera
  model by ``bev360.geometry.equirect.equirect_to_upright`` to the upright frame the camera records
  (``equirect_frame_size``: the camera's own frame size ``camera.image_size``, e.g. 640 × 1280, or the network's
  ``image_size`` where that is larger) → ``cv2.resize(..., INTER_AREA)`` to ``image_size`` → float32 / 255.
  This is the recorded frame's pipeline: a stored frame is the camera's full-size frame shrunk by area
  averaging, so each network pixel averages the scene over its whole footprint. Remapping the panorama straight
  at the network size would take one bilinear sample per network pixel instead (a 64 × 128 input from a
  2048 × 1024 panorama skips most of the panorama's pixels and aliases fine detail). The camera's frame size
  is the fixed choice, not one derived from the panorama: it is the frame the camera records (the size of
  Dur360BEV's stored frames), and it bounds the work per frame whatever the panorama's size (a panorama coarser
  than that frame is interpolated up, then averaged down).

Both layouts are 2:1, and any 2:1 resolution is accepted. A frame of another shape is an error
(``FrameShapeError``) naming the file, its size and the layouts expected; an input with no frame at all is an
error (``EmptyInputError``, a missing path ``FileNotFoundError``), each naming the path. An image file OpenCV
cannot decode is not an error: its item carries the reason instead of an image, ``collate_frames`` moves it to
the batch's ``skipped`` list, and the prediction writer warns about it and counts it.

A frame may hold at most ``max_pixels`` pixels (``MAX_FRAME_PIXELS`` by default; predict's ``max_pixels=``). Image
files are checked from their headers (``bev360.data.layout.image_header_size``) before anything is decoded, and
a larger one is an error (``FrameTooLargeError``) naming the file, its size and the option: a small PNG can
declare 20000 × 10000 pixels, 600 MB once decoded. An image whose header cannot be read is checked once decoded
(it is then skipped like an undecodable file), a video on its first frame.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset

from bev360.data.images import raw_to_upright
from bev360.data.layout import image_header_size
from bev360.errors import UserError
from bev360.geometry.camera import DualFisheyeCamera
from bev360.geometry.equirect import equirect_to_upright

__all__ = [
    "IMAGE_EXTENSIONS",
    "INPUT_FORMATS",
    "DISPLAY_WIDTH",
    "InputError",
    "EmptyInputError",
    "FrameShapeError",
    "FrameTooLargeError",
    "MAX_FRAME_PIXELS",
    "check_frame_pixels",
    "FrameSource",
    "open_source",
    "check_frame_shape",
    "equirect_frame_size",
    "to_network_input",
    "video_stem",
    "PredictFrames",
    "PredictVideoFrames",
    "collate_frames",
    "PredictDataModule",
]

log = logging.getLogger(__name__)

#: File extensions (lower case) read as images; the still-image formats OpenCV's ``imdecode`` reads.
IMAGE_EXTENSIONS = (
    ".png",
    ".jpg",
    ".jpeg",
    ".jpe",
    ".jp2",
    ".bmp",
    ".dib",
    ".webp",
    ".avif",
    ".tif",
    ".tiff",
    ".pbm",
    ".pgm",
    ".ppm",
    ".pxm",
    ".pnm",
    ".sr",
    ".ras",
    ".exr",
    ".hdr",
    ".pic",
)
#: The two frame layouts predict takes.
INPUT_FORMATS = ("dual_fisheye", "equirect")
#: Widest input frame kept for the pictures, in pixels; wider frames are shrunk (``INTER_AREA``) for display only.
DISPLAY_WIDTH = 1024
#: Digits of the frame number in a video frame's stem.
VIDEO_FRAME_DIGITS = 6
#: Most pixels an input frame may hold by default: 64 Mpx, an 8192 × 4096 panorama twice over (about 200 MB
#: decoded, and as much again for the RGB copy); a Dur360BEV frame is 0.8 Mpx.
MAX_FRAME_PIXELS = 1 << 26

_LAYOUTS = (
    "dual_fisheye: the raw camera frame, two square lens images side by side, twice as wide as tall (e.g. "
    "1280 × 640); equirect: an equirectangular panorama, twice as wide as tall (e.g. 2048 × 1024)"
)

InputKind = Literal["images", "video"]


class InputError(ValueError):
    """The predict input cannot be used as given; nothing more is predicted."""


class EmptyInputError(InputError):
    """The input holds no frame: an empty folder, a folder without image files, a video without frames."""


class FrameShapeError(InputError):
    """A frame is not 2:1, the shape of both input layouts."""


class FrameTooLargeError(InputError, UserError):
    """A frame holds (or its header declares) more pixels than ``max_pixels``; nothing was decoded."""


def _too_large(name: str, size: tuple[int, int], max_pixels: int, what: str = "is") -> str:
    w, h = size
    return (
        f"{name}: the frame {what} {w} × {h} pixels (W × H, {w * h} pixels), over max_pixels={max_pixels}; "
        f"shrink it, or raise the limit with max_pixels={w * h} if the memory is there"
    )


def check_frame_pixels(path: str | Path, max_pixels: int = MAX_FRAME_PIXELS) -> None:
    """Refuse an image file whose header declares more than ``max_pixels`` pixels, before it is decoded.

    Raises ``FrameTooLargeError`` naming the file, its size and the option; a header that cannot be read passes
    (the frame is checked again once decoded).
    """
    size = image_header_size(path)
    if size is not None and size[0] * size[1] > max_pixels:
        raise FrameTooLargeError(_too_large(str(path), size, max_pixels, what="declares"))


@dataclass(frozen=True)
class FrameSource:
    """What an input path holds, found by ``open_source`` without decoding any image.

    ``kind`` is ``"images"`` (``files``: the image files, sorted) or ``"video"`` (``fps``: the container's frame
    rate, None when it reports none; ``frame_count``: the container's frame count, a hint only, None when it
    reports none; ``frame_size``: (width, height) of its first frame). ``ignored`` are the files of a folder
    that are not images.
    """

    path: Path
    kind: InputKind
    files: tuple[Path, ...] = ()
    fps: float | None = None
    frame_count: int | None = None
    frame_size: tuple[int, int] | None = None
    ignored: tuple[Path, ...] = ()

    @property
    def is_video(self) -> bool:
        return self.kind == "video"


def open_source(path: str | Path) -> FrameSource:
    """Find the frames of ``path`` (an image file, a folder of images or a video); refuses an empty input.

    Raises ``FileNotFoundError`` for a missing path, ``EmptyInputError`` for a folder without image files or a
    file that is neither an image (by extension) nor a video OpenCV opens and reads a frame from. Two files of
    a folder with the same stem (``a.png``, ``a.jpg``) would write the same outputs: an ``InputError`` names them.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(
            f"input={path}: no such file or folder; pass an image, a folder of images or a video file"
        )
    if path.is_dir():
        entries = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
        files = tuple(p for p in entries if p.suffix.lower() in IMAGE_EXTENSIONS)
        ignored = tuple(p for p in entries if p.suffix.lower() not in IMAGE_EXTENSIONS)
        if not files:
            found = (
                f"it holds {len(ignored)} other file(s), e.g. {ignored[0].name}" if ignored else "it is empty"
            )
            raise EmptyInputError(
                f"input={path}: the folder holds no image file ({found}); images end in one of "
                f"{' '.join(IMAGE_EXTENSIONS)}. Pass a video file itself, not its folder"
            )
        by_stem: dict[str, Path] = {}
        for p in files:
            if p.stem in by_stem:
                raise InputError(
                    f"input={path}: {by_stem[p.stem].name} and {p.name} have the same stem, so they would "
                    "write the same <stem>.npz and <stem>.png; rename one or move it to another folder"
                )
            by_stem[p.stem] = p
        if ignored:
            log.info(
                f"input={path}: {len(ignored)} file(s) that are not images are left out: "
                + ", ".join(p.name for p in ignored[:5])
                + (" …" if len(ignored) > 5 else "")
            )
        return FrameSource(path=path, kind="images", files=files, ignored=ignored)
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        return FrameSource(path=path, kind="images", files=(path,))
    return _open_video(path)


def _open_video(path: Path) -> FrameSource:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise EmptyInputError(
                f"input={path}: OpenCV cannot open it as a video, and it is no image (images end in one of "
                f"{' '.join(IMAGE_EXTENSIONS)}); pass an image, a folder of images or a video file OpenCV reads"
            )
        ok, frame = cap.read()
        if not ok or frame is None:
            raise EmptyInputError(f"input={path}: the video has no frame OpenCV can read")
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    return FrameSource(
        path=path,
        kind="video",
        fps=fps if math.isfinite(fps) and fps > 0 else None,
        frame_count=count if count > 0 else None,
        frame_size=(int(frame.shape[1]), int(frame.shape[0])),
    )


def check_frame_shape(shape: Sequence[int], name: str, input_format: str) -> None:
    """Refuse a frame (array shape (h, w, …)) that is not 2:1, naming it (``name``), its size and the layouts.

    ``dual_fisheye`` needs w = 2h exactly (two square lens images); ``equirect`` takes w = 2h ± 1 (odd stitcher
    sizes, as ``bev360.geometry.equirect.check_equirect_shape``).
    """
    h, w = int(shape[0]), int(shape[1])
    slack = 1 if input_format == "equirect" else 0
    if h < 2 or abs(w - 2 * h) > slack:
        raise FrameShapeError(
            f"{name}: the frame is {w} × {h} (W × H), not 2:1; input_format={input_format} expects a 2:1 frame. "
            f"The layouts: {_LAYOUTS}. Pick the input_format that matches, or convert the frames"
        )


def equirect_frame_size(camera: DualFisheyeCamera, image_size: Sequence[int]) -> tuple[int, int]:
    """(H, W) of the upright frame a panorama is remapped to before ``INTER_AREA`` brings it to ``image_size``.

    The camera's own frame size ``camera.image_size`` (the frame it records, e.g. 640 × 1280), or ``image_size``
    (the network's (H, W)) along any axis where that is larger: a frame is only ever shrunk to the network size,
    never enlarged.
    """
    cam_h, cam_w = camera.image_size
    return max(int(cam_h), int(image_size[0])), max(int(cam_w), int(image_size[1]))


def to_network_input(
    rgb: np.ndarray,
    input_format: str,
    image_size: tuple[int, int],
    camera: DualFisheyeCamera | None = None,
    name: str = "frame",
) -> torch.Tensor:
    """An RGB uint8 (h, w, 3) frame → the network input (3, H, W) float32 in [0, 1] at ``image_size`` (H, W).

    ``dual_fisheye``: ``raw_to_upright``, then ``cv2.resize(..., INTER_AREA)``, then / 255, as
    ``Dur360BEVDataset`` does. ``equirect`` (``camera`` is required): ``equirect_to_upright`` to the camera's
    frame size (``equirect_frame_size``), then ``cv2.resize(..., INTER_AREA)`` to ``image_size``, then / 255, the
    pipeline of a recorded frame (module docstring). ``name`` (the file) is named by the error for a frame that
    is not 2:1.
    """
    if input_format not in INPUT_FORMATS:
        raise ValueError(f"input_format={input_format!r}: expected one of {INPUT_FORMATS}")
    check_frame_shape(rgb.shape, name, input_format)
    h, w = image_size
    if input_format == "dual_fisheye":
        upright = raw_to_upright(rgb)
        upright = cv2.resize(upright, (w, h), interpolation=cv2.INTER_AREA)
    else:
        if camera is None:
            raise ValueError("input_format=equirect needs the model's camera to remap the panorama")
        full = equirect_frame_size(camera, image_size)
        upright = np.asarray(equirect_to_upright(rgb, camera, full))
        if upright.dtype != np.uint8 or upright.shape != (*full, 3):
            raise TypeError(
                f"equirect_to_upright returned {upright.dtype} {upright.shape}, expected uint8 {(*full, 3)}"
            )
        if full != (h, w):
            upright = cv2.resize(upright, (w, h), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(upright)).permute(2, 0, 1).float().div_(255.0)


def display_copy(rgb: np.ndarray, width: int = DISPLAY_WIDTH) -> np.ndarray:
    """The frame for the pictures: as it is, or shrunk (``INTER_AREA``) to ``width`` pixels when wider."""
    h, w = rgb.shape[:2]
    if w <= width:
        return rgb
    return cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def video_stem(path: Path, frame: int) -> str:
    """The stem of frame ``frame`` (0-based, in the whole video) of the video at ``path``: ``<stem>_000123``."""
    return f"{path.stem}_{frame:0{VIDEO_FRAME_DIGITS}d}"


def _read_image(path: Path, max_pixels: int = MAX_FRAME_PIXELS) -> np.ndarray | str:
    """RGB uint8 (h, w, 3) of an image file, or the reason it is skipped: OpenCV cannot decode it (or it is
    empty), or it holds more than ``max_pixels`` pixels (a header ``check_frame_pixels`` could not read)."""
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return "OpenCV cannot decode it"
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if bgr is None:
        return "OpenCV cannot decode it"
    h, w = bgr.shape[:2]
    if h * w > max_pixels:
        return _too_large("the file", (w, h), max_pixels)
    return np.ascontiguousarray(bgr[..., ::-1])


class _FrameMaker:
    """Makes items from decoded frames (shared by the image and the video datasets)."""

    def __init__(
        self,
        input_format: str,
        image_size: Sequence[int],
        camera: DualFisheyeCamera | None,
        display: bool,
    ) -> None:
        if input_format not in INPUT_FORMATS:
            raise ValueError(f"input_format={input_format!r}: expected one of {INPUT_FORMATS}")
        size = tuple(int(v) for v in image_size)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"image_size must be (height, width) with positive values, got {image_size}")
        if input_format == "equirect" and camera is None:
            raise ValueError("input_format=equirect needs the model's camera to remap the panorama")
        self.input_format = input_format
        self.image_size: tuple[int, int] = (size[0], size[1])
        self.camera = camera
        self.display = bool(display)

    def item(self, rgb: np.ndarray, stem: str, source: str, index: int, done: bool = False) -> dict[str, Any]:
        return {
            "image": to_network_input(rgb, self.input_format, self.image_size, self.camera, name=source),
            "stem": stem,
            "source": source,
            "index": index,
            "display": display_copy(rgb) if self.display else None,
            "size": (int(rgb.shape[1]), int(rgb.shape[0])),
            "done": bool(done),
        }


class PredictFrames(Dataset):
    """Image files as network inputs, in the order given; an undecodable file gives an item with ``error``.

    Items: ``image`` float32 (3, H, W) in [0, 1] (``to_network_input``), ``stem`` (the file's stem), ``source``
    (the file path), ``index`` (position in ``files``), ``display`` (RGB uint8 frame for the pictures, at most
    ``DISPLAY_WIDTH`` wide; None unless ``display``), ``done`` (False). An item of a file OpenCV cannot decode
    holds ``stem``, ``source``, ``index`` and ``error`` (the reason) instead, as does one of more than
    ``max_pixels`` pixels that ``check_frame_pixels`` could not catch from its header. A frame that is not 2:1
    raises ``FrameShapeError``.
    """

    def __init__(
        self,
        files: Sequence[str | Path],
        input_format: str = "dual_fisheye",
        image_size: Sequence[int] = (640, 1280),
        camera: DualFisheyeCamera | None = None,
        display: bool = True,
        max_pixels: int = MAX_FRAME_PIXELS,
    ) -> None:
        self.files = tuple(Path(f) for f in files)
        self.maker = _FrameMaker(input_format, image_size, camera, display)
        self.max_pixels = _positive("max_pixels", max_pixels)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, Any]:
        path = self.files[i]
        rgb = _read_image(path, self.max_pixels)
        if isinstance(rgb, str):
            return {"stem": path.stem, "source": str(path), "index": i, "error": rgb}
        return self.maker.item(rgb, path.stem, str(path), i)


class PredictVideoFrames(IterableDataset):
    """The frames of a video, decoded in order by ``cv2.VideoCapture``: every ``stride``-th, at most ``limit``.

    Items as ``PredictFrames``'s; ``stem`` is ``video_stem(path, n)`` for frame ``n`` of the video, ``source``
    ``"<path>#<n>"``, ``index`` the position among the frames yielded, and ``done`` is ``is_done(stem)`` (a frame
    already predicted: its picture is still needed for the video, its network output is not). A video is decoded
    by one process: use it with at most one loader worker.

    ``frame_count``, the container's frame count (``FrameSource.frame_count``), gives the dataset a length, the
    frames it will yield if the count is right, so progress bars show a total; None: no length. The count is
    a hint: decoding stops where the video ends, before or after it.
    """

    def __init__(
        self,
        path: str | Path,
        input_format: str = "dual_fisheye",
        image_size: Sequence[int] = (640, 1280),
        camera: DualFisheyeCamera | None = None,
        display: bool = True,
        stride: int = 1,
        limit: int | None = None,
        is_done: Callable[[str], bool] | None = None,
        frame_count: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.maker = _FrameMaker(input_format, image_size, camera, display)
        self.stride = _positive("stride", stride)
        self.limit = None if limit is None else _positive("limit", limit)
        self.is_done = is_done
        self.frame_count = None if frame_count is None else _positive("frame_count", frame_count)

    def __len__(self) -> int:
        if self.frame_count is None:
            raise TypeError(f"{self.path} reports no frame count")
        n = math.ceil(self.frame_count / self.stride)
        return n if self.limit is None else min(n, self.limit)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker = torch.utils.data.get_worker_info()
        if worker is not None and worker.num_workers > 1:
            raise RuntimeError(
                f"{type(self).__name__} decodes {self.path} in order in one process; use num_workers <= 1"
            )
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise EmptyInputError(f"input={self.path}: OpenCV cannot open it as a video")
        try:
            frame, yielded = 0, 0
            while self.limit is None or yielded < self.limit:
                if frame % self.stride:
                    if not cap.grab():
                        break
                    frame += 1
                    continue
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    break
                stem = video_stem(self.path, frame)
                done = self.is_done(stem) if self.is_done is not None else False
                rgb = np.ascontiguousarray(bgr[..., ::-1])
                yield self.maker.item(rgb, stem, f"{self.path}#{frame}", yielded, done=done)
                frame += 1
                yielded += 1
        finally:
            cap.release()


def _positive(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def collate_frames(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch predict items: ``image`` stacked (None when no item decoded), the rest as lists; ``skipped`` holds
    (source, reason) of the items that carry an ``error``."""
    good = [item for item in items if "error" not in item]
    batch: dict[str, Any] = {
        key: [item[key] for item in good] for key in ("stem", "source", "index", "display", "size", "done")
    }
    batch["image"] = torch.stack([item["image"] for item in good]) if good else None
    batch["skipped"] = [(item["source"], item["error"]) for item in items if "error" in item]
    return batch


class PredictDataModule(L.LightningDataModule):
    """The predict loader over an input (``open_source``): images by index, a video in order.

    Args:
        input: an image, a folder of images or a video file (or the ``FrameSource`` ``open_source`` found).
        input_format: ``dual_fisheye`` or ``equirect`` (see the module docstring).
        image_size: (H, W) of the network input, the model's.
        camera: the model's camera (required for ``equirect``).
        batch_size: frames per batch.
        num_workers: loader worker processes (a video is decoded by at most one).
        display: keep each input frame (at most ``DISPLAY_WIDTH`` wide) for the pictures.
        stride: every ``stride``-th image or video frame.
        limit: at most this many frames (after ``stride``); None: all.
        is_done: ``is_done(stem)`` is True for a frame whose outputs exist (resume): such images are left out,
            such video frames are decoded for the video but not run through the network.
        pin_memory: pinned host memory for the batches (faster copies to a GPU).
        max_pixels: most pixels a frame may hold; each image to predict is checked from its header here, before
            anything is decoded (``check_frame_pixels``), a video on its first frame.

    After construction ``source`` is the ``FrameSource``, ``files`` the images to predict, ``already_done`` the
    images left out by ``is_done``.
    """

    def __init__(
        self,
        input: str | Path | FrameSource,
        input_format: str = "dual_fisheye",
        image_size: Sequence[int] = (640, 1280),
        camera: DualFisheyeCamera | None = None,
        batch_size: int = 4,
        num_workers: int = 0,
        display: bool = True,
        stride: int = 1,
        limit: int | None = None,
        is_done: Callable[[str], bool] | None = None,
        pin_memory: bool = False,
        max_pixels: int = MAX_FRAME_PIXELS,
    ) -> None:
        super().__init__()
        if input_format not in INPUT_FORMATS:
            raise ValueError(f"input_format={input_format!r}: expected one of {INPUT_FORMATS}")
        self.source = input if isinstance(input, FrameSource) else open_source(input)
        self.input_format = input_format
        self.image_size = tuple(int(v) for v in image_size)
        self.camera = camera
        self.batch_size = _positive("batch_size", batch_size)
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
            raise ValueError(f"num_workers must be an integer >= 0, got {num_workers!r}")
        self.num_workers = num_workers
        self.display = bool(display)
        self.stride = _positive("stride", stride)
        self.limit = None if limit is None else _positive("limit", limit)
        self.is_done = is_done
        self.pin_memory = bool(pin_memory)
        self.max_pixels = _positive("max_pixels", max_pixels)
        self.already_done: tuple[Path, ...] = ()
        self.files: tuple[Path, ...] = ()
        if self.source.is_video:
            if self.source.frame_size is not None:  # refuse a wrong layout before any model runs
                w, h = self.source.frame_size
                if w * h > self.max_pixels:
                    raise FrameTooLargeError(_too_large(str(self.source.path), (w, h), self.max_pixels))
                check_frame_shape(self.source.frame_size[::-1], str(self.source.path), input_format)
            if num_workers > 1:
                log.info(
                    f"{self.source.path} is decoded in order by one loader worker (num_workers={num_workers})"
                )
                self.num_workers = 1
        else:
            chosen = self.source.files[:: self.stride][: self.limit]
            done = tuple(p for p in chosen if is_done is not None and is_done(p.stem))
            self.already_done = done
            self.files = tuple(p for p in chosen if p not in set(done))
            for path in self.files:  # headers only: a frame too large is refused before anything is decoded
                check_frame_pixels(path, self.max_pixels)

    def predict_dataset(self) -> PredictFrames | PredictVideoFrames:
        """The dataset the predict loader reads."""
        if self.source.is_video:
            return PredictVideoFrames(
                self.source.path,
                self.input_format,
                self.image_size,
                self.camera,
                self.display,
                self.stride,
                self.limit,
                self.is_done,
                self.source.frame_count,
            )
        return PredictFrames(
            self.files, self.input_format, self.image_size, self.camera, self.display, self.max_pixels
        )

    def predict_dataloader(self) -> DataLoader:
        """Batches of ``collate_frames`` in input order."""
        return DataLoader(
            self.predict_dataset(),
            batch_size=self.batch_size,
            shuffle=False,
            num_workers=self.num_workers,
            collate_fn=collate_frames,
            pin_memory=self.pin_memory,
        )
