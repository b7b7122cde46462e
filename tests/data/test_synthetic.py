"""The synthetic generator: the frames show what the labels say, and the layout is real, deterministic and resumable."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from bev360.data import layout as L
from bev360.data import synthetic as S
from bev360.data.dataset import Dur360BEVDataset
from bev360.data.errors import DatasetLayoutError
from bev360.data.images import raw_to_upright
from bev360.data.verify import verify
from bev360.geometry.camera import DualFisheyeCamera
from bev360.viz import box_corners

SMALL = (160, 320)  # frames for the layout-only tests; the layout and readers accept any (H, 2H)
_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


def box_silhouette(
    camera: DualFisheyeCamera, box: np.ndarray, shape: tuple[int, int], n: int = 16
) -> np.ndarray:
    """Pixels covered by the projection of a 3D box: every face split into n × n cells, each filled."""
    import torch

    corners = box_corners(np.asarray(box)[None])[0]
    mask = np.zeros(shape, np.uint8)
    s = np.linspace(0.0, 1.0, n + 1)
    for a, b, _, d in _FACES:
        pa, pb, pd = corners[a], corners[b], corners[d]
        pts = pa + s[:, None, None] * (pb - pa) + s[None, :, None] * (pd - pa)  # (n+1, n+1, 3)
        uv = camera.project(torch.from_numpy(pts))
        pix = camera.to_pixels(uv).numpy()
        front = uv[..., 0].numpy() > 0
        for i in range(n):
            for j in range(n):
                quad = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
                if len({bool(front[q]) for q in quad}) > 1:
                    continue  # a cell across the two lenses has no single image
                poly = np.round(np.array([pix[q] for q in quad])).astype(np.int32)
                cv2.fillConvexPoly(mask, poly, 1)
    return mask.astype(bool)


def md5s(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.md5(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ------------------------------------------------------------------------------------------ scene content
def test_rendered_vehicles_are_where_their_labels_are():
    camera = DualFisheyeCamera()
    checked = 0
    for index in range(3):
        scene = S.frame_scene(0, index)
        rgb, inst = S.render_frame(scene, camera)
        assert rgb.shape == (640, 1280, 3) and rgb.dtype == np.uint8 and inst.shape == (640, 1280)
        silhouettes = {
            oid: box_silhouette(camera, np.array(o.box), inst.shape)
            for oid, o in enumerate(scene.objects, start=1)
        }
        for oid, obj in enumerate(scene.objects, start=1):
            if not obj.is_vehicle:
                continue
            own = inst == oid
            if own.sum() < 80:
                continue
            sil = silhouettes[oid]
            grown = cv2.dilate(sil.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            # Every pixel the renderer gives this vehicle lies inside the projection of its label box ...
            assert (own & grown).sum() >= 0.99 * own.sum(), (index, obj.cls, obj.box)
            # ... and where no other object's box can cover it, the box's projection shows this vehicle.
            others = np.zeros_like(sil)
            for other_id, other in silhouettes.items():
                if other_id != oid:
                    others |= other
            free = cv2.erode(sil.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~others
            if free.sum() >= 80:
                assert (inst[free] == oid).mean() > 0.6, (index, obj.cls, obj.box)
            checked += 1
    assert checked >= 5  # the scenes really contain visible vehicles


def _scene_with(objects):
    base = S.frame_scene(0, 0)
    return dataclasses.replace(base, objects=tuple(objects))


def test_occlusion_nearest_hit_wins():
    gz = S.frame_scene(0, 0).ground_z
    near = S.make_vehicle("Car", 10.0, 0.0, 0.0, (4.5, 1.9, 1.6), gz, (0.8, 0.1, 0.1))
    far = S.make_vehicle("Bus", 22.0, 0.0, 0.0, (11.0, 2.5, 3.0), gz, (0.1, 0.1, 0.8))
    _, alone = S.render_frame(_scene_with([far]), None, (320, 640))
    _, both = S.render_frame(_scene_with([far, near]), None, (320, 640))
    far_alone, far_behind = (alone == 1).sum(), (both == 1).sum()
    assert far_alone > 200
    assert (both == 2).sum() > 100
    assert far_behind < 0.7 * far_alone  # the car hides part of the bus
    assert not ((both == 1) & ~(alone == 1)).any()  # occlusion only removes pixels


def test_vehicles_look_like_vehicles():
    gz = S.frame_scene(0, 0).ground_z
    car = S.make_vehicle("Car", 8.0, -4.0, 0.3, (4.6, 1.8, 1.5), gz, (0.86, 0.86, 0.85))
    rgb, inst = S.render_frame(_scene_with([car]), None, (320, 640))
    pix = rgb[inst == 1].astype(float).mean(axis=1)
    # A white body, a dark window band and dark wheels: both very bright and very dark pixels.
    assert (pix > 150).mean() > 0.2 and (pix < 60).mean() > 0.1
    assert (rgb[~(inst > 0)] >= 0).all()
    with pytest.raises(ValueError, match="unknown vehicle class"):
        S.make_vehicle("Tractor", 0, 0, 0, (3, 2, 2), gz, (1, 1, 1))


def test_outside_the_lens_circles_is_black():
    rgb, inst = S.render_frame(S.frame_scene(0, 1), None, (320, 640))
    yy, xx = np.mgrid[0:320, 0:640]
    r = np.hypot((xx % 320) - 159.5, yy - 159.5)
    assert (rgb[r > 161] == 0).all() and (inst[r > 161] == 0).all()
    assert rgb[r < 150].mean() > 20


def test_scene_sampler_statistics():
    counts, far, classes = [], 0, set()
    for index in range(40):
        scene = S.frame_scene(3, index)
        boxes = scene.vehicle_boxes()
        counts.append(len(boxes))
        far += int((np.hypot(boxes[:, 0], boxes[:, 1]) > 50).sum())
        classes |= {o.cls for o in scene.objects}
        assert 1.9 <= scene.camera_height <= 2.3
        assert np.allclose(boxes[:, 2], scene.ground_z + boxes[:, 5] / 2, atol=1e-3)  # z = box centre
        assert (np.hypot(boxes[:, 0], boxes[:, 1]) <= S.MAX_VEHICLE_RANGE_M + 1e-6).all()
    assert max(counts) <= 15 and np.mean(counts) > 3
    assert far > 0  # labels reach past the 50 m grid like real ones
    assert {"Car", "Bus", "Truck", "Pedestrian", "Building"} <= classes


def test_vehicle_footprints_do_not_overlap():
    for index in range(20):
        boxes = S.frame_scene(5, index).vehicle_boxes()
        rects = [S._rect(b[0], b[1], b[3], b[4], b[6]) for b in boxes]
        for i in range(len(rects)):
            for j in range(i):
                assert not S._rects_overlap(rects[i], rects[j]), (index, boxes[i], boxes[j])


def test_lidar_sweep_hits_the_scene():
    scene = S.frame_scene(0, 2)
    pts = S.render_lidar(scene)
    assert pts.shape == (128 * 2048, 9) and pts.dtype == np.float32
    hit = pts[:, 8] > 0
    assert 0.3 < hit.mean() < 0.95
    rng = np.linalg.norm(pts[hit, :3], axis=1)
    np.testing.assert_allclose(pts[hit, 8], rng * 1000.0, rtol=1e-4)
    assert pts[hit, 2].min() == pytest.approx(scene.ground_z, abs=1e-3)  # nothing below the ground
    assert (pts[~hit, :3] == 0).all() and (pts[~hit, 3] == 0).all()
    rings = pts[:, 6].reshape(128, 2048)
    assert (rings == np.arange(128)[:, None]).all()  # row-major: ring by ring
    # Staggered order: destaggering by pixel_shift_by_row (§2.4) aligns the beams' azimuths.
    shifts = np.asarray(L.default_os1_metadata()["data_format"]["pixel_shift_by_row"])
    rays = S.lidar_rays(L.default_os1_metadata()).reshape(128, 2048, 3)
    v = np.arange(2048)
    destaggered = np.stack([rays[u, (v - shifts[u]) % 2048] for u in range(128)])
    az = np.arctan2(destaggered[..., 1], destaggered[..., 0])
    assert np.allclose(az, az[:1], atol=1e-5)


# ------------------------------------------------------------------------------------------ layout round trip
@pytest.fixture(scope="module")
def full_res_set(tmp_path_factory) -> Path:
    return S.generate(tmp_path_factory.mktemp("synth") / "set", 6, seed=0, progress=False)


def test_synth_verify_dataset_round_trip(full_res_set: Path):
    report = verify(full_res_set)
    assert report.ok, report.format()
    assert not L.Layout(full_res_set).modality_dir("ouster_points").exists()  # camera-only: no LiDAR folder
    split = L.read_split(L.Layout(full_res_set).split_path())
    assert split["test_indices"].tolist() == [4]  # one contiguous block at 70 % of the frames
    train, val = Dur360BEVDataset(full_res_set, "train"), Dur360BEVDataset(full_res_set, "val")
    assert (len(train), len(val)) == (5, 1)
    seen_vehicles = 0
    for i in range(len(train)):
        item = train[i]
        assert item["image"].shape == (3, 640, 1280) and item["bev_seg"].shape == (1, 200, 200)
        assert item["center"].shape == (1, 200, 200) and item["offset"].shape == (2, 200, 200)
        scene = S.frame_scene(0, item["index"])
        np.testing.assert_allclose(item["boxes"].numpy(), scene.vehicle_boxes(), atol=1e-6)
        inside = (np.abs(scene.vehicle_boxes()[:, :2]) < 49.0).all(axis=1)
        if inside.any():
            seen_vehicles += 1
            assert item["bev_seg"].sum() > 0 and item["center"].max() > 0.5
    assert seen_vehicles >= 3


def test_stored_png_is_the_raw_arrangement_of_the_rendered_frame(full_res_set: Path):
    layout = L.Layout(full_res_set)
    upright, _ = S.render_frame(S.frame_scene(0, 3))
    raw = L.read_image(layout.image_path(L.stem(3)))
    assert not np.array_equal(raw, upright)  # stored as the camera does, not upright
    np.testing.assert_array_equal(raw_to_upright(raw), upright)
    item = Dur360BEVDataset(full_res_set, "all")[3]
    np.testing.assert_array_equal(
        np.round(item["image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8), upright
    )
    assert L.read_labels(layout.label_path(L.stem(3))) == S.frame_scene(0, 3).labels()
    assert L.read_oxts(layout.oxts_path(L.stem(3))).shape == (6,)


def test_same_seed_same_bytes_any_workers_different_seed_differs(tmp_path: Path):
    a = S.generate(tmp_path / "a", 4, seed=7, image_size=SMALL, progress=False)
    b = S.generate(tmp_path / "b", 4, seed=7, image_size=SMALL, workers=2, progress=False)
    c = S.generate(tmp_path / "c", 4, seed=8, image_size=SMALL, progress=False)
    ma, mb, mc = md5s(a), md5s(b), md5s(c)
    assert ma == mb
    images = [k for k in ma if k.startswith("image/data/")]
    assert len(images) == 4 and all(ma[k] != mc[k] for k in images)


def test_resume_rewrites_only_missing_frames(tmp_path: Path):
    root = S.generate(tmp_path / "r", 5, seed=1, image_size=SMALL, progress=False)
    layout = L.Layout(root)
    frames = [p for m in ("image", "labels", "oxts") for p in sorted(layout.data_dir(m).iterdir())]
    before = {
        p: (p.stat().st_mtime_ns, p.stat().st_ino, hashlib.md5(p.read_bytes()).hexdigest()) for p in frames
    }
    victim = layout.image_path(L.stem(2))
    victim.unlink()
    (layout.data_dir("labels") / ".tmp-123-0000000004.txt").write_text("half a file")  # an interrupted write
    assert not S.is_complete(root, 5)
    S.generate(root, 5, seed=1, image_size=SMALL, progress=False)
    assert S.is_complete(root, 5)
    assert not list(layout.data_dir("labels").glob(".tmp-*"))
    for p, (mtime, ino, digest) in before.items():
        assert hashlib.md5(p.read_bytes()).hexdigest() == digest
        if p != victim:
            assert (p.stat().st_mtime_ns, p.stat().st_ino) == (mtime, ino), p
    assert verify(root).ok


def test_existing_set_of_another_seed_or_size_is_refused(tmp_path: Path):
    root = S.generate(tmp_path / "s", 3, seed=0, image_size=SMALL, progress=False)
    L.Layout(root).image_path(L.stem(1)).unlink()
    with pytest.raises(DatasetLayoutError, match="seed=5"):
        S.generate(root, 3, seed=5, image_size=SMALL, progress=False)
    with pytest.raises(DatasetLayoutError, match="--frames 3"):
        S.generate(root, 2, seed=0, image_size=SMALL, progress=False)
    with pytest.raises(ValueError, match="image_size"):
        S.generate(tmp_path / "bad", 3, image_size=(100, 100))
    with pytest.raises(ValueError, match="frames must be >= 2"):
        S.generate(tmp_path / "bad", 1)


def test_ensure_default_generates_only_when_needed(tmp_path: Path):
    root = tmp_path / "d"
    S.ensure_default(root, frames=3, seed=0, image_size=SMALL, progress=False)
    md5_file = L.Layout(root).md5_path()
    stamp = md5_file.stat().st_mtime_ns
    S.ensure_default(root, frames=3, seed=0, image_size=SMALL, progress=False)
    assert md5_file.stat().st_mtime_ns == stamp  # complete: nothing rewritten
    L.Layout(root).oxts_path(L.stem(0)).write_text("1 2 3 4 5 6\n")  # corrupt one file
    S.ensure_default(root, frames=3, seed=0, image_size=SMALL, progress=False)
    assert S.is_complete(root, 3)


def test_lidar_layout(tmp_path: Path):
    root = S.generate(tmp_path / "l", 2, seed=0, lidar=True, image_size=SMALL, progress=False)
    layout = L.Layout(root)
    assert L.check_layout(root, require_lidar=True) == [L.stem(0), L.stem(1)]
    assert len(L.read_timestamps(layout.timestamps_path("ouster_points"))) == 2
    assert L.read_lidar(layout.lidar_path(L.stem(1))).shape == (262144, 9)
    assert layout.dataformat_path("ouster_points").is_file() and verify(root).ok
    with pytest.raises(DatasetLayoutError, match="--lidar"):
        S.generate(root, 2, seed=0, lidar=False, image_size=SMALL, progress=False)
