"""Every path and file format of the on-disk Dur360BEV layout: readers, writers and the layout check.

Facts: docs/reference.md#dataset-layout (tree, naming, file formats, split pickle) and #image-files (image
reading). This is the only module that knows a file name or a byte layout; everything else asks it.

Every label line is checked for plausibility (``LabelLimits``; bev360's limits, not the reference's): the
three sizes finite and strictly positive and at most ``MAX_BOX_SIZE_M`` = 30 m each (longer than any road
vehicle: 2.5× a 12 m bus), the centre finite with |x|, |y| ≤ ``MAX_CENTRE_XY_M`` = 200 m (four times the BEV
grid's ±50 m, docs/reference.md#bev-grid) and |z| ≤ ``MAX_CENTRE_Z_M`` = 20 m (the sensor rides about 2 m above
the road), the yaw finite (any angle: it is periodic). A value past these is a unit or column mix-up, not an
object; the limits are configurable as ``data.label_limits``.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import math
import os
import pickle
import pickletools
import re
import threading
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bev360.data.errors import DatasetFormatError, DatasetLayoutError

__all__ = [
    "VERSIONS",
    "STEM_DIGITS",
    "MODALITIES",
    "EXTENSIONS",
    "LABEL_CLASSES",
    "VEHICLE_CLASSES",
    "LIDAR_FIELDS",
    "OXTS_FIELDS",
    "LABEL_TOKENS",
    "MAX_BOX_SIZE_M",
    "MAX_CENTRE_XY_M",
    "MAX_CENTRE_Z_M",
    "LabelLimits",
    "LABEL_LIMITS",
    "DatasetLayoutError",
    "DatasetFormatError",
    "Layout",
    "LabelObject",
    "stem",
    "version_prefix",
    "split_filename",
    "MAX_IMAGE_PIXELS",
    "image_header_size",
    "read_image",
    "write_image",
    "read_labels",
    "write_labels",
    "read_lidar",
    "write_lidar",
    "read_oxts",
    "write_oxts",
    "read_timestamps",
    "write_timestamps",
    "write_dataformat",
    "read_split",
    "write_split",
    "contiguous_split",
    "default_os1_metadata",
    "read_os1",
    "write_os1",
    "write_md5sums",
    "read_md5sums",
    "check_md5sums",
    "check_layout",
]

# ---------------------------------------------------------------------------------------------- naming
VERSIONS = ("initial", "extended", "complete")
STEM_DIGITS = 10
MODALITIES = ("image", "labels", "ouster_points", "oxts")
#: File extension of each modality's frames (docs/reference.md#file-naming-and-indexing).
EXTENSIONS = {"image": ".png", "labels": ".txt", "ouster_points": ".bin", "oxts": ".txt"}
#: Classes the reference loader keeps (docs/reference.md#label-files); anything else in a label file is
#: ignored downstream.
LABEL_CLASSES = ("Car", "Bus", "Truck", "Pedestrian")
#: The benchmark's single "Car" class is the union of these (docs/reference.md#label-files).
VEHICLE_CLASSES = ("Car", "Bus", "Truck")
#: Columns of a LiDAR .bin record, all stored as float32; range is in millimetres
#: (docs/reference.md#lidar-files).
LIDAR_FIELDS = ("x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range")
#: Values on the first line of an oxts file; angles in radians (docs/reference.md#oxts-files).
OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw")
#: The 8 tokens of a label line, in file order (docs/reference.md#label-files).
LABEL_TOKENS = ("class", "h", "w", "l", "x", "y", "z", "yaw")
#: Largest plausible box side in metres (height, width and length alike; see the module docstring).
MAX_BOX_SIZE_M = 30.0
#: Largest plausible |x| and |y| of a box centre in metres (see the module docstring).
MAX_CENTRE_XY_M = 200.0
#: Largest plausible |z| of a box centre in metres (see the module docstring).
MAX_CENTRE_Z_M = 20.0

_PREFIXES = {"initial": "0000", "extended": "1000", "complete": None}
_SPLIT_FILES = {
    "initial": "dataset_indices.pkl",
    "extended": "dataset_ext_indices.pkl",
    "complete": "dataset_comp_indices.pkl",
}
_SPLIT_KEYS = ("train_indices", "test_indices")


def _check_version(version: str) -> str:
    if version not in VERSIONS:
        raise ValueError(f"unknown dataset version {version!r}; expected one of {VERSIONS}")
    return version


def _check_modality(modality: str) -> str:
    if modality not in MODALITIES:
        raise ValueError(f"unknown modality {modality!r}; expected one of {MODALITIES}")
    return modality


def stem(index: int) -> str:
    """Frame number → 10-digit zero-padded file stem."""
    index = int(index)
    if index < 0 or index >= 10**STEM_DIGITS:
        raise ValueError(f"frame number {index} does not fit a {STEM_DIGITS}-digit stem")
    return f"{index:0{STEM_DIGITS}d}"


def version_prefix(version: str) -> str | None:
    """Stem prefix that selects a release: initial "0000", extended "1000", complete None (all)."""
    return _PREFIXES[_check_version(version)]


def split_filename(version: str) -> str:
    """Name of the split pickle in ``metadata/`` for a release."""
    return _SPLIT_FILES[_check_version(version)]


# ---------------------------------------------------------------------------------------------- paths
@dataclass(frozen=True)
class Layout:
    """Paths of one dataset root; does no I/O except ``list_stems``."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def modality_dir(self, modality: str) -> Path:
        """``root/<modality>``."""
        return self.root / _check_modality(modality)

    def data_dir(self, modality: str) -> Path:
        """``root/<modality>/data``."""
        return self.modality_dir(modality) / "data"

    def frame_path(self, modality: str, stem: str) -> Path:
        """``root/<modality>/data/<stem><ext>``."""
        return self.data_dir(modality) / f"{stem}{EXTENSIONS[modality]}"

    def image_path(self, stem: str) -> Path:
        """PNG of one frame."""
        return self.frame_path("image", stem)

    def label_path(self, stem: str) -> Path:
        """Box label file of one frame."""
        return self.frame_path("labels", stem)

    def lidar_path(self, stem: str) -> Path:
        """LiDAR .bin of one frame."""
        return self.frame_path("ouster_points", stem)

    def oxts_path(self, stem: str) -> Path:
        """GNSS/INS text file of one frame."""
        return self.frame_path("oxts", stem)

    def timestamps_path(self, modality: str) -> Path:
        """``root/<modality>/timestamps.txt``."""
        return self.modality_dir(modality) / "timestamps.txt"

    def dataformat_path(self, modality: str) -> Path:
        """``root/<modality>/dataformat.txt`` (the image folder has none)."""
        if modality == "image":
            raise ValueError("the image folder has no dataformat.txt (docs/reference.md#directory-tree)")
        return self.modality_dir(modality) / "dataformat.txt"

    def metadata_dir(self) -> Path:
        """``root/metadata``."""
        return self.root / "metadata"

    def split_path(self, version: str = "initial") -> Path:
        """``root/metadata/<split pickle of the release>``."""
        return self.metadata_dir() / split_filename(version)

    def os1_path(self) -> Path:
        """``root/metadata/os1.json`` (Ouster sensor metadata)."""
        return self.metadata_dir() / "os1.json"

    def md5_path(self) -> Path:
        """``root/md5sums.txt``."""
        return self.root / "md5sums.txt"

    def list_stems(self, version: str = "initial") -> list[str]:
        """Sorted stems of a release, by the reference rule (docs/reference.md#file-naming-and-indexing):
        ``image/data/*.png``, 14-char names.
        """
        prefix = version_prefix(version)
        folder = self.data_dir("image")
        if not folder.is_dir():
            raise DatasetLayoutError(f"missing image folder {folder}", self.root)
        names = [
            n
            for n in os.listdir(folder)
            if n.endswith(".png") and len(n) == STEM_DIGITS + 4 and (prefix is None or n.startswith(prefix))
        ]
        return [n[:STEM_DIGITS] for n in sorted(names)]


