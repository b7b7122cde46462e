"""Prediction entry point: ``python -m bev360.predict ckpt_path=PATH input=PATH out=DIR`` (a Hydra app).

Runs a trained model on one's own frames: an image, a folder of images or a video, in the raw dual-fisheye layout
the camera records (``input_format=dual_fisheye``) or as 2:1 equirectangular panoramas (``input_format=equirect``);
see :mod:`bev360.data.frames`. The model is loaded as data (``bev360.inference.load_model``: a crafted checkpoint is
refused before anything is built), and Lightning's predict loop runs ``BEVPredictor.predict_step`` over
``PredictDataModule``'s loader, with Lightning's progress bar, on ``device`` at ``precision``.

Outputs, all under ``out`` (Hydra writes nothing else: its log is ``out/predict.log``, no ``.hydra`` folder):

* per frame, ``<stem>.npz``: ``seg`` float32 (R, C), the vehicle probability on the model's BEV grid;
  ``center`` float32 (R, C); ``offset`` float32 (2, R, C) (metres); ``mask`` bool (R, C), the cells the sampler
  computed; the grid as ``rows``, ``cols``, ``resolution`` (metres per cell) and ``extent`` = [x_min, x_max,
  y_min, y_max] (metres, the grid's outer edges; row 0 is the forward edge x_max, column 0 the left edge y_max);
  ``threshold``; ``stem``; ``source`` (the file, or ``<video>#<frame>``);
* per frame, ``<stem>.png`` (``png=true``): ``bev360.viz.prediction_picture`` of the input, the probability and the
  thresholded map;
* per video input, ``bev.mp4`` (mp4v): the pictures at the input frame rate (divided by ``stride``) or ``video.fps``;
* ``summary.json``: frames written, frames already there, skipped files, the paths and options (also printed).

Every file is written to a hidden temporary name in ``out`` and renamed into place, the npz last, so an
interrupted job leaves no half file and a frame whose npz exists is complete: a rerun into the same ``out``
predicts only the frames without one (``overwrite=true`` redoes all). For a video the rerun still decodes every
frame, since ``bev.mp4`` needs all pictures; a done frame's picture is drawn from its npz. Temporary files of a
killed job are removed by the next job in the same ``out``.

Bad input: a file OpenCV cannot decode is skipped with a warning naming it, and the summary counts it (when no
frame at all could be read the job fails at the end); an empty input or a missing path, and a frame that is not
2:1, are errors naming the path (the latter its size and the layouts expected).
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import hydra
import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from omegaconf import DictConfig, OmegaConf

from bev360.cli import hydra_command
from bev360.config import check_config
from bev360.data.frames import (
    INPUT_FORMATS,
    MAX_FRAME_PIXELS,
    EmptyInputError,
    FrameSource,
    PredictDataModule,
    open_source,
)
from bev360.errors import UserError
from bev360.geometry import BEVGrid
from bev360.models.net import BEVNet
from bev360.runs import CONFIG_DIR, RankedLogger, null_group_overrides, task_wrapper, user_errors

log = RankedLogger(__name__)

#: ``device`` options: Lightning accelerators.
DEVICES = ("auto", "cpu", "cuda", "mps")
#: The summary file in ``out``.
SUMMARY_FILE = "summary.json"
#: The video of a video input, in ``out``.
VIDEO_FILE = "bev.mp4"
#: Temporary files: ``.<final name>.<pid>.partial<suffix>`` (the suffix kept: OpenCV picks the format by it).
_PARTIAL = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.partial(?P<suffix>\.[A-Za-z0-9]+)?$")


# ---------------------------------------------------------------------------------------------- files
class OutputError(UserError, ValueError):
    """``out`` cannot be the output folder (a file, under a file, or not writable); nothing was written."""


def out_problems(out: str) -> list[str]:
    """What keeps ``out`` from being the output folder, as ``out=...`` lines naming the fix; [] when it can be."""
    path = Path(out).expanduser()
    if path.exists() and not path.is_dir():
        return [
            f"out={out}: it is a file, and predict writes a folder (<stem>.npz, <stem>.png, summary.json); "
            "pass a new or existing folder"
        ]
    # The folder the first new folder is made in (or out itself, when it exists).
    folder = next((p for p in (path, *path.parents) if p.exists()), Path("."))
    if not folder.is_dir():
        return [f"out={out}: {folder} is a file, so no folder can be made under it; pass another out folder"]
    if not os.access(folder, os.W_OK | os.X_OK):
        return [f"out={out}: {folder} is not writable for this user; pass an out folder you can write into"]
    return []


def partial_path(path: Path) -> Path:
    """The temporary name ``path`` is written under before ``os.replace`` moves it into place."""
    return path.with_name(f".{path.name}.{os.getpid()}.partial{path.suffix}")


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove the temporary files that jobs no longer running left in ``out``; returns them."""
    removed = []
    for path in out.glob(".*.partial*"):
        match = _PARTIAL.match(path.name)
        if match is None or not path.is_file() or _alive(int(match["pid"])):
            continue
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    tmp = partial_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_npz(path: Path, arrays: Mapping[str, Any]) -> Path:
    """``np.savez_compressed`` of ``arrays`` to ``path``, atomically."""
    tmp = partial_path(path)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_png(path: Path, rgb: np.ndarray) -> Path:
    """An RGB uint8 (H, W, 3) picture as PNG at ``path``, atomically."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"OpenCV could not encode {path} as PNG")
    return write_atomic(path, png.tobytes())


def grid_fields(grid: BEVGrid) -> dict[str, Any]:
    """The grid as npz fields: ``rows``, ``cols``, ``resolution`` (m) and ``extent`` [x_min, x_max, y_min, y_max] (m)."""
    fwd, lat = grid.extent_m
    return {
        "rows": np.int64(grid.rows),
        "cols": np.int64(grid.cols),
        "resolution": np.float64(grid.resolution),
        "extent": np.array([-fwd, fwd, -lat, lat], dtype=np.float64),
    }


# ---------------------------------------------------------------------------------------------- model
class BEVPredictor(L.LightningModule):
    """The network under Lightning's predict loop: ``predict_step`` returns probabilities and what the writer needs.

    ``predict_step(batch)`` (a ``bev360.data.frames.collate_frames`` batch) runs the network on the frames not
    yet done and returns ``prob`` float32 (N, R, C) = sigmoid of the seg logits, ``center`` float32 (N, R, C),
    ``offset`` float32 (2 channels, (N, 2, R, C)), ``mask`` bool (N, R, C), all on the CPU, N = frames not done
    (None when none), plus the batch's ``stem``, ``source``, ``display``, ``done`` and ``skipped`` lists.
    """

    def __init__(self, net: BEVNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """The network's outputs for ``image`` (B, 3, H, W) in [0, 1]."""
        return self.net(image)

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int = 0) -> dict[str, Any]:
        """Outputs of the batch's frames that are not done (see the class docstring)."""
        result: dict[str, Any] = {
            key: batch[key] for key in ("stem", "source", "display", "size", "done", "skipped", "index")
        }
        todo = [i for i, done in enumerate(batch["done"]) if not done]
        result.update(prob=None, center=None, offset=None, mask=None)
        if batch["image"] is None or not todo:
            return result
        image = batch["image"] if len(todo) == len(batch["done"]) else batch["image"][todo]
        out = self.net(image)
        result["prob"] = torch.sigmoid(out["seg"].float())[:, 0].cpu()
        result["center"] = out["center"].float()[:, 0].cpu()
        result["offset"] = out["offset"].float().cpu()
        result["mask"] = out["mask"][:, 0].bool().cpu()
        return result


