"""The synthetic generator: the frames show what the labels say, and the layout is real, deterministic and resumable."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from bev360.data import layout
from bev360.data import synthetic as S
from bev360.data.dataset import Dur360BEVDataset
from bev360.data.errors import DatasetLayoutError
from bev360.data.images import raw_to_upright
from bev360.data.synthetic import sampling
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


def sha256s(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root``, keyed by its path relative to ``root``."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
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
        rects = [sampling._rect(b[0], b[1], b[3], b[4], b[6]) for b in boxes]
        for i in range(len(rects)):
            for j in range(i):
                assert not sampling._rects_overlap(rects[i], rects[j]), (index, boxes[i], boxes[j])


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
    # Staggered order: destaggering by pixel_shift_by_row (docs/reference.md#lidar-images) aligns the beams'
    # azimuths.
    shifts = np.asarray(layout.default_os1_metadata()["data_format"]["pixel_shift_by_row"])
    rays = S.lidar_rays(layout.default_os1_metadata()).reshape(128, 2048, 3)
    v = np.arange(2048)
    destaggered = np.stack([rays[u, (v - shifts[u]) % 2048] for u in range(128)])
    az = np.arctan2(destaggered[..., 1], destaggered[..., 0])
    assert np.allclose(az, az[:1], atol=1e-5)


# ------------------------------------------------------------------------------------------ layout round trip
@pytest.fixture(scope="module")
def full_res_set(tmp_path_factory) -> Path:
    return S.generate(tmp_path_factory.mktemp("synth") / "set", 6, seed=0, progress=False)


# ------------------------------------------------------------------------------------------ pinned output
# What two sets are made of, taken from the generator before it became a package, so that a refactor cannot change
# the data the seed promises. Files from integer and text work (labels, oxts, timestamps, the split pickle, the
# sensor metadata) are pinned byte for byte: they come from NumPy's seeded generator and Python's float formatting,
# which agree on every machine. The rendered frames and LiDAR sweeps come from floating-point ray casting and
# shading, whose last bits depend on the CPU's vector instructions (AVX-512 on one machine, AVX2 on another): their
# decoded values are pinned instead (tests/data/pinned_synthetic.json, :func:`content_summary`), to a tolerance far
# below any change a refactor of the renderer makes, and md5sums.txt is checked against the files it lists. A
# deliberate change of the renderer updates the pins in the same commit: `python tests/data/test_synthetic.py
# --repin` rewrites the JSON.
#: seed 11, 4 frames at 64 × 128 with LiDAR.
SMALL_LIDAR_SHA256 = {
    "image/timestamps.txt": "22aecbfd4bd445aa2c56130e3b001163b1baa53f1139408798420a45687816e3",
    "labels/data/0000000000.txt": "6586876529b897939789e401743adc574e2d661ed3cb6d70bb21292ef4b5604a",
    "labels/data/0000000001.txt": "dd0f814be4cb4973ec0f95a432140ce0c6c960d07fa2be328361fe4688f93ca7",
    "labels/data/0000000002.txt": "d179cb42b2e9190a14bd7bc420dd6235cf332eda0072fef34a400d0a740874f4",
    "labels/data/0000000003.txt": "27c59264733b6730b8006c99eb088c1c7e07f42b5786a3baa4570957e220267a",
    "labels/dataformat.txt": "3cdc625412ed174340dd90f7aa4142d7eace2ab93c2cff583231e50e5255e87e",
    "labels/timestamps.txt": "88827e2d146a8c08322b2d0b83cf3b31688d5f2776b104528218b7983ff0407c",
    "metadata/dataset_indices.pkl": "3bbaccdfc6b637b176d959a29a70cbbdbc264186a8e2561c3579e63bd8da3a92",
    "metadata/os1.json": "2542532dec43137752a7cbbc6078f6facf6927ca5321210b0ea619ada9aaa31a",
    "ouster_points/dataformat.txt": "fd22a28bd0ef4da2889c69e7a09b7e1d8d9d71a6f84ff2772bcbe716682793d7",
    "ouster_points/timestamps.txt": "88827e2d146a8c08322b2d0b83cf3b31688d5f2776b104528218b7983ff0407c",
    "oxts/data/0000000000.txt": "61b035c372a0fb8d5c8fb05df4184a4b9c0f8e4713d78aa6af9ba543c2426c9a",
    "oxts/data/0000000001.txt": "b7803baddb1b49a442a609fa79edd7d473e126bba428e95f50d7d24a898a3bd3",
    "oxts/data/0000000002.txt": "7f13e66877aba292fdbb192ae6f401e6a955a44730cb7cec2dc3eea41485248f",
    "oxts/data/0000000003.txt": "ba72aca8959b2b49ba504bcfe38bf5c4190c328f63290370442b03b8b42dd702",
    "oxts/dataformat.txt": "a07ca0712bd55aa2cb4f9c223d62a37891eb376deee8073e5ce65b54a07cb03c",
    "oxts/timestamps.txt": "1c78e5820b243d94e6bf38dfdc5274627cb4c9709a42747859e8de41a587c4c4",
}
#: seed 0, 6 frames at the reference 640 × 1280, camera only (the ``full_res_set`` fixture).
FULL_SIZE_SHA256 = {
    "image/timestamps.txt": "00389c16031d810eec288097828331419fc26ac8785831264135db9ab2758dcd",
    "labels/data/0000000000.txt": "258d7a7bf19bebb9f9b91986886c440007631a1b4de42d828aaa0096f598f63d",
    "labels/data/0000000001.txt": "6cf219a0bffc7a9ae25e23499eb519f68163d6d707778d11a494277219bf63d4",
    "labels/data/0000000002.txt": "8a5323d3cc4aa31e6127ff314e2bf164a3846a6d94677245c9a10579ebf0f56c",
    "labels/data/0000000003.txt": "b8cd1377187da1b45983a0746686dac6f2faf15f2156323270a74ac0ec0d4c37",
    "labels/data/0000000004.txt": "bb5252cc2bb5f7a8a9088782968343d99c6fbff9b70c03b21c2c4dde87b3c649",
    "labels/data/0000000005.txt": "787b9a5d018d16619b18adaade3339422990d8cca2abd43e84a0b32768f2f0b1",
    "labels/dataformat.txt": "3cdc625412ed174340dd90f7aa4142d7eace2ab93c2cff583231e50e5255e87e",
    "labels/timestamps.txt": "49f90428c8e5e12ac0c045abf6de7095eb58420440036e954345e490659c9e88",
    "metadata/dataset_indices.pkl": "7c6d53ea0f7076636a1e21c5ce7f9ee2149abe1ac0b7ab502324f774a80d286d",
    "metadata/os1.json": "2542532dec43137752a7cbbc6078f6facf6927ca5321210b0ea619ada9aaa31a",
    "oxts/data/0000000000.txt": "852d0d50cbab6c41dca2bb18841d04eb376a45dde4224295256afbd0900ed381",
    "oxts/data/0000000001.txt": "ecf7e93eadd11a0b818642854b4e78eda3807aa3d10c7d7b846212316e45194d",
    "oxts/data/0000000002.txt": "ac25fdfbfcf48d1c8bc0a783852003dd5c9f392c98c434fb1bb1a59400757000",
    "oxts/data/0000000003.txt": "dfc1c2ace753cab7f260b39473222ace967f29ac6333e0e9d0cd66c7a88ce95a",
    "oxts/data/0000000004.txt": "f2269cdf44676e4357cbc688c9d3ec6e09bae5f666a830e52cffd87245d14698",
    "oxts/data/0000000005.txt": "a7c4dc97518a2c1593aaf728fadca59fabe269d99afbcbc2ee58af7545e0cf4f",
    "oxts/dataformat.txt": "a07ca0712bd55aa2cb4f9c223d62a37891eb376deee8073e5ce65b54a07cb03c",
    "oxts/timestamps.txt": "1516f6f8d87eb7be125f9eadc53e5902b0c082b338bbbbbf73d04d8806a9d306",
}


PINNED_JSON = Path(__file__).with_name("pinned_synthetic.json")
#: Prefixes of the files whose decoded values, not bytes, are pinned.
FLOAT_DERIVED = ("image/data/", "ouster_points/data/")
#: Largest change of an image block mean (8-bit levels) and of a LiDAR column statistic (relative) the pins allow.
BLOCK_MEAN_TOL = 0.5
LIDAR_RTOL = 1e-3


def content_summary(root: Path) -> dict[str, list[float]]:
    """Decoded values of the float-derived files: per image the means of an 8 × 16 grid of blocks per channel; per
    LiDAR sweep the point count followed by each column's mean and standard deviation."""
    out: dict[str, list[float]] = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if not path.is_file() or not rel.startswith(FLOAT_DERIVED):
            continue
        if path.suffix == ".png":
            img = layout.read_image(path).astype(np.float64)
            h, w = img.shape[:2]
            blocks = img.reshape(8, h // 8, 16, w // 16, 3).mean(axis=(1, 3))
            out[rel] = [round(float(v), 3) for v in blocks.ravel()]
        else:
            pts = layout.read_lidar(path).astype(np.float64)
            out[rel] = [float(len(pts)), *(round(float(v), 5) for v in (*pts.mean(0), *pts.std(0)))]
    return out


def _changed(got: dict[str, str], pinned: dict[str, str]) -> list[str]:
    return sorted(k for k in got.keys() | pinned.keys() if got.get(k) != pinned.get(k))


def _assert_pinned(root: Path, exact: dict[str, str], name: str) -> None:
    got = sha256s(root)
    bytes_pinned = {k: v for k, v in got.items() if not k.startswith(FLOAT_DERIVED) and k != "md5sums.txt"}
    assert bytes_pinned == exact, f"files whose bytes changed: {_changed(bytes_pinned, exact)}"
    # md5sums.txt lists every other file with its md5, relative paths
    listed = dict(line.split()[::-1] for line in (root / "md5sums.txt").read_text().splitlines())
    assert listed == {k: v for k, v in md5s(root).items() if k != "md5sums.txt"}
    pinned = json.loads(PINNED_JSON.read_text())[name]
    summary = content_summary(root)
    assert summary.keys() == pinned.keys()
    for rel, values in summary.items():
        want = np.asarray(pinned[rel])
        have = np.asarray(values)
        assert have.shape == want.shape, rel
        if rel.endswith(".png"):
            worst = float(np.abs(have - want).max())
            assert worst <= BLOCK_MEAN_TOL, f"{rel}: a block mean moved by {worst:.3f} levels"
        else:
            np.testing.assert_allclose(have, want, rtol=LIDAR_RTOL, atol=1e-3, err_msg=rel)


def _small_lidar_set(root: Path, workers: int = 1) -> Path:
    return S.generate(root, 4, seed=11, lidar=True, image_size=(64, 128), workers=workers, progress=False)


@pytest.mark.parametrize("workers", [1, 2])
def test_same_seed_gives_the_pinned_set(tmp_path: Path, workers: int):
    _assert_pinned(_small_lidar_set(tmp_path / "set", workers), SMALL_LIDAR_SHA256, "small_lidar")


def test_reference_size_set_gives_the_pinned_set(full_res_set: Path):
    _assert_pinned(full_res_set, FULL_SIZE_SHA256, "full_size")


def test_the_pins_catch_a_changed_renderer(tmp_path: Path, monkeypatch):
    """A renderer that shades one per cent brighter fails the value pins (the tolerance is not too loose)."""
    shade = S.render.shade
    monkeypatch.setattr(S.render, "shade", lambda *a, **k: shade(*a, **k) * np.float32(1.01))
    root = _small_lidar_set(tmp_path / "set")
    with pytest.raises(AssertionError, match="a block mean moved"):
        _assert_pinned(root, SMALL_LIDAR_SHA256, "small_lidar")


def test_synth_verify_dataset_round_trip(full_res_set: Path):
    report = verify(full_res_set)
    assert report.ok, report.format()
    # camera-only: no LiDAR folder
    assert not layout.Layout(full_res_set).modality_dir("ouster_points").exists()
    split = layout.read_split(layout.Layout(full_res_set).split_path())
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
    tree = layout.Layout(full_res_set)
    upright, _ = S.render_frame(S.frame_scene(0, 3))
    raw = layout.read_image(tree.image_path(layout.stem(3)))
    assert not np.array_equal(raw, upright)  # stored as the camera does, not upright
    np.testing.assert_array_equal(raw_to_upright(raw), upright)
    item = Dur360BEVDataset(full_res_set, "all")[3]
    np.testing.assert_array_equal(
        np.round(item["image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8), upright
    )
    assert layout.read_labels(tree.label_path(layout.stem(3))) == S.frame_scene(0, 3).labels()
    assert layout.read_oxts(tree.oxts_path(layout.stem(3))).shape == (6,)


def test_same_seed_same_bytes_any_workers_different_seed_differs(tmp_path: Path):
    a = S.generate(tmp_path / "a", 4, seed=7, image_size=SMALL, progress=False)
    b = S.generate(tmp_path / "b", 4, seed=7, image_size=SMALL, workers=2, progress=False)
    c = S.generate(tmp_path / "c", 4, seed=8, image_size=SMALL, progress=False)
    ma, mb, mc = md5s(a), md5s(b), md5s(c)
    assert ma == mb
    images = [k for k in ma if k.startswith("image/data/")]
    assert len(images) == 4 and all(ma[k] != mc[k] for k in images)


def test_progress_counts_the_frames_workers_finish_and_is_silent_when_off(tmp_path: Path, capfd):
    S.generate(tmp_path / "p", 3, seed=2, image_size=SMALL, workers=2, progress=True)
    err = capfd.readouterr().err
    assert "synth" in err and "3/3 frames" in err  # the parent's bar reached every frame the workers wrote
    S.generate(tmp_path / "p", 3, seed=2, image_size=SMALL, progress=True)  # complete: no frame to render
    S.generate(tmp_path / "q", 2, seed=2, image_size=SMALL, progress=False)
    assert capfd.readouterr().err == ""


def test_resume_rewrites_only_missing_frames(tmp_path: Path):
    root = S.generate(tmp_path / "r", 5, seed=1, image_size=SMALL, progress=False)
    tree = layout.Layout(root)
    frames = [p for m in ("image", "labels", "oxts") for p in sorted(tree.data_dir(m).iterdir())]
    before = {
        p: (p.stat().st_mtime_ns, p.stat().st_ino, hashlib.md5(p.read_bytes()).hexdigest()) for p in frames
    }
    victim = tree.image_path(layout.stem(2))
    victim.unlink()
    (tree.data_dir("labels") / ".tmp-123-0000000004.txt").write_text("half a file")  # an interrupted write
    assert not S.is_complete(root, 5)
    S.generate(root, 5, seed=1, image_size=SMALL, progress=False)
    assert S.is_complete(root, 5)
    assert not list(tree.data_dir("labels").glob(".tmp-*"))
    for p, (mtime, ino, digest) in before.items():
        assert hashlib.md5(p.read_bytes()).hexdigest() == digest
        if p != victim:
            assert (p.stat().st_mtime_ns, p.stat().st_ino) == (mtime, ino), p
    assert verify(root).ok


def test_existing_set_of_another_seed_or_size_is_refused(tmp_path: Path):
    root = S.generate(tmp_path / "s", 3, seed=0, image_size=SMALL, progress=False)
    layout.Layout(root).image_path(layout.stem(1)).unlink()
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
    md5_file = layout.Layout(root).md5_path()
    stamp = md5_file.stat().st_mtime_ns
    S.ensure_default(root, frames=3, seed=0, image_size=SMALL, progress=False)
    assert md5_file.stat().st_mtime_ns == stamp  # complete: nothing rewritten
    layout.Layout(root).oxts_path(layout.stem(0)).write_text("1 2 3 4 5 6\n")  # corrupt one file
    S.ensure_default(root, frames=3, seed=0, image_size=SMALL, progress=False)
    assert S.is_complete(root, 3)


def test_lidar_layout(tmp_path: Path):
    root = S.generate(tmp_path / "l", 2, seed=0, lidar=True, image_size=SMALL, progress=False)
    tree = layout.Layout(root)
    assert layout.check_layout(root, require_lidar=True) == [layout.stem(0), layout.stem(1)]
    assert len(layout.read_timestamps(tree.timestamps_path("ouster_points"))) == 2
    assert layout.read_lidar(tree.lidar_path(layout.stem(1))).shape == (262144, 9)
    assert tree.dataformat_path("ouster_points").is_file() and verify(root).ok
    with pytest.raises(DatasetLayoutError, match="--lidar"):
        S.generate(root, 2, seed=0, lidar=False, image_size=SMALL, progress=False)


if __name__ == "__main__":  # python tests/data/test_synthetic.py --repin: rewrite the value pins
    import sys
    import tempfile

    if sys.argv[1:] != ["--repin"]:
        sys.exit("usage: python tests/data/test_synthetic.py --repin")
    with tempfile.TemporaryDirectory() as tmp:
        pins = {
            "small_lidar": content_summary(_small_lidar_set(Path(tmp) / "small")),
            "full_size": content_summary(S.generate(Path(tmp) / "full", 6, seed=0, progress=False)),
        }
    # one file per line, so that a re-pin's diff shows which files moved
    sets = [
        f' "{name}": {{\n'
        + ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in files.items())
        + "\n }"
        for name, files in pins.items()
    ]
    PINNED_JSON.write_text("{\n" + ",\n".join(sets) + "\n}\n")
    print(f"wrote {PINNED_JSON}")