def _ensure_parent(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# ---------------------------------------------------------------------------------------------- images
#: Most pixels a stored frame may declare (``read_image``): 64 Mpx, 82 Dur360BEV frames' worth. A larger one is
#: refused from its header, before decoding (a small PNG can declare 20000 × 10000 pixels, 600 MB decoded).
MAX_IMAGE_PIXELS = 1 << 26

_PIL_LIMIT_LOCK = threading.Lock()


def image_header_size(path: str | Path) -> tuple[int, int] | None:
    """(W, H) an image file declares in its header, read without decoding (Pillow reads the header only); None
    when Pillow does not know the format or cannot read the header (the decoder then has the last word)."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError:
        # Pillow refuses to report the size past its own bomb limit; the caller's limit decides, so read it
        # once more without Pillow's (the header only: nothing is decoded).
        with _PIL_LIMIT_LOCK:
            limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
            try:
                with Image.open(path) as im:
                    return int(im.size[0]), int(im.size[1])
            except Exception:
                return None
            finally:
                Image.MAX_IMAGE_PIXELS = limit
    except Exception:  # unknown format, corrupt header: Pillow raises many kinds
        return _radiance_size(path)


#: The resolution line of a Radiance (.hdr, .pic) header, after its blank line: ``-Y <H> +X <W>`` and kin.
_RADIANCE_SIZE = re.compile(rb"\n\n\s*([-+])([XY])\s+(\d+)\s+([-+])([XY])\s+(\d+)\s*\n")


def _radiance_size(path: str | Path) -> tuple[int, int] | None:
    """(W, H) of a Radiance picture (the one format OpenCV decodes whose header Pillow does not read)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8192)
    except OSError:
        return None
    match = _RADIANCE_SIZE.search(head) if head.startswith(b"#?") else None
    if match is None:
        return None
    sizes = {match[2]: int(match[3]), match[5]: int(match[6])}
    return (sizes[b"X"], sizes[b"Y"]) if set(sizes) == {b"X", b"Y"} else None