# ---------------------------------------------------------------------------------------------- writer
class PredictionWriter(BasePredictionWriter):
    """Writes each predicted frame's ``<stem>.npz`` and ``<stem>.png``, and ``bev.mp4`` for a video input.

    Args:
        out: the output folder (created).
        grid: the model's output grid (in the npz and the pictures).
        threshold: the probability above which a cell counts as vehicle in the pictures (stored in the npz).
        png: write ``<stem>.png``.
        fps: frame rate of ``bev.mp4``; None writes no video.
        overwrite: predict frames whose npz exists too (False: ``is_done`` says they are done).
        title: the picture title before the stem (e.g. the checkpoint's name).
        input_format: the layout of the frames as read (``input_format`` of the predict config): the pictures show
            a raw ``dual_fisheye`` frame upright, as the network sees it.

    After the predict loop: ``written`` (stems written), ``already_done`` (stems whose npz was there),
    ``skipped`` ((source, reason) of unreadable files), ``video`` (path of ``bev.mp4`` or None).
    """

    def __init__(
        self,
        out: str | Path,
        grid: BEVGrid,
        threshold: float = 0.5,
        png: bool = True,
        fps: float | None = None,
        overwrite: bool = False,
        title: str | None = None,
        input_format: str = "dual_fisheye",
    ) -> None:
        super().__init__(write_interval="batch")
        self.out = Path(out)
        self.grid = grid
        self.threshold = float(threshold)
        self.png = bool(png)
        self.fps = None if fps is None else float(fps)
        self.overwrite = bool(overwrite)
        self.title = title
        self.input_format = str(input_format)
        self.written: list[str] = []
        self.already_done: list[str] = []
        self.skipped: list[tuple[str, str]] = []
        self.video: Path | None = None
        self._video_writer: cv2.VideoWriter | None = None
        self._video_tmp: Path | None = None
        self._video_size: tuple[int, int] | None = None

    @property
    def pictures(self) -> bool:
        """Whether frames need a picture (a PNG, or a video frame)."""
        return self.png or self.fps is not None

    def npz_path(self, stem: str) -> Path:
        return self.out / f"{stem}.npz"

    def is_done(self, stem: str) -> bool:
        """Whether frame ``stem`` is predicted already (its npz exists) and ``overwrite`` is off."""
        return not self.overwrite and self.npz_path(stem).is_file()

    def picture(
        self, display: np.ndarray, prob: np.ndarray, stem: str, size: tuple[int, int] | None = None
    ) -> np.ndarray:
        """``bev360.viz.prediction_picture`` of one frame; ``size`` (W, H) of the frame as read, for the title."""
        from bev360.viz import prediction_picture

        title = f"{self.title}: {stem}" if self.title else stem
        return prediction_picture(
            display,
            prob,
            self.grid,
            threshold=self.threshold,
            title=title,
            input_size=size,
            input_format=self.input_format,
        )

    def write_on_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        prediction: Any,
        batch_indices: Sequence[int] | None,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Write the batch's frames (npz after png), warn about its skipped files, add its pictures to the video."""
        for source, reason in prediction["skipped"]:
            log.warning(f"skipping {source}: {reason}; the job goes on without it")
            self.skipped.append((source, reason))
        k = 0
        for i, stem in enumerate(prediction["stem"]):
            display = prediction["display"][i]
            size = prediction["size"][i]
            if prediction["done"][i]:
                self.already_done.append(stem)
                if self.fps is not None:
                    self._add_to_video(self.picture(display, self._stored_prob(stem), stem, size))
                continue
            prob = prediction["prob"][k].numpy()
            arrays = {
                "seg": prob.astype(np.float32),
                "center": prediction["center"][k].numpy().astype(np.float32),
                "offset": prediction["offset"][k].numpy().astype(np.float32),
                "mask": prediction["mask"][k].numpy().astype(bool),
                **grid_fields(self.grid),
                "threshold": np.float64(self.threshold),
                "stem": np.str_(stem),
                "source": np.str_(prediction["source"][i]),
            }
            k += 1
            if self.pictures:
                picture = self.picture(display, prob, stem, size)
                if self.png:
                    write_png(self.out / f"{stem}.png", picture)
                if self.fps is not None:
                    self._add_to_video(picture)
            write_npz(self.npz_path(stem), arrays)
            self.written.append(stem)

    def _stored_prob(self, stem: str) -> np.ndarray:
        path = self.npz_path(stem)
        try:
            with np.load(path) as data:
                prob = np.asarray(data["seg"], dtype=np.float32)
        except Exception as err:
            raise RuntimeError(
                f"{path} (a frame of an earlier job in out={self.out}) does not load ({type(err).__name__}: {err}); "
                "delete it, or rerun with overwrite=true"
            ) from err
        if prob.shape != self.grid.shape:
            raise RuntimeError(
                f"{path} holds a {prob.shape} map, but this model's grid is {self.grid.shape}: out={self.out} holds "
                "another model's predictions; use another out or overwrite=true"
            )
        return prob

    def _add_to_video(self, picture: np.ndarray) -> None:
        h, w = picture.shape[:2]
        assert self.fps is not None  # only called for a video input
        if self._video_writer is None:
            self._video_tmp = partial_path(self.out / VIDEO_FILE)
            writer = cv2.VideoWriter(str(self._video_tmp), cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h))
            if not writer.isOpened():
                raise OSError(f"OpenCV cannot write an mp4v video to {self._video_tmp}")
            self._video_writer, self._video_size = writer, (w, h)
        elif (w, h) != self._video_size:
            raise RuntimeError(
                f"a BEV picture is {w} × {h}, the frames of {VIDEO_FILE} are {self._video_size}: OpenCV would drop it"
            )
        self._video_writer.write(np.ascontiguousarray(picture[..., ::-1]))

    def on_predict_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Close ``bev.mp4`` and move it into place."""
        if self._video_writer is None or self._video_tmp is None:
            return
        self._video_writer.release()
        self._video_writer = None
        self.video = self.out / VIDEO_FILE
        os.replace(self._video_tmp, self.video)
        self._video_tmp = None

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        """Drop the unfinished video."""
        if self._video_writer is not None:
            self._video_writer.release()
            self._video_writer = None
        if self._video_tmp is not None:
            self._video_tmp.unlink(missing_ok=True)
            self._video_tmp = None


# ---------------------------------------------------------------------------------------------- the task
def check_options(cfg: DictConfig) -> None:
    """Refuse option values predict cannot use, naming the key and what it takes."""
    problems = []
    if cfg.input_format not in INPUT_FORMATS:
        problems.append(f"input_format={cfg.input_format}: expected one of {', '.join(INPUT_FORMATS)}")
    if cfg.device not in DEVICES:
        problems.append(f"device={cfg.device}: expected one of {', '.join(DEVICES)}")
    for key, low in (("batch_size", 1), ("num_workers", 0), ("stride", 1)):
        value = cfg.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            problems.append(f"{key}={value}: expected an integer >= {low}")
    limit = cfg.get("limit")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        problems.append(f"limit={limit}: expected an integer >= 1, or null for every frame")
    threshold = cfg.get("threshold")
    if isinstance(threshold, bool) or not isinstance(threshold, int | float) or not 0.0 < threshold < 1.0:
        problems.append(f"threshold={threshold}: expected a probability strictly between 0 and 1")
    fps = OmegaConf.select(cfg, "video.fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0):
        problems.append(f"video.fps={fps}: expected a frame rate > 0, or null for the input's")
    max_pixels = cfg.get("max_pixels", MAX_FRAME_PIXELS)
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, int) or max_pixels < 1:
        problems.append(f"max_pixels={max_pixels}: expected an integer >= 1 (pixels per frame)")
    if problems:
        raise ValueError("bev360.predict options:\n" + "\n".join(f"  {p}" for p in problems))


def video_fps(cfg: DictConfig, source: FrameSource) -> float | None:
    """Frame rate of ``bev.mp4``: ``video.fps``, else the input's divided by ``stride``; None for images."""
    if not source.is_video:
        return None
    fps = OmegaConf.select(cfg, "video.fps")
    if fps is not None:
        return float(fps)
    if source.fps is None:
        raise ValueError(
            f"input={source.path}: the video reports no frame rate; set video.fps=<frames per second> for bev.mp4"
        )
    return source.fps / int(cfg.stride)


