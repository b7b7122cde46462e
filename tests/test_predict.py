"""bev360.predict: a trained model on one's own frames (images, folders, videos; raw or equirect), its outputs,
resume, and every bad input it handles."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from hydra.core.global_hydra import GlobalHydra

from bev360.data import layout
from bev360.data.dataset import Dur360BEVDataset
from bev360.data.frames import EmptyInputError, FrameShapeError, FrameTooLargeError, InputError
from bev360.inference import load_model
from bev360.lit_module import CONFIG_KEY
from bev360.predict import (
    SUMMARY_FILE,
    VIDEO_FILE,
    OutputError,
    command_line_problems,
    missing_options,
    predict,
)
from bev360.registry import UnregisteredTargetError
from helpers.ci import REPO, marker_node
from helpers.config import TINY_IMAGE, compose_config
from helpers.images import declared_png

#: Frames of the tiny set the tests predict (its first four, all in the training split).
FRAMES = 4
#: Size of the test panoramas (2:1, a few times the 64 × 128 frames' angular density).
PANO = (256, 512)
#: Size at which the agreement test ray-casts raw frames of the same scenes: twice the network input, as a camera
#: records more pixels than a small model takes (predict shrinks them by area averaging, as it does panoramas).
CAMERA_FRAME = (128, 256)
#: Least pooled IoU of the thresholded maps from the panoramas and from raw frames of the same scenes (the issue's
#: bar), and against the stored frames. Measured with ``confident_run``'s model, panoramas stitched with the lens
#: vignetting, on a 2-core AMD EPYC with AVX-512: against the 128 × 256 raw frames 0.960 / 0.991 / 0.978 / 0.968
#: per frame (pooled 0.974); against the tiny set's stored 64 × 128 frames pooled 0.943 (0.91 from flat-field
#: panoramas), per frame down to 0.84 on frame 0. That 0.84 is the model's own spread, not the remap: raw frames of
#: the same scene ray-cast at 128 × 256 agree with the stored ones on frame 0 at 0.85 too (the stored frames are
#: ray-cast at 64 × 128, one ray per pixel; the others are averaged down from more rays, and a model trained on 6
#: frames keys on pixels).
AGREEMENT_IOU = 0.9
#: Least IoU per frame against the raw frames. The model the test trains differs in its last bits from one CPU to
#: another: on a 2-core AMD EPYC with AVX2 only, 0.897 / 0.983 / 0.981 / 0.967 (pooled 0.960; stored frames pooled
#: 0.962), frame 0 again the weakest.
PER_FRAME_IOU = 0.85
#: Frame rate of the test video.
FPS = 5.0

PredictFn = Callable[..., tuple[dict[str, Any], dict[str, Any]]]


@pytest.fixture(scope="module")
def ckpt(trained_run: dict[str, Any]) -> Path:
    path = trained_run["output_dir"] / "checkpoints" / "last.ckpt"
    assert path.is_file()
    return path


@pytest.fixture(scope="module")
def raw_frames(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the tiny set's first 4 stored (raw dual-fisheye) frames."""
    folder = tmp_path_factory.mktemp("raw_frames")
    for path in sorted((tiny_dataset / "image" / "data").glob("*.png"))[:FRAMES]:
        shutil.copy(path, folder / path.name)
    return folder