def read_image(path: str | Path) -> np.ndarray:
    """Raw dual-fisheye frame as stored, RGB uint8 (H, 2H, 3) — (640, 1280, 3) for the real data.

    Like the reference (docs/reference.md#image-files), a frame taller than W/2 keeps only its top W/2 rows;
    one that is shorter or has an odd width cannot hold two square lenses and is refused.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "image file is missing")
    declared = image_header_size(path)
    if declared is not None and declared[0] * declared[1] > MAX_IMAGE_PIXELS:
        # Refused from the header: decoding first would already have spent the memory.
        raise DatasetFormatError(
            path,
            f"the image declares {declared[0]} × {declared[1]} pixels (W × H), over the limit of "
            f"{MAX_IMAGE_PIXELS} (MAX_IMAGE_PIXELS); a Dur360BEV frame is 1280 × 640: re-download or regenerate it",
        )
    buf = np.fromfile(path, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if bgr is None:
        raise DatasetFormatError(
            path, "not a readable image (corrupt or truncated PNG?); re-download or regenerate it"
        )
    h, w = bgr.shape[:2]
    if w % 2 or h < w // 2:
        raise DatasetFormatError(
            path,
            f"image is {w}×{h} (W×H); a dual-fisheye frame is 2:1 (1280×640), two square lenses side by side",
        )
    bgr = bgr[: w // 2]
    return np.ascontiguousarray(bgr[..., ::-1])


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 (H, W, 3) frame as PNG."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_image needs RGB uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"OpenCV could not encode {path} as PNG")
    _ensure_parent(path).write_bytes(png.tobytes())


# ---------------------------------------------------------------------------------------------- labels
@dataclass(frozen=True, eq=False)
class LabelObject:
    """One labelled 3D box: class name as written and ``[x, y, z, dx, dy, dz, yaw]`` in the LiDAR frame."""

    cls: str
    box: np.ndarray

    def __post_init__(self) -> None:
        if (
            not isinstance(self.cls, str)
            or not self.cls.isprintable()
            or not self.cls
            or any(ch.isspace() for ch in self.cls)
        ):
            raise ValueError(
                f"label class must be a non-empty printable name without whitespace, got {self.cls!r}"
            )
        box = np.asarray(self.box, dtype=np.float64).reshape(-1)
        if box.shape != (7,):
            raise ValueError(f"label box must hold 7 values [x, y, z, dx, dy, dz, yaw], got {box.shape[0]}")
        box.setflags(write=False)
        object.__setattr__(self, "box", box)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LabelObject):
            return NotImplemented
        return self.cls == other.cls and bool(np.array_equal(self.box, other.box))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class LabelLimits:
    """Plausibility limits of a label line, in metres (the config's ``data.label_limits``)."""

    max_size_m: float = MAX_BOX_SIZE_M
    max_xy_m: float = MAX_CENTRE_XY_M
    max_z_m: float = MAX_CENTRE_Z_M

    def __post_init__(self) -> None:
        for name in ("max_size_m", "max_xy_m", "max_z_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < np.inf:
                raise ValueError(
                    f"data.label_limits.{name} must be a positive finite number of metres, got {value!r}"
                )
            object.__setattr__(self, name, float(value))

    @classmethod
    def of(cls, limits: LabelLimits | Mapping[str, Any] | None) -> LabelLimits:
        """``limits`` as LabelLimits: None → the defaults, a mapping → its fields (unknown keys refused)."""
        if limits is None:
            return LABEL_LIMITS
        if isinstance(limits, LabelLimits):
            return limits
        if isinstance(limits, Mapping):
            known = {f.name for f in fields(cls)}
            unknown = sorted(str(k) for k in limits if k not in known)
            if unknown:
                raise ValueError(
                    f"data.label_limits has unknown key(s) {unknown}; its keys are {sorted(known)}"
                )
            return cls(**limits)
        raise TypeError(
            f"data.label_limits must be a mapping of {[f.name for f in fields(cls)]}, got {type(limits).__name__}"
        )

    def problem(self, tokens: Sequence[str], values: Sequence[float]) -> str | None:
        """What is implausible in one line's 7 numbers ``h w l x y z yaw`` (named by token), or None."""
        for name, value in zip(tokens, values):
            if not math.isfinite(value):
                return f"non-finite value {name} = {value!r}"
        sizes = dict(zip(tokens[:3], values[:3]))
        for name, value in sizes.items():
            if value <= 0:
                return (
                    f"size {name} = {value!r} m must be > 0 (sizes are h w l, docs/reference.md#label-files)"
                )
            if value > self.max_size_m:
                return (
                    f"size {name} = {value!r} m exceeds the limit of {self.max_size_m:g} m per side "
                    "(raise data.label_limits.max_size_m if such objects are real)"
                )
        for name, value in zip(tokens[3:6], values[3:6]):
            key, bound = ("max_z_m", self.max_z_m) if name == "z" else ("max_xy_m", self.max_xy_m)
            if abs(value) > bound:
                return (
                    f"centre {name} = {value!r} m is outside |{name}| <= {bound:g} m "
                    f"(raise data.label_limits.{key} if such positions are real)"
                )
        return None


#: The default limits (see the module docstring).
LABEL_LIMITS = LabelLimits()


#: Line breaks of a text file as editors and ``open()`` count them: other Unicode separators (\x0b, \x85,
#: \u2028, ...) stay inside a line, so the line numbers in errors match what the user's editor shows.
_LINE_BREAK = re.compile(r"\r\n|\r|\n")


def _text_lines(path: Path) -> list[str]:
    """The lines of a UTF-8 text file (a leading BOM dropped); bytes that are not UTF-8 are an error naming the line."""
    data = path.read_bytes().removeprefix(b"\xef\xbb\xbf")  # the UTF-8 BOM some editors write
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        lineno = len(_LINE_BREAK.findall(data[: err.start].decode("utf-8", errors="replace"))) + 1
        raise DatasetFormatError(
            path, f"not UTF-8 text (byte {err.start}); the file is damaged", lineno
        ) from None
    return _LINE_BREAK.split(text)


def _decimal(token: str) -> float:
    """A number written in ASCII decimal notation; Python's other spellings ('1_0', non-ASCII digits) are refused."""
    if not token.isascii() or "_" in token:
        raise ValueError(f"not a decimal number: {token!r}")
    return float(token)


def read_labels(path: str | Path, limits: LabelLimits | None = None) -> list[LabelObject]:
    """Objects of one label file; lines are ``class h w l x y z yaw`` (KITTI size order,
    docs/reference.md#label-files), each checked against ``limits`` (default ``LABEL_LIMITS``).
    """
    path = Path(path)
    limits = limits or LABEL_LIMITS
    if not path.is_file():
        raise DatasetFormatError(path, "label file is missing")
    objects = []
    for lineno, line in enumerate(_text_lines(path), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != len(LABEL_TOKENS):
            raise DatasetFormatError(
                path,
                f"expected 8 tokens 'class h w l x y z yaw', got {len(tokens)}: {line.strip()!r}",
                lineno,
            )
        if not tokens[0].isprintable():  # a NUL, a stray BOM, a control byte: a damaged file, not a class
            raise DatasetFormatError(
                path, f"class name {tokens[0]!r} holds an unprintable character: {line.strip()!r}", lineno
            )
        try:
            h, w, length, x, y, z, yaw = (_decimal(t) for t in tokens[1:])
        except ValueError:
            raise DatasetFormatError(path, f"non-numeric value in {line.strip()!r}", lineno) from None
        problem = limits.problem(LABEL_TOKENS[1:], (h, w, length, x, y, z, yaw))
        if problem is not None:
            raise DatasetFormatError(path, f"{problem}: {line.strip()!r}", lineno)
        objects.append(LabelObject(tokens[0], np.array([x, y, z, length, w, h, yaw])))
    return objects


def write_labels(path: str | Path, objects: Sequence[LabelObject], limits: LabelLimits | None = None) -> None:
    """Write objects as ``class h w l x y z yaw`` lines (floats at full round-trip precision).

    Refuses an object ``read_labels`` would refuse under the same ``limits``, so every written file reads back.
    """
    limits = limits or LABEL_LIMITS
    lines = []
    for k, obj in enumerate(objects):
        x, y, z, dx, dy, dz, yaw = (float(v) for v in obj.box)
        values = (dz, dy, dx, x, y, z, yaw)
        problem = limits.problem(LABEL_TOKENS[1:], values)
        if problem is not None:
            raise ValueError(f"write_labels {path}: object {k} ({obj.cls}): {problem}")
        lines.append(" ".join([obj.cls] + [repr(v) for v in values]))
    _ensure_parent(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


# ---------------------------------------------------------------------------------------------- LiDAR
_LIDAR_RECORD_BYTES = 4 * len(LIDAR_FIELDS)


def read_lidar(path: str | Path) -> np.ndarray:
    """Points of one .bin file, float32 (N, 9) with columns ``LIDAR_FIELDS``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "LiDAR file is missing")
    size = path.stat().st_size
    if size % _LIDAR_RECORD_BYTES:
        raise DatasetFormatError(
            path,
            f"size {size} B is not a multiple of {_LIDAR_RECORD_BYTES} B (9 float32 per point); file truncated?",
        )
    return np.fromfile(path, dtype="<f4").astype(np.float32, copy=False).reshape(-1, len(LIDAR_FIELDS))


def write_lidar(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 9) points as little-endian float32."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != len(LIDAR_FIELDS):
        raise ValueError(
            f"write_lidar needs (N, {len(LIDAR_FIELDS)}) points {LIDAR_FIELDS}, got {points.shape}"
        )
    _ensure_parent(path).write_bytes(np.ascontiguousarray(points, dtype="<f4").tobytes())


# ---------------------------------------------------------------------------------------------- oxts
def read_oxts(path: str | Path) -> np.ndarray:
    """First line of an oxts file as float64 (6,) ``lat lon alt roll pitch yaw``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "oxts file is missing")
    lines = _text_lines(path)
    tokens = lines[0].split()
    if len(tokens) != len(OXTS_FIELDS):
        raise DatasetFormatError(
            path, f"first line must hold 6 floats {' '.join(OXTS_FIELDS)}, got {len(tokens)}", 1
        )
    try:
        return np.array([_decimal(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise DatasetFormatError(path, f"non-numeric value in {lines[0].strip()!r}", 1) from None


def write_oxts(path: str | Path, values: Sequence[float] | np.ndarray) -> None:
    """Write ``lat lon alt roll pitch yaw`` as one line."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.shape != (len(OXTS_FIELDS),):
        raise ValueError(f"write_oxts needs 6 values {OXTS_FIELDS}, got {values.shape[0]}")
    _ensure_parent(path).write_text(" ".join(repr(float(v)) for v in values) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------------------------- timestamps
def read_timestamps(path: str | Path) -> list[str]:
    """One stripped string per line (never parsed, like the reference)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "timestamps file is missing")
    return [line.strip() for line in path.read_text(encoding="utf-8", errors="replace").splitlines()]


def write_timestamps(path: str | Path, lines: Sequence[str]) -> None:
    """Write one timestamp per line, newline-terminated."""
    lines = [str(s) for s in lines]
    bad = [i for i, s in enumerate(lines) if "\n" in s or "\r" in s]
    if bad:
        raise ValueError(f"timestamp {bad[0]} contains a line break")
    _ensure_parent(path).write_text("".join(s + "\n" for s in lines), encoding="utf-8")


_DATAFORMAT = {
    "labels": (
        "One object per line, whitespace separated, 8 tokens:\n"
        "class h w l x y z yaw\n"
        "class: Car | Bus | Truck | Pedestrian (other classes are ignored)\n"
        "h w l: box extent along z, y, x in metres (KITTI order: height, width, length)\n"
        "x y z: box centre in the LiDAR frame (x forward, y left, z up), metres\n"
        "yaw: rotation about +z, counter-clockwise from +x, radians\n"
    ),
    "ouster_points": (
        "Flat little-endian float32 records of 9 values (36 bytes), 128 x 2048 points per frame, staggered order:\n"
        "x y z intensity t reflectivity ring ambient range\n"
        "x y z: metres, LiDAR frame; t: per-point time; range: millimetres\n"
    ),
    "oxts": (
        "First line: lat lon alt roll pitch yaw\nlat lon: degrees; alt: metres; roll pitch yaw: radians\n"
    ),
}


def write_dataformat(path: str | Path, modality: str) -> None:
    """Write the human-readable field description of a modality (labels, ouster_points or oxts)."""
    if modality not in _DATAFORMAT:
        raise ValueError(f"no dataformat.txt for {modality!r}; modalities with one: {tuple(_DATAFORMAT)}")
    _ensure_parent(path).write_text(_DATAFORMAT[modality], encoding="utf-8")


# ---------------------------------------------------------------------------------------------- split pickle
def _one_line(err: BaseException, limit: int = 200) -> str:
    """An exception's message on one line, cut to ``limit`` characters (it may quote bytes of the file)."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _shown(value: object, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters: a message quotes a wrong value, not a megabyte of it."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _numpy_global(module: str, name: str):
    # numpy 2 moved numpy.core → numpy._core; pickles from either era name one of the two.
    for candidate in (
        module,
        module.replace("numpy.core", "numpy._core"),
        module.replace("numpy._core", "numpy.core"),
    ):
        try:
            return getattr(importlib.import_module(candidate), name)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"numpy has no {module}.{name}")


_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
}


class _SplitUnpickler(pickle.Unpickler):
    """Unpickler that can only rebuild numpy arrays: any other global is refused before it is imported."""

    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(
                f"refusing global {module}.{name}: a split pickle may only hold numpy integer arrays"
            )
        return _numpy_global(module, name)


def _validate_indices(path: Path | str, key: str, arr: object) -> np.ndarray:
    if not isinstance(arr, np.ndarray) or arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        desc = f"{type(arr).__name__} {getattr(arr, 'dtype', '')} {getattr(arr, 'shape', '')}".strip()
        raise DatasetFormatError(path, f"{key!r} must be a 1-D integer numpy array, got {desc}")
    if arr.size and arr.dtype.kind == "u" and arr.max() > np.iinfo(np.int64).max:  # would wrap to negative
        raise DatasetFormatError(path, f"{key!r} holds index {int(arr.max())}, beyond any frame number")
    arr = arr.astype(np.int64)
    if arr.size and arr.min() < 0:
        raise DatasetFormatError(path, f"{key!r} holds negative index {int(arr.min())}")
    if arr.size > 1 and np.any(np.diff(arr) <= 0):
        raise DatasetFormatError(path, f"{key!r} must be sorted ascending without duplicates")
    return arr


def _validate_split(path: Path | str, obj: object) -> dict[str, np.ndarray]:
    if not isinstance(obj, dict) or set(obj) != set(_SPLIT_KEYS):
        # Keys other than text are named by type: quoting a deeply nested tuple would itself overflow the stack.
        keys = (
            sorted(k[:40] if isinstance(k, str) else f"<{type(k).__name__}>" for k in obj)[:8]
            if isinstance(obj, dict)
            else type(obj).__name__
        )
        raise DatasetFormatError(path, f"split must be a dict with keys {list(_SPLIT_KEYS)}, got {keys}")
    out = {key: _validate_indices(path, key, obj[key]) for key in _SPLIT_KEYS}
    overlap = np.intersect1d(out["train_indices"], out["test_indices"])
    if overlap.size:
        raise DatasetFormatError(
            path, f"{overlap.size} indices are in both train and test, e.g. {int(overlap[0])}"
        )
    return out


#: Most pickle operations a split file may hold. Two pickled integer arrays take about 40; the bound keeps any
#: nesting shallow, since unpickling a dict key nested 300 000 tuples deep overflows the C stack (a segfault).
_MAX_SPLIT_OPCODES = 10_000


def _count_split_opcodes(path: Path, data: bytes) -> None:
    """Refuse a pickle with more operations than a split needs, reading its opcodes without building anything."""
    try:
        for count, _ in enumerate(pickletools.genops(data), start=1):
            if count > _MAX_SPLIT_OPCODES:
                raise DatasetFormatError(
                    path,
                    f"holds more than {_MAX_SPLIT_OPCODES} pickle operations; a split pickle is two "
                    f"integer arrays {list(_SPLIT_KEYS)} (write it with bev360.data.layout.write_split)",
                )
    except ValueError as err:  # an unknown opcode or a truncated argument
        raise DatasetFormatError(path, f"not a valid split pickle: {err}") from None


#: What unpickling a malformed file can raise: the unpickler builds only numpy arrays and plain containers,
#: so each of these is a damaged or foreign file, never a fault of bev360.
_UNPICKLE_ERRORS = (
    pickle.UnpicklingError,
    EOFError,
    ValueError,
    TypeError,
    AttributeError,
    IndexError,
    KeyError,
    OverflowError,
    RecursionError,
    MemoryError,
)


def read_split(path: str | Path) -> dict[str, np.ndarray]:
    """Load a split pickle without running code: ``{"train_indices", "test_indices"}`` int64 arrays."""
    path = Path(path)
    if not path.is_file():
        raise DatasetLayoutError(f"missing split file {path}")
    data = path.read_bytes()
    _count_split_opcodes(path, data)
    try:
        obj = _SplitUnpickler(io.BytesIO(data)).load()
    except _UNPICKLE_ERRORS as err:
        raise DatasetFormatError(path, f"not a valid split pickle: {_one_line(err)}") from None
    return _validate_split(path, obj)


def write_split(
    path: str | Path, train_indices: Sequence[int] | np.ndarray, test_indices: Sequence[int] | np.ndarray
) -> None:
    """Write a split pickle like the reference file: protocol 4, dict of two int64 1-D arrays."""
    obj = {
        "train_indices": np.asarray(train_indices, dtype=np.int64).reshape(-1),
        "test_indices": np.asarray(test_indices, dtype=np.int64).reshape(-1),
    }
    _validate_split(path, obj)
    _ensure_parent(path).write_bytes(pickle.dumps(obj, protocol=4))


def contiguous_split(n_frames: int, val_start: int, val_len: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) indices with val = one contiguous block ``[val_start, val_start + val_len)``
    (docs/reference.md#split-pickle-and-sensor-metadata).
    """
    if n_frames < 0 or val_len < 0 or val_start < 0 or val_start + val_len > n_frames:
        raise ValueError(
            f"validation block [{val_start}, {val_start + val_len}) does not fit {n_frames} frames"
        )
    idx = np.arange(n_frames, dtype=np.int64)
    is_val = (idx >= val_start) & (idx < val_start + val_len)
    return idx[~is_val], idx[is_val]


# ---------------------------------------------------------------------------------------------- os1.json
def default_os1_metadata() -> dict:
    """Minimal Ouster OS1-128 metadata with the keys the reference reads
    (docs/reference.md#split-pickle-and-sensor-metadata).

    The per-beam shifts are a plausible OS1-128/2048 stagger pattern, not the real sensor's calibration.
    """
    shifts = [18, 6, -6, -18] * 32
    return {
        "data_format": {"pixels_per_column": 128, "columns_per_frame": 2048, "pixel_shift_by_row": shifts}
    }


def read_os1(path: str | Path) -> dict:
    """Load ``os1.json`` and check the keys the LiDAR-image code needs."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "os1.json is missing")
    text = "\n".join(_text_lines(path))
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as err:
        raise DatasetFormatError(path, f"not valid JSON: {err}") from None
    except RecursionError:
        raise DatasetFormatError(path, "not valid JSON: nested too deep to decode") from None
    except ValueError as err:  # not a JSONDecodeError: an integer longer than Python converts (4300 digits)
        raise DatasetFormatError(path, f"not valid JSON: {_one_line(err)}") from None
    fmt = meta.get("data_format") if isinstance(meta, dict) else None
    if not isinstance(fmt, dict):
        raise DatasetFormatError(path, "missing 'data_format' object")
    for key in ("pixels_per_column", "columns_per_frame", "pixel_shift_by_row"):
        if key not in fmt:
            raise DatasetFormatError(path, f"missing key data_format.{key}")
    for key in ("pixels_per_column", "columns_per_frame"):
        value = fmt[key]
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise DatasetFormatError(
                path, f"data_format.{key} must be a positive integer, got {_shown(value)}"
            )
    shifts = fmt["pixel_shift_by_row"]
    if (
        not isinstance(shifts, list)
        or len(shifts) != fmt["pixels_per_column"]
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in shifts)
    ):
        raise DatasetFormatError(
            path, f"data_format.pixel_shift_by_row must list {fmt['pixels_per_column']} ints (one per beam)"
        )
    return meta


def write_os1(path: str | Path, meta: dict) -> None:
    """Write sensor metadata as JSON."""
    _ensure_parent(path).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------------------------- md5sums
def file_md5(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex md5 of a file, streamed."""
    digest = hashlib.md5()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_md5sums(root: str | Path, files: Iterable[Path] | None = None) -> Path:
    """Write ``root/md5sums.txt`` (``md5sum`` format) for ``files`` or every file under root."""
    root = Path(root).resolve()
    md5_path = Layout(root).md5_path()
    if files is None:
        files = [p for p in root.rglob("*") if p.is_file() and p != md5_path]
    # Relative entries are relative to root; absolute ones (rglob's) must lie inside it.
    files = [Path(p).resolve() if Path(p).is_absolute() else root / p for p in files]
    rels = sorted({p.relative_to(root).as_posix() for p in files})
    md5_path.write_text("".join(f"{file_md5(root / rel)}  {rel}\n" for rel in rels), encoding="utf-8")
    return md5_path


def read_md5sums(path: str | Path) -> dict[str, str]:
    """``md5sum``-format file → {relative posix path: hex md5}."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "md5 list is missing")
    out = {}
    for lineno, line in enumerate(_text_lines(path), start=1):
        if not line.strip():
            continue
        parts = line.strip().split(maxsplit=1)
        digest = parts[0].lower()
        if len(parts) != 2 or len(digest) != 32 or any(c not in "0123456789abcdef" for c in digest):
            raise DatasetFormatError(path, f"expected '<md5>  <path>', got {line.strip()!r}", lineno)
        name = parts[1].lstrip("*")  # '*' marks binary mode in md5sum output
        out[name[2:] if name.startswith("./") else name] = digest
    return out


def check_md5sums(root: str | Path) -> list[str]:
    """Relative paths listed in ``root/md5sums.txt`` that are missing or whose md5 differs."""
    root = Path(root)
    expected = read_md5sums(Layout(root).md5_path())
    return [
        rel
        for rel, digest in expected.items()
        if not (root / rel).is_file() or file_md5(root / rel) != digest
    ]


# ---------------------------------------------------------------------------------------------- layout check
def check_layout(
    root: str | Path,
    version: str = "initial",
    require_lidar: bool = False,
    require_oxts: bool = False,
    require_split: bool = True,
) -> list[str]:
    """Validate a dataset root and return the sorted stems of ``version``; raises DatasetLayoutError."""
    _check_version(version)
    layout = Layout(Path(root))
    if not layout.root.is_dir():
        raise DatasetLayoutError(f"dataset root {layout.root} does not exist or is not a folder", layout.root)
    required = (
        ["image", "labels"]
        + (["ouster_points"] if require_lidar else [])
        + (["oxts"] if require_oxts else [])
    )
    for modality in required:
        if not layout.data_dir(modality).is_dir():
            raise DatasetLayoutError(f"missing folder {layout.data_dir(modality)}", layout.root)
        if not layout.timestamps_path(modality).is_file():
            raise DatasetLayoutError(f"missing file {layout.timestamps_path(modality)}", layout.root)

    # The reference's only synchronisation check: every timestamps.txt has the same number of lines
    # (docs/reference.md#timestamps-and-synchronisation).
    counts = {
        m: len(read_timestamps(layout.timestamps_path(m)))
        for m in MODALITIES
        if layout.timestamps_path(m).is_file()
    }
    if len(set(counts.values())) > 1:
        listing = ", ".join(f"{layout.timestamps_path(m)}: {n} lines" for m, n in counts.items())
        raise DatasetLayoutError(f"timestamp files disagree on the number of frames ({listing})", layout.root)

    stems = layout.list_stems(version)
    if not stems:
        prefix = version_prefix(version)
        rule = f" starting with {prefix!r}" if prefix else ""
        raise DatasetLayoutError(
            f"no frames of version {version!r} in {layout.data_dir('image')} (expected 14-char NNNNNNNNNN.png names{rule})",
            layout.root,
        )
    for modality in required[1:]:
        present = set(os.listdir(layout.data_dir(modality)))
        missing = [s for s in stems if f"{s}{EXTENSIONS[modality]}" not in present]
        if missing:
            raise DatasetLayoutError(
                f"{len(missing)} of {len(stems)} frames in image/data have no {modality} file, "
                f"e.g. {layout.frame_path(modality, missing[0])}",
                layout.root,
            )

    if require_split:
        split_path = layout.split_path(version)
        if not split_path.is_file():
            raise DatasetLayoutError(f"missing split file {split_path}", layout.root)
        split = read_split(split_path)
        for key, idx in split.items():
            if idx.size and idx.max() >= len(stems):
                raise DatasetLayoutError(
                    f"{split_path}: {key} refers to frame position {int(idx.max())} but only {len(stems)} "
                    f"frames of version {version!r} exist in {layout.data_dir('image')}",
                    layout.root,
                )
    return stems