@task_wrapper
def predict(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Predict ``cfg.input`` with ``cfg.ckpt_path`` into ``cfg.out``; returns (summary, objects).

    ``objects`` holds ``model`` (the ``LoadedModel``), ``predictor``, ``datamodule``, ``writer`` and ``trainer``.
    Raises the input errors of ``bev360.data.frames.open_source``, the model errors of
    ``bev360.inference.load_model`` (``UnregisteredTargetError`` for a crafted checkpoint, before anything is
    built or written), and ``EmptyInputError`` at the end when no frame could be read at all.
    """
    from bev360.inference import load_model

    start = time.perf_counter()
    check_config(cfg, source="the predict config")
    check_options(cfg)
    source = open_source(cfg.input)
    fps = video_fps(cfg, source)
    out = Path(cfg.out).expanduser()
    if problems := out_problems(str(cfg.out)):
        raise OutputError(problems[0])
    model = load_model(cfg.ckpt_path)
    out.mkdir(parents=True, exist_ok=True)
    for stale in remove_stale_partials(out):
        log.info(f"removed {stale}, left by an interrupted job")
    writer = PredictionWriter(
        out,
        model.grid,
        threshold=float(cfg.threshold),
        png=bool(cfg.png),
        fps=fps,
        overwrite=bool(cfg.overwrite),
        title=Path(str(cfg.ckpt_path)).name,
        input_format=str(cfg.input_format),
    )
    datamodule = PredictDataModule(
        source,
        input_format=str(cfg.input_format),
        image_size=model.image_size,
        camera=model.camera,
        batch_size=int(cfg.batch_size),
        num_workers=int(cfg.num_workers),
        display=writer.pictures,
        stride=int(cfg.stride),
        limit=cfg.get("limit"),
        is_done=writer.is_done,
        pin_memory=str(cfg.device) != "cpu" and torch.cuda.is_available(),
        max_pixels=int(cfg.get("max_pixels", MAX_FRAME_PIXELS)),
    )
    writer.already_done.extend(p.stem for p in datamodule.already_done)
    predictor = BEVPredictor(model.net)
    trainer = L.Trainer(
        accelerator=str(cfg.device),
        devices=1,
        precision=cfg.precision,
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        enable_progress_bar=bool(cfg.progress),
        callbacks=[writer],
        default_root_dir=str(out),
    )
    status = "failed"
    try:
        with warnings.catch_warnings():
            # Frames carry their stems, so the writer needs no batch indices, which a video's loader cannot give.
            warnings.filterwarnings("ignore", message="Couldn't infer the batch indices")
            # A video's length is its frame count, for the progress bar; one worker decodes it (frames.py).
            warnings.filterwarnings("ignore", message="Your `IterableDataset` has `__len__` defined")
            trainer.predict(predictor, datamodule=datamodule, return_predictions=False)
        status = "done"
    finally:
        summary = {
            "status": status,
            "input": str(source.path),
            "input_format": str(cfg.input_format),
            "ckpt_path": str(cfg.ckpt_path),
            "out": str(out),
            "frames": len(writer.written) + len(writer.already_done),
            "written": len(writer.written),
            "already_done": len(writer.already_done),
            "skipped": len(writer.skipped),
            "skipped_files": [{"file": f, "reason": r} for f, r in writer.skipped],
            "video": str(writer.video) if writer.video else None,
            "fps": fps,
            "threshold": float(cfg.threshold),
            "device": str(trainer.strategy.root_device),
            "precision": str(trainer.precision),
            "image_size": list(model.image_size),
            "grid": {"rows": model.grid.rows, "cols": model.grid.cols, "resolution": model.grid.resolution},
            "wall_time_s": round(time.perf_counter() - start, 2),
        }
        write_atomic(out / SUMMARY_FILE, (json.dumps(summary, indent=2) + "\n").encode())
    print_predict_summary(summary)
    if summary["frames"] == 0:
        raise EmptyInputError(
            f"input={source.path}: no frame could be read ({summary['skipped']} file(s) skipped, see the warnings "
            f"and {out / SUMMARY_FILE})"
        )
    objects = {
        "model": model,
        "predictor": predictor,
        "datamodule": datamodule,
        "writer": writer,
        "trainer": trainer,
    }
    return summary, objects


def print_predict_summary(summary: Mapping[str, Any]) -> None:
    """Print the end-of-job lines: frames written and already there, skipped files, the outputs."""
    from rich.console import Console

    console = Console()
    console.print(
        f"bev360 predict: {summary['written']} frame(s) written, {summary['already_done']} already in out, "
        f"{summary['skipped']} file(s) skipped ({summary['wall_time_s']:.1f} s on {summary['device']})",
        soft_wrap=True,
    )
    for item in summary["skipped_files"]:
        console.print(f"  skipped {item['file']}: {item['reason']}", soft_wrap=True)
    console.print(f"out: {summary['out']}", soft_wrap=True)
    if summary["video"]:
        console.print(f"video: {summary['video']} ({summary['fps']:g} fps)", soft_wrap=True)
    console.print(f"summary: {Path(summary['out']) / SUMMARY_FILE}", soft_wrap=True)


#: Options without a default: the command line must set them.
REQUIRED = ("ckpt_path", "input", "out")


def override_values(argv: Sequence[str]) -> dict[str, str]:
    """The plain ``key=value`` overrides of ``argv`` (program name first) as Hydra reads them: quotes and escapes
    removed (``'input="frame ü,1.png"'`` is the file ``frame ü,1.png``). Sweeps, deletions, interpolations and
    overrides Hydra cannot parse are left out (Hydra reports the last itself)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    values = {}
    for arg in argv[1:]:
        if arg.startswith("-") or "=" not in arg:
            continue
        try:
            (override,) = parser.parse_overrides([arg])
        except HydraException:
            continue
        value = override.value()
        plain = isinstance(value, str | int | float) and not isinstance(value, bool)
        if override.is_sweep_override() or not plain:
            continue
        if "${" not in str(value):
            values[override.key_or_group] = str(value)
    return values


def missing_paths(argv: Sequence[str]) -> list[str]:
    """What is wrong with the ``ckpt_path`` / ``input`` / ``out`` paths ``argv`` names, checked before Hydra creates
    ``out``: a missing input would otherwise leave an ``out`` folder holding only the log of the failure, and an
    ``out`` that is a file would end in Hydra's traceback."""
    problems = []
    values = override_values(argv)
    for key in ("ckpt_path", "input"):
        value = values.get(key)
        if value and not Path(value).expanduser().exists():
            what = "an image, folder or video"
            if key == "ckpt_path":
                what = "a checkpoint (.ckpt) or pretrained folder"
            problems.append(f"{key}={value}: no such file or folder (expected {what})")
    if values.get("out"):
        problems += out_problems(values["out"])
    return problems


def missing_options(argv: Sequence[str]) -> list[str]:
    """The ``REQUIRED`` options ``argv`` (the command line, program name first) does not set; [] when it passes a
    flag (``--help``, ``--cfg job``, ``-m``, ...), which Hydra answers itself."""
    args = list(argv[1:])
    if any(arg.startswith("-") for arg in args):
        return []
    given = {arg.partition("=")[0].lstrip("+~") for arg in args if "=" in arg}
    return [key for key in REQUIRED if key not in given]


def command_line_problems(argv: Sequence[str]) -> list[str]:
    """What the command line gets wrong before Hydra runs (and creates ``out``): required options it leaves out,
    paths that are not there, an ``out`` that cannot be a folder. One line each; [] when it may run."""
    if missing := missing_options(argv):
        return [
            f"bev360.predict needs {', '.join(f'{k}=...' for k in REQUIRED)}; missing: {', '.join(missing)} "
            "(see python -m bev360.predict --help)"
        ]
    return missing_paths(argv)


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="predict")
def main(cfg: DictConfig) -> None:
    """Hydra entry point: bad input (a crafted checkpoint, an unreadable input, ...) is one line and exit status 2."""
    with user_errors((OutputError,)):
        predict(cfg)


if __name__ == "__main__":
    sys.argv = null_group_overrides(sys.argv)
    if problems := command_line_problems(sys.argv):
        print("\n".join(f"error: {p}" for p in problems), file=sys.stderr)
        sys.exit(2)
    hydra_command(main, "predict", extra_errors=(OutputError,))