@pytest.fixture(scope="module")
def panoramas(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Equirect panoramas of the same 4 scenes (the tiny set is generated with seed 0), named by the frame stems,
    stitched as the frames' lenses saw them (``lens_vignetting``: no flat-field correction)."""
    from bev360.data.synthetic import equirect_frame

    folder = tmp_path_factory.mktemp("panoramas")
    for i in range(FRAMES):
        pano = equirect_frame(seed=0, index=i, image_size=PANO, lens_vignetting=True)
        layout.write_image(folder / f"{layout.stem(i)}.png", pano)
    return folder


@pytest.fixture(scope="module")
def camera_frames(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Raw dual-fisheye frames of the same 4 scenes, ray-cast at ``CAMERA_FRAME`` with everything the stored
    frames carry (vignetting, blur, noise) and stored in the camera's layout, named by the frame stems."""
    from bev360.data.images import upright_to_raw
    from bev360.data.synthetic import frame_scene, render_frame

    folder = tmp_path_factory.mktemp("camera_frames")
    for i in range(FRAMES):
        upright, _ = render_frame(frame_scene(0, i), None, CAMERA_FRAME)
        layout.write_image(folder / f"{layout.stem(i)}.png", upright_to_raw(upright))
    return folder


@pytest.fixture
def run_predict(ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[PredictFn]:
    """run_predict(input, out=None, *overrides) → predict() in-process, from a working dir that must stay empty."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)

    def _run(input: Path, *overrides: str, out: Path | None = None, ckpt_path: Path | None = None) -> Any:
        out = out or tmp_path / "out"
        cfg = compose_config(
            "predict",
            [f"ckpt_path={ckpt_path or ckpt}", f"input={input}", f"out={out}", "progress=false", *overrides],
        )
        return predict(cfg)

    yield _run
    GlobalHydra.instance().clear()
    assert not any(cwd.iterdir()), f"predict wrote into the working dir: {sorted(cwd.iterdir())}"


def seg_of(out: Path, stem: str) -> np.ndarray:
    with np.load(out / f"{stem}.npz") as data:
        return data["seg"]


def stems(n: int = FRAMES) -> list[str]:
    return [layout.stem(i) for i in range(n)]


def write_video(path: Path, frames: list[np.ndarray], fps: float = FPS) -> Path:
    """An mp4v video of RGB frames."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened()
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    return path


def video_frames(path: Path) -> tuple[int, float, tuple[int, int]]:
    """(frames decoded, fps, (width, height)) of a video."""
    cap = cv2.VideoCapture(str(path))
    n, size = 0, (0, 0)
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n, size = n + 1, (frame.shape[1], frame.shape[0])
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    cap.release()
    return n, fps, size


# ---------------------------------------------------------------------------------------------- outputs
def test_predict_over_a_folder_of_raw_frames(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path
) -> None:
    summary, objects = run_predict(raw_frames)
    out = tmp_path / "out"
    names = {p.name for p in out.iterdir()}
    assert names == {f"{s}.{ext}" for s in stems() for ext in ("npz", "png")} | {SUMMARY_FILE}
    grid = objects["model"].grid
    assert grid.shape == (40, 40)
    pictures = set()
    for stem in stems():
        with np.load(out / f"{stem}.npz") as data:
            assert data["seg"].dtype == np.float32 and data["seg"].shape == (40, 40)
            assert 0.0 <= data["seg"].min() and data["seg"].max() <= 1.0
            assert data["center"].shape == (40, 40) and data["offset"].shape == (2, 40, 40)
            assert data["mask"].dtype == bool and data["mask"].shape == (40, 40)
            assert (int(data["rows"]), int(data["cols"]), float(data["resolution"])) == (40, 40, 2.5)
            np.testing.assert_array_equal(data["extent"], [-50.0, 50.0, -50.0, 50.0])
            assert float(data["threshold"]) == 0.5 and str(data["stem"]) == stem
            assert str(data["source"]) == str(raw_frames / f"{stem}.png")
        picture = cv2.imread(str(out / f"{stem}.png"))
        assert picture is not None
        pictures.add(picture.shape)
    assert len(pictures) == 1  # one size for every frame
    on_disk = json.loads((out / SUMMARY_FILE).read_text())
    assert on_disk == summary
    assert summary["status"] == "done" and summary["written"] == summary["frames"] == FRAMES
    assert summary["skipped"] == 0 and summary["already_done"] == 0 and summary["video"] is None
    assert summary["image_size"] == list(TINY_IMAGE) and summary["precision"] == "32-true"


def test_predict_on_dataset_frames_equals_the_network_eval_runs(
    run_predict: PredictFn, raw_frames: Path, ckpt: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    """The npz of a stored frame is sigmoid(seg) of the network on the dataset's own item of that frame, both for
    ``load_model``'s network and for the one ``bev360.eval.evaluate`` rebuilds."""
    from bev360.eval import evaluate

    run_predict(raw_frames, "batch_size=3")  # two batches, the last one short
    out = tmp_path / "out"
    model = load_model(ckpt)
    dataset = Dur360BEVDataset(tiny_dataset, split="all", image_size=TINY_IMAGE, grid=model.grid)
    items = [dataset[i] for i in range(FRAMES)]
    assert [item["stem"] for item in items] == stems()
    images = torch.stack([item["image"] for item in items])
    predicted = np.stack([seg_of(out, s) for s in stems()])

    with torch.no_grad():
        direct = torch.sigmoid(model.net(images)["seg"])[:, 0].numpy()
    assert np.abs(predicted - direct).max() <= 1e-5

    eval_cfg = compose_config(
        "eval",
        [
            f"ckpt_path={ckpt}",
            f"paths.output_dir={tmp_path / 'eval'}",
            f"paths.log_dir={tmp_path / 'logs'}",
            "trainer.enable_progress_bar=false",
        ],
    )
    _, objects = evaluate(eval_cfg)
    eval_net = objects["model"].net.eval()
    assert not eval_net.rand_flip
    with torch.no_grad():
        evaluated = torch.sigmoid(eval_net(images)["seg"])[:, 0].numpy()
    assert np.abs(predicted - evaluated).max() <= 1e-5
    # not a constant map: the frames differ, so do their predictions
    assert np.abs(predicted[0] - predicted[1]).max() > 1e-3


def test_predict_over_a_video(run_predict: PredictFn, raw_frames: Path, tmp_path: Path) -> None:
    frames = [layout.read_image(raw_frames / f"{s}.png") for s in stems()]
    video = write_video(tmp_path / "drive.mp4", frames)
    summary, _ = run_predict(video, "batch_size=3")
    out = tmp_path / "out"
    video_stems = [f"drive_{i:06d}" for i in range(FRAMES)]
    assert sorted(p.stem for p in out.glob("*.npz")) == video_stems
    assert sorted(p.stem for p in out.glob("*.png")) == video_stems
    n, fps, size = video_frames(out / VIDEO_FILE)
    picture = cv2.imread(str(out / f"{video_stems[0]}.png"))
    assert n == FRAMES and fps == pytest.approx(FPS) and size == (picture.shape[1], picture.shape[0])
    assert summary["video"] == str(out / VIDEO_FILE) and summary["fps"] == pytest.approx(FPS)
    assert summary["written"] == FRAMES and summary["input"] == str(video)
    assert not list(out.glob(".*"))  # no temporary file left


def test_predict_over_a_video_with_stride_limit_and_frame_rate(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path
) -> None:
    frames = [layout.read_image(raw_frames / f"{s}.png") for s in stems()]
    video = write_video(tmp_path / "drive.mp4", frames + frames)  # 8 frames
    summary, objects = run_predict(video, "stride=3", "limit=2", "video.fps=2.5", "png=false", "batch_size=1")
    out = tmp_path / "out"
    assert objects["trainer"].num_predict_batches == [
        2
    ]  # the progress bar's total: 8 frames, stride 3, limit 2
    assert sorted(p.name for p in out.glob("*.npz")) == ["drive_000000.npz", "drive_000003.npz"]
    assert not list(out.glob("*.png"))
    n, fps, _ = video_frames(out / VIDEO_FILE)
    assert n == 2 and fps == pytest.approx(2.5) and summary["written"] == 2


@pytest.mark.parametrize(
    ("frame_count", "stride", "limit", "length"),
    [(8, 1, None, 8), (8, 3, None, 3), (8, 3, 2, 2), (7, 2, 9, 4)],
)
def test_a_video_with_a_frame_count_has_a_length(
    raw_frames: Path, tmp_path: Path, frame_count: int, stride: int, limit: int | None, length: int
) -> None:
    """The container's frame count gives the loader a length (the progress bar's total); the frames yielded are
    that many when the count is right, and decoding still stops where the video ends when it is not."""
    from bev360.data.frames import PredictVideoFrames

    frames = [layout.read_image(raw_frames / f"{s}.png") for s in stems()]
    video = write_video(tmp_path / "drive.mp4", (frames * 2)[:frame_count])
    dataset = PredictVideoFrames(
        video, image_size=TINY_IMAGE, stride=stride, limit=limit, frame_count=frame_count
    )
    assert len(dataset) == length and len(list(dataset)) == length
    wrong = PredictVideoFrames(video, image_size=TINY_IMAGE, stride=stride, limit=limit, frame_count=100)
    assert len(list(wrong)) == length  # a count that is too high: the video's end still ends the loader
    with pytest.raises(TypeError, match="reports no frame count"):
        len(PredictVideoFrames(video, image_size=TINY_IMAGE))


def test_predict_over_equirect_panoramas_agrees_with_the_raw_frames(
    run_predict: PredictFn,
    raw_frames: Path,
    camera_frames: Path,
    panoramas: Path,
    tmp_path: Path,
    tiny_dataset: Path,
    confident_run: dict[str, Any],
) -> None:
    """Equirect panoramas of the same scenes give what the raw frames give, at the network input and at its output.

    The input: the upright frame predict makes from each panorama is close to the dataset's stored frame of
    that scene inside the lens circles (both carry the lens vignetting; their sensor noise differs), much closer
    than to the other frames. The output, with ``confident_run``'s model, the masks thresholded at 0.5 (neither
    empty nor everything): the panoramas' and the raw ``camera_frames``' masks overlap with an IoU of at least
    ``PER_FRAME_IOU`` on every frame and of ``AGREEMENT_IOU`` pooled, clearly more than with the maps of other frames,
    or the panorama maps turned upside down or mirrored; against the stored 64 × 128 frames the pooled IoU is
    at least ``AGREEMENT_IOU`` too.
    """
    from bev360.data.frames import PredictFrames
    from bev360.geometry import equirect_remap

    ckpt = confident_run["ckpt"]
    run_predict(raw_frames, out=tmp_path / "stored", ckpt_path=ckpt)
    run_predict(camera_frames, out=tmp_path / "raw", ckpt_path=ckpt)
    summary, objects = run_predict(
        panoramas, "input_format=equirect", out=tmp_path / "equirect", ckpt_path=ckpt
    )
    assert summary["written"] == FRAMES and summary["input_format"] == "equirect"

    model = objects["model"]
    frames = PredictFrames(
        sorted(panoramas.glob("*.png")), "equirect", model.image_size, model.camera, display=False
    )
    dataset = Dur360BEVDataset(tiny_dataset, split="all", image_size=TINY_IMAGE, grid=model.grid)
    _, _, inside = equirect_remap(model.camera, model.image_size, PANO)
    remapped = [frames[i]["image"].numpy() for i in range(FRAMES)]
    stored_inputs = [dataset[i]["image"].numpy() for i in range(FRAMES)]
    for i in range(FRAMES):
        mad = [float(np.abs(remapped[i] - stored_inputs[j])[:, inside].mean()) for j in range(FRAMES)]
        assert mad[i] * 2 < min(m for j, m in enumerate(mad) if j != i), (i, mad)

    stored, raw, pano = (
        np.stack([seg_of(tmp_path / out, s) for s in stems()]) for out in ("stored", "raw", "equirect")
    )
    threshold = 0.5
    for maps in (stored, raw, pano):
        share = (maps > threshold).mean(axis=(1, 2))
        assert (share > 0).all() and (share < 0.5).all(), share  # every mask holds cells, none is everything
    per_frame = [thresholded_iou(raw[i : i + 1], pano[i : i + 1], threshold) for i in range(FRAMES)]
    matched = thresholded_iou(raw, pano, threshold)
    others = [thresholded_iou(raw, np.roll(pano, k, axis=0), threshold) for k in range(1, FRAMES)]
    others += [
        thresholded_iou(raw, pano[:, ::-1], threshold),
        thresholded_iou(raw, pano[:, :, ::-1], threshold),
    ]
    vs_stored = thresholded_iou(stored, pano, threshold)
    print(
        f"raw vs equirect: IoU per frame {np.round(per_frame, 3)}, pooled {matched:.3f} at {threshold}; other "
        f"pairings {np.round(others, 3)}; stored 64 x 128 frames vs equirect: pooled {vs_stored:.3f}"
    )
    assert min(per_frame) >= PER_FRAME_IOU and matched >= AGREEMENT_IOU, (per_frame, matched, others)
    assert matched > max(others) + 0.2, (matched, others)
    assert vs_stored >= AGREEMENT_IOU, vs_stored


def thresholded_iou(raw: np.ndarray, other: np.ndarray, threshold: float) -> float:
    """IoU of the cells above ``threshold`` in two stacks of maps."""
    a, b = raw > threshold, other > threshold
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_an_equirect_input_averages_the_panorama_over_each_network_pixel() -> None:
    """A fine-grained panorama (independent random pixels, 2048 × 1024) becomes a smooth network input: predict
    remaps it to the camera's full frame and shrinks that by area averaging, as a recorded frame is, so each
    64 × 128 input pixel is the mean of hundreds of panorama pixels. One bilinear sample per input pixel (the
    panorama remapped straight at the network size) keeps the panorama's pixel-to-pixel spread instead."""
    from bev360.data.frames import to_network_input
    from bev360.geometry import DualFisheyeCamera, equirect_remap, equirect_to_upright

    camera = DualFisheyeCamera()  # its frame: 640 × 1280
    pano = np.random.default_rng(0).integers(0, 256, (1024, 2048, 3), dtype=np.uint8)
    image = to_network_input(pano, "equirect", TINY_IMAGE, camera).numpy()
    assert image.shape == (3, *TINY_IMAGE) and image.dtype == np.float32
    _, _, inside = equirect_remap(camera, TINY_IMAGE, pano.shape[:2])
    core = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # off the lens edges
    spread = float(image[:, core].std())
    direct = equirect_to_upright(pano, camera, TINY_IMAGE)[core] / 255.0
    assert float(np.abs(image[:, core].mean() - 0.5)) < 0.01  # the panorama's mean grey
    assert spread < 0.05 and float(direct.std()) > 4 * spread, (spread, float(direct.std()))


@pytest.mark.parametrize(
    ("camera_size", "image_size", "expected"),
    [
        ((640, 1280), (64, 128), (640, 1280)),
        ((640, 1280), (640, 1280), (640, 1280)),
        ((32, 64), (64, 128), (64, 128)),
    ],
)
def test_a_panorama_is_remapped_at_the_camera_frame_size_never_below_the_network_size(
    camera_size: tuple[int, int], image_size: tuple[int, int], expected: tuple[int, int]
) -> None:
    from bev360.data.frames import equirect_frame_size, to_network_input
    from bev360.geometry import DualFisheyeCamera

    camera = DualFisheyeCamera(image_size=camera_size)
    assert equirect_frame_size(camera, image_size) == expected
    pano = np.full((128, 256, 3), 200, np.uint8)
    image = to_network_input(pano, "equirect", image_size, camera)
    assert tuple(image.shape) == (3, *image_size)
    assert float(image.max()) == pytest.approx(200 / 255)  # inside the lenses: the panorama's grey


# ---------------------------------------------------------------------------------------------- resume
def test_rerun_predicts_only_missing_frames_and_removes_stale_temporaries(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    run_predict(raw_frames)
    first, second = stems()[:2]
    (out / f"{first}.npz").unlink()  # a frame a killed job had not finished
    (out / f"{first}.png").write_bytes(b"half a picture")  # its picture was cut short
    dead = _dead_pid()
    stale = out / f".{first}.npz.{dead}.partial.npz"
    stale.write_bytes(b"partial")
    kept = {s: ((out / f"{s}.npz").read_bytes(), (out / f"{s}.npz").stat().st_mtime_ns) for s in stems()[1:]}

    summary, _ = run_predict(raw_frames)
    assert summary["written"] == 1 and summary["already_done"] == FRAMES - 1 and summary["frames"] == FRAMES
    assert not stale.exists()
    assert cv2.imread(str(out / f"{first}.png")) is not None  # redone whole
    for s, (data, mtime) in kept.items():
        assert (out / f"{s}.npz").read_bytes() == data and (out / f"{s}.npz").stat().st_mtime_ns == mtime

    summary, _ = run_predict(raw_frames, "overwrite=true")
    assert summary["written"] == FRAMES and summary["already_done"] == 0
    assert (out / f"{second}.npz").stat().st_mtime_ns != kept[second][1]


def test_rerun_of_a_video_rebuilds_its_video_from_all_frames(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path
) -> None:
    frames = [layout.read_image(raw_frames / f"{s}.png") for s in stems()]
    video = write_video(tmp_path / "drive.mp4", frames)
    out = tmp_path / "out"
    run_predict(video)
    (out / "drive_000002.npz").unlink()
    (out / VIDEO_FILE).unlink()
    summary, _ = run_predict(video)
    assert summary["written"] == 1 and summary["already_done"] == FRAMES - 1
    assert video_frames(out / VIDEO_FILE)[0] == FRAMES


def test_a_job_failing_mid_write_leaves_no_half_file(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The disk fills while the second frame's npz is written: that npz does not appear, no temporary is left,
    the summary says the job failed after one frame, and the unfinished video is dropped."""
    frames = [layout.read_image(raw_frames / f"{s}.png") for s in stems()]
    video = write_video(tmp_path / "drive.mp4", frames)
    savez = np.savez_compressed
    calls = []

    def full_disk(file: Any, **arrays: Any) -> None:
        calls.append(1)
        if len(calls) == 2:
            file.write(b"PK\x03\x04 half an archive")
            raise OSError(28, "No space left on device")
        savez(file, **arrays)

    monkeypatch.setattr(np, "savez_compressed", full_disk)
    with pytest.raises(OSError, match="No space left"):
        run_predict(video, "batch_size=1")
    out = tmp_path / "out"
    assert sorted(p.name for p in out.glob("*.npz")) == ["drive_000000.npz"]
    assert not list(out.glob(".*")) and not (out / VIDEO_FILE).exists()
    summary = json.loads((out / SUMMARY_FILE).read_text())
    assert summary["status"] == "failed" and summary["written"] == 1


def _dead_pid() -> int:
    """A process id no process has now."""
    pid = 4_000_000
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid += 1


# ---------------------------------------------------------------------------------------------- bad input
def test_an_unreadable_image_is_skipped_with_a_warning(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    folder = tmp_path / "frames"
    shutil.copytree(raw_frames, folder)
    broken = folder / "0000000001.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n cut short")
    (folder / "notes.txt").write_text("not an image")
    with caplog.at_level(logging.WARNING):
        summary, _ = run_predict(folder)
    assert any(str(broken) in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    assert summary["written"] == FRAMES - 1 and summary["skipped"] == 1
    assert summary["skipped_files"] == [{"file": str(broken), "reason": "OpenCV cannot decode it"}]
    out = tmp_path / "out"
    assert sorted(p.stem for p in out.glob("*.npz")) == [s for s in stems() if s != broken.stem]


def test_an_input_with_no_readable_frame_fails_after_counting_it(
    run_predict: PredictFn, tmp_path: Path
) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "a.png").write_bytes(b"")
    with pytest.raises(
        EmptyInputError, match=rf"input={folder}: no frame could be read \(1 file\(s\) skipped"
    ):
        run_predict(folder)
    summary = json.loads((tmp_path / "out" / SUMMARY_FILE).read_text())
    assert summary["skipped"] == 1 and summary["frames"] == 0


@pytest.mark.parametrize("case", ["missing", "empty_folder", "no_images", "empty_video", "not_a_video"])
def test_an_empty_input_is_an_error_naming_it(run_predict: PredictFn, tmp_path: Path, case: str) -> None:
    path = tmp_path / "input"
    expected: tuple[type[Exception], str]
    if case == "missing":
        expected = (FileNotFoundError, "no such file or folder")
    elif case == "empty_folder":
        path.mkdir()
        expected = (EmptyInputError, "holds no image file \\(it is empty\\)")
    elif case == "no_images":
        path.mkdir()
        (path / "readme.txt").write_text("hello")
        expected = (EmptyInputError, "holds no image file \\(it holds 1 other file")
    elif case == "empty_video":
        path = tmp_path / "empty.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), FPS, (128, 64))
        writer.release()  # a container that opens, without a frame
        expected = (EmptyInputError, "the video has no frame OpenCV can read")
    else:
        path = tmp_path / "clip.mp4"
        path.write_bytes(b"no video in here")
        expected = (EmptyInputError, "OpenCV cannot open it as a video")
    with pytest.raises(expected[0], match=expected[1]) as err:
        run_predict(path)
    assert str(path) in str(err.value)
    assert not (tmp_path / "out").exists()  # refused before any output


@pytest.mark.parametrize(
    ("input_format", "size"),
    [("dual_fisheye", (100, 100)), ("dual_fisheye", (129, 64)), ("equirect", (96, 128))],
)
def test_a_frame_of_the_wrong_aspect_ratio_is_an_error_naming_it_and_the_layouts(
    run_predict: PredictFn, tmp_path: Path, input_format: str, size: tuple[int, int]
) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    w, h = size
    bad = folder / "square.png"
    layout.write_image(bad, np.full((h, w, 3), 128, np.uint8))
    with pytest.raises(FrameShapeError, match="square.png") as err:
        run_predict(folder, f"input_format={input_format}")
    text = str(err.value)
    assert str(bad) in text and f"{w} × {h} (W × H)" in text
    assert "1280 × 640" in text and "2048 × 1024" in text and f"input_format={input_format}" in text


def test_a_video_of_the_wrong_aspect_ratio_is_refused_before_any_output(
    run_predict: PredictFn, tmp_path: Path
) -> None:
    video = write_video(tmp_path / "square.mp4", [np.zeros((96, 96, 3), np.uint8)] * 2)
    with pytest.raises(FrameShapeError, match=r"square.mp4: the frame is 96 × 96"):
        run_predict(video)
    assert not list((tmp_path / "out").glob("*.npz"))


def test_two_images_with_one_stem_are_refused(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "frames"
    shutil.copytree(raw_frames, folder)
    frame = layout.read_image(folder / "0000000000.png")
    cv2.imwrite(str(folder / "0000000000.jpg"), frame[..., ::-1])
    with pytest.raises(InputError, match="0000000000.jpg and 0000000000.png have the same stem"):
        run_predict(folder)


def test_bad_options_are_refused_naming_each(run_predict: PredictFn, raw_frames: Path) -> None:
    with pytest.raises(ValueError, match="device=tpu") as err:
        run_predict(
            raw_frames, "device=tpu", "threshold=1.5", "batch_size=0", "stride=0", "input_format=cubemap"
        )
    text = str(err.value)
    for key in ("device=tpu", "threshold=1.5", "batch_size=0", "stride=0", "input_format=cubemap"):
        assert key in text


def test_the_command_line_names_missing_required_options() -> None:
    assert missing_options(["predict", "ckpt_path=a", "input=b"]) == ["out"]
    assert missing_options(["predict", "ckpt_path=a", "input=b", "out=c"]) == []
    assert missing_options(["predict", "--help"]) == []


# ---------------------------------------------------------------------------------------------- files are data
def test_a_crafted_checkpoint_is_refused_with_a_nonzero_exit_and_no_output(
    ckpt: Path, raw_frames: Path, tmp_path: Path
) -> None:
    checkpoint = torch.load(ckpt, map_location="cpu", weights_only=True)
    marker = tmp_path / "called"
    checkpoint[CONFIG_KEY]["model"]["loss"] = marker_node("builtins.open", marker)
    crafted = tmp_path / "crafted.ckpt"
    torch.save(checkpoint, crafted)
    out, cwd = tmp_path / "out", tmp_path / "cwd"
    cwd.mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "bev360.predict", f"ckpt_path={crafted}", f"input={raw_frames}", f"out={out}"],
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO / "src")},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert "error: UnregisteredTargetError" in proc.stderr
    assert "model.loss._target_ = 'builtins.open'" in proc.stderr and "Traceback" not in proc.stderr
    assert not marker.exists()
    assert not [p for p in out.rglob("*") if p.suffix in (".npz", ".png", ".mp4", ".json")]
    assert not any(cwd.iterdir())
    with pytest.raises(UnregisteredTargetError, match="not registered"):
        load_model(crafted)


@pytest.mark.parametrize("missing", ["ckpt_path", "input"])
def test_a_missing_checkpoint_or_input_is_one_line_and_creates_no_output_folder(
    ckpt: Path, raw_frames: Path, tmp_path: Path, missing: str
) -> None:
    paths = {"ckpt_path": ckpt, "input": raw_frames, missing: tmp_path / "nowhere" / missing}
    out, cwd = tmp_path / "out", tmp_path / "cwd"
    cwd.mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "bev360.predict", *(f"{k}={v}" for k, v in paths.items()), f"out={out}"],
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO / "src")},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: {missing}={paths[missing]}: no such file or folder"), proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists() and not any(cwd.iterdir())


# ---------------------------------------------------------------------------------------------- more bad input
def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``python -m bev360.predict ARGS`` from ``cwd``, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "bev360.predict", *args],
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO / "src")},
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_a_small_png_declaring_a_huge_frame_is_refused_before_it_is_decoded(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "frames"
    shutil.copytree(raw_frames, folder)
    huge = declared_png(folder / "huge.png", 20000, 10000)
    assert huge.stat().st_size < 1024
    decoded: list[int] = []
    decode = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or decode(buf, flags))
    with pytest.raises(FrameTooLargeError, match=r"huge\.png: .*20000 × 10000 .*max_pixels=67108864"):
        run_predict(folder)
    assert not decoded
    assert not list((tmp_path / "out").glob("*.npz"))


def test_max_pixels_sets_the_limit_and_is_checked(run_predict: PredictFn, raw_frames: Path) -> None:
    with pytest.raises(FrameTooLargeError, match=rf"{layout.stem(0)}\.png: .*128 × 64 .*max_pixels=8000"):
        run_predict(raw_frames, "max_pixels=8000")
    with pytest.raises(ValueError, match=r"max_pixels=0: expected an integer >= 1"):
        run_predict(raw_frames, "max_pixels=0")


def test_out_naming_a_file_is_refused_in_one_line_naming_out(
    run_predict: PredictFn, raw_frames: Path, tmp_path: Path
) -> None:
    target = tmp_path / "results.txt"
    target.write_text("kept\n")
    with pytest.raises(
        OutputError, match=r"^out=.*results\.txt: it is a file.*pass a new or existing folder$"
    ):
        run_predict(raw_frames, out=target)
    with pytest.raises(OutputError, match=r"results\.txt is a file, so no folder can be made under it"):
        run_predict(raw_frames, out=target / "sub")
    assert target.read_text() == "kept\n"


@pytest.mark.parametrize("case", ["no options", "out is a file"])
def test_the_command_line_refuses_in_one_line_with_exit_status_2(
    ckpt: Path, raw_frames: Path, tmp_path: Path, case: str
) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    target = tmp_path / "results.txt"
    target.write_text("kept\n")
    args = [] if case == "no options" else [f"ckpt_path={ckpt}", f"input={raw_frames}", f"out={target}"]
    proc = _cli(args, cwd)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    if case == "no options":
        assert lines[0] == (
            "error: bev360.predict needs ckpt_path=..., input=..., out=...; missing: ckpt_path, input, out "
            "(see python -m bev360.predict --help)"
        )
    else:
        assert lines[0].startswith(f"error: out={target}: it is a file"), lines
        assert target.read_text() == "kept\n"
    assert not any(cwd.iterdir())


def test_a_path_with_non_ascii_characters_and_a_comma_quoted_for_hydra_is_predicted(
    ckpt: Path, raw_frames: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "frames ü"
    folder.mkdir()
    frame = folder / "frame ü,1.png"
    shutil.copy(raw_frames / f"{layout.stem(0)}.png", frame)
    out = tmp_path / "out ü,1"
    quoted = [f"ckpt_path={ckpt}", f'input="{frame}"', f"out='{out}'"]
    assert command_line_problems(["predict", *quoted]) == []
    missing = command_line_problems(
        ["predict", f"ckpt_path={ckpt}", f'input="{folder}/missing ü,2.png"', "out=o"]
    )
    assert missing == [
        f"input={folder}/missing ü,2.png: no such file or folder (expected an image, folder or video)"
    ]
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    proc = _cli([*quoted, "progress=false", "png=false"], cwd)
    assert proc.returncode == 0, proc.stderr
    with np.load(out / "frame ü,1.npz") as data:
        assert str(data["source"]) == str(frame)
    assert json.loads((out / SUMMARY_FILE).read_text())["written"] == 1
