import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from bev360.data import layout
from bev360.data.errors import DatasetFormatError, DatasetLayoutError
from helpers.data import frame_image, write_dataset


# ---------------------------------------------------------------------------------------------- naming / paths
def test_stem_and_version_names():
    assert layout.stem(0) == "0000000000"
    assert layout.stem(16406) == "0000016406"
    assert len(layout.stem(10**9 + 5)) == layout.STEM_DIGITS
    with pytest.raises(ValueError, match="frame number -1 does not fit a 10-digit stem"):
        layout.stem(-1)
    assert [layout.version_prefix(v) for v in layout.VERSIONS] == ["0000", "1000", None]
    assert [layout.split_filename(v) for v in layout.VERSIONS] == [
        "dataset_indices.pkl",
        "dataset_ext_indices.pkl",
        "dataset_comp_indices.pkl",
    ]
    with pytest.raises(ValueError, match="version"):
        layout.split_filename("full")


def test_layout_paths(tmp_path):
    lay = layout.Layout(str(tmp_path))
    assert lay.image_path("0000000007") == tmp_path / "image" / "data" / "0000000007.png"
    assert lay.label_path("0000000007") == tmp_path / "labels" / "data" / "0000000007.txt"
    assert lay.lidar_path("0000000007") == tmp_path / "ouster_points" / "data" / "0000000007.bin"
    assert lay.oxts_path("0000000007") == tmp_path / "oxts" / "data" / "0000000007.txt"
    assert lay.timestamps_path("oxts") == tmp_path / "oxts" / "timestamps.txt"
    assert lay.dataformat_path("labels") == tmp_path / "labels" / "dataformat.txt"
    assert lay.split_path("extended") == tmp_path / "metadata" / "dataset_ext_indices.pkl"
    assert lay.os1_path() == tmp_path / "metadata" / "os1.json"
    assert lay.md5_path() == tmp_path / "md5sums.txt"
    with pytest.raises(ValueError, match="the image folder has no dataformat.txt"):
        lay.dataformat_path("image")
    with pytest.raises(ValueError, match="modality"):
        lay.data_dir("radar")


def test_list_stems_reference_rule(tmp_path):
    lay = layout.Layout(tmp_path)
    folder = lay.data_dir("image")
    folder.mkdir(parents=True)
    for name in [
        "0000000002.png",
        "0000000000.png",
        "1000000000.png",
        "000000001.png",
        "0000000003.jpg",
        "x.png",
    ]:
        (folder / name).touch()
    assert lay.list_stems("initial") == ["0000000000", "0000000002"]
    assert lay.list_stems("extended") == ["1000000000"]
    assert lay.list_stems("complete") == ["0000000000", "0000000002", "1000000000"]


# ---------------------------------------------------------------------------------------------- images
def test_image_round_trip_keeps_rgb_order(tmp_path):
    img = frame_image(3, (16, 32))
    img[0, 0] = (255, 0, 0)  # pure red must stay in channel 0 (cv2 stores BGR)
    path = tmp_path / "f.png"
    layout.write_image(path, img)
    back = layout.read_image(path)
    assert back.dtype == np.uint8 and back.shape == (16, 32, 3)
    np.testing.assert_array_equal(back, img)
    assert tuple(back[0, 0]) == (255, 0, 0)


def test_image_taller_than_half_width_keeps_top_rows(tmp_path):
    img = frame_image(1, (20, 32))
    layout.write_image(tmp_path / "tall.png", img)
    np.testing.assert_array_equal(layout.read_image(tmp_path / "tall.png"), img[:16])


@pytest.mark.parametrize("hw", [(10, 32), (16, 33)])
def test_image_bad_aspect_rejected(tmp_path, hw):
    layout.write_image(tmp_path / "bad.png", frame_image(0, hw))
    with pytest.raises(DatasetFormatError, match=r"bad\.png.*2:1"):
        layout.read_image(tmp_path / "bad.png")


def test_image_corrupt_and_missing(tmp_path):
    (tmp_path / "c.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(DatasetFormatError, match=r"c\.png.*corrupt"):
        layout.read_image(tmp_path / "c.png")
    with pytest.raises(DatasetFormatError, match=r"m\.png.*missing"):
        layout.read_image(tmp_path / "m.png")


# ---------------------------------------------------------------------------------------------- labels
def test_labels_kitti_size_order(tmp_path):
    path = tmp_path / "l.txt"
    path.write_text("Car 1.5 1.8 4.5 10 -5 -0.4 0.25\n\n  \nPedestrian 1.7 0.6 0.5 1 2 3 0\n")
    objs = layout.read_labels(path)
    assert [o.cls for o in objs] == ["Car", "Pedestrian"]
    # h w l → dz dy dx: stored box is [x, y, z, dx, dy, dz, yaw]
    np.testing.assert_array_equal(objs[0].box, [10, -5, -0.4, 4.5, 1.8, 1.5, 0.25])


def test_labels_round_trip_exact(tmp_path):
    rng = np.random.default_rng(0)
    # full-precision floats within the label limits: centre and yaw signed, sizes positive
    boxes = [np.r_[rng.normal(size=3), rng.uniform(0.1, 5.0, 3), rng.normal()] for _ in range(3)]
    objs = [layout.LabelObject(c, b) for c, b in zip(("Car", "Truck", "Cyclist"), boxes)]
    layout.write_labels(tmp_path / "l.txt", objs)
    assert layout.read_labels(tmp_path / "l.txt") == objs
    layout.write_labels(tmp_path / "empty.txt", [])
    assert layout.read_labels(tmp_path / "empty.txt") == []


@pytest.mark.parametrize(
    "bad, what",
    [
        ("Car 1 2 3 4 5 6\n", "8 tokens"),
        ("Car 1 2 3 4 5 6 x\n", "non-numeric"),
        ("Car 1 2 3 4 5 6 nan\n", "non-finite"),
    ],
)
def test_labels_malformed_names_file_and_line(tmp_path, bad, what):
    path = tmp_path / "0000000004.txt"
    path.write_text("Car 1.5 1.8 4.5 10 -5 -0.4 0.25\n\n" + bad)
    with pytest.raises(DatasetFormatError, match=rf"0000000004\.txt, line 3: .*{what}") as info:
        layout.read_labels(path)
    assert info.value.line == 3 and info.value.path == path


# ---------------------------------------------------------------------------------------------- LiDAR / oxts / timestamps
def test_lidar_round_trip_and_truncation(tmp_path):
    pts = np.random.default_rng(1).normal(size=(5, 9)).astype(np.float32)
    layout.write_lidar(tmp_path / "p.bin", pts)
    assert (tmp_path / "p.bin").stat().st_size == 5 * 36
    back = layout.read_lidar(tmp_path / "p.bin")
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, pts)
    (tmp_path / "t.bin").write_bytes((tmp_path / "p.bin").read_bytes()[:-4])
    with pytest.raises(DatasetFormatError, match=r"t\.bin.*multiple of 36"):
        layout.read_lidar(tmp_path / "t.bin")
    with pytest.raises(ValueError, match=r"write_lidar needs \(N, 9\) points.*got \(3, 4\)"):
        layout.write_lidar(tmp_path / "x.bin", np.zeros((3, 4)))


def test_oxts_first_line_only(tmp_path):
    values = [54.767812345678, -1.5712345678, 61.2, 0.01, -0.02, 1.57]
    layout.write_oxts(tmp_path / "o.txt", values)
    np.testing.assert_array_equal(layout.read_oxts(tmp_path / "o.txt"), values)
    (tmp_path / "two.txt").write_text("1 2 3 4 5 6\n7 8\n")
    np.testing.assert_array_equal(layout.read_oxts(tmp_path / "two.txt"), [1, 2, 3, 4, 5, 6])
    (tmp_path / "bad.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DatasetFormatError, match=r"bad\.txt, line 1: .*6 floats"):
        layout.read_oxts(tmp_path / "bad.txt")


def test_timestamps_round_trip(tmp_path):
    lines = ["2023-05-01 12:00:00.000001", "2023-05-01 12:00:00.066667"]
    layout.write_timestamps(tmp_path / "t.txt", lines)
    assert (tmp_path / "t.txt").read_text().count("\n") == 2
    assert layout.read_timestamps(tmp_path / "t.txt") == lines
    with pytest.raises(ValueError, match="timestamp 0 contains a line break"):
        layout.write_timestamps(tmp_path / "t.txt", ["a\nb"])


def test_dataformat_files_describe_fields(tmp_path):
    for modality, word in (("labels", "yaw"), ("ouster_points", "reflectivity"), ("oxts", "lat")):
        layout.write_dataformat(tmp_path / f"{modality}.txt", modality)
        assert word in (tmp_path / f"{modality}.txt").read_text()
    with pytest.raises(ValueError, match="no dataformat.txt for 'image'"):
        layout.write_dataformat(tmp_path / "i.txt", "image")


# ---------------------------------------------------------------------------------------------- split pickle
def test_split_round_trip_like_reference(tmp_path):
    train, val = layout.contiguous_split(16407, 11510, 1640)
    assert len(train) == 14767 and len(val) == 1640
    assert val[0] == 11510 and val[-1] == 13149 and 11509 in train and 13150 in train
    layout.write_split(tmp_path / "s.pkl", train, val)
    raw = (tmp_path / "s.pkl").read_bytes()
    assert raw[:2] == b"\x80\x04"  # protocol 4 like the shipped file
    obj = pickle.loads(raw)
    assert set(obj) == {"train_indices", "test_indices"} and obj["train_indices"].dtype == np.int64
    split = layout.read_split(tmp_path / "s.pkl")
    np.testing.assert_array_equal(split["train_indices"], train)
    np.testing.assert_array_equal(split["test_indices"], val)


def test_split_reads_protocol_2_and_5_arrays(tmp_path):
    # numpy reconstructs arrays differently per protocol (_reconstruct vs _frombuffer); protocol 5 must work too.
    obj = {"train_indices": np.array([0, 1, 4]), "test_indices": np.array([2, 3], dtype=np.int32)}
    (tmp_path / "p5.pkl").write_bytes(pickle.dumps(obj, protocol=5))
    split = layout.read_split(tmp_path / "p5.pkl")
    np.testing.assert_array_equal(split["test_indices"], [2, 3])
    assert split["test_indices"].dtype == np.int64


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_split_refuses_code_execution(tmp_path):
    marker = tmp_path / "pwned"
    payload = {"train_indices": _Evil(marker), "test_indices": np.arange(3)}
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(payload, protocol=4))
    with pytest.raises(DatasetFormatError, match=r"evil\.pkl.*refusing global .*system"):
        layout.read_split(tmp_path / "evil.pkl")
    assert not marker.exists()


def test_split_refuses_builtins_eval(tmp_path):
    class Eval:
        def __reduce__(self):
            return (eval, ("1 + 1",))

    (tmp_path / "e.pkl").write_bytes(pickle.dumps(Eval(), protocol=4))
    with pytest.raises(DatasetFormatError, match="refusing global builtins.eval"):
        layout.read_split(tmp_path / "e.pkl")


@pytest.mark.parametrize(
    "obj, what",
    [
        ({"train_indices": np.arange(3)}, "keys"),
        ([1, 2], "dict"),
        ({"train_indices": np.arange(3), "test_indices": np.array([3.0])}, "integer"),
        ({"train_indices": np.array([0, 2, 1]), "test_indices": np.array([3])}, "sorted"),
        ({"train_indices": np.array([0, 1, 1]), "test_indices": np.array([3])}, "duplicates"),
        ({"train_indices": np.array([0, 1, 2]), "test_indices": np.array([2, 3])}, "both"),
        ({"train_indices": np.array([-1, 1]), "test_indices": np.array([2])}, "negative"),
        ({"train_indices": np.zeros((2, 2), int), "test_indices": np.array([2])}, "1-D"),
    ],
)
def test_split_validation(tmp_path, obj, what):
    (tmp_path / "s.pkl").write_bytes(pickle.dumps(obj, protocol=4))
    with pytest.raises(DatasetFormatError, match=what):
        layout.read_split(tmp_path / "s.pkl")


def test_contiguous_split_bounds():
    train, val = layout.contiguous_split(10, 7, 3)
    np.testing.assert_array_equal(val, [7, 8, 9])
    np.testing.assert_array_equal(train, np.arange(7))
    with pytest.raises(ValueError, match=r"validation block \[8, 11\) does not fit 10 frames"):
        layout.contiguous_split(10, 8, 3)


# ---------------------------------------------------------------------------------------------- os1 / md5
def test_os1_round_trip_and_validation(tmp_path):
    meta = layout.default_os1_metadata()
    fmt = meta["data_format"]
    assert fmt["pixels_per_column"] == 128 and fmt["columns_per_frame"] == 2048
    assert len(fmt["pixel_shift_by_row"]) == 128
    layout.write_os1(tmp_path / "os1.json", meta)
    assert layout.read_os1(tmp_path / "os1.json") == meta
    fmt["pixel_shift_by_row"] = fmt["pixel_shift_by_row"][:5]
    layout.write_os1(tmp_path / "bad.json", meta)
    with pytest.raises(DatasetFormatError, match=r"bad\.json.*pixel_shift_by_row"):
        layout.read_os1(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(DatasetFormatError, match="JSON"):
        layout.read_os1(tmp_path / "broken.json")


def test_md5sums_detects_changes(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.txt").write_text("hello")
    (tmp_path / "y.bin").write_bytes(b"\x00\x01")
    path = layout.write_md5sums(tmp_path)
    sums = layout.read_md5sums(path)
    assert sums == {
        "a/x.txt": "5d41402abc4b2a76b9719d911017c592",
        "y.bin": layout.file_md5(tmp_path / "y.bin"),
    }
    assert layout.check_md5sums(tmp_path) == []
    (tmp_path / "a" / "x.txt").write_text("hellO")
    (tmp_path / "y.bin").unlink()
    assert sorted(layout.check_md5sums(tmp_path)) == ["a/x.txt", "y.bin"]


def test_md5sums_parses_md5sum_binary_marker(tmp_path):
    (tmp_path / "m.txt").write_text("5D41402ABC4B2A76B9719D911017C592 *./a/x.txt\n")
    assert layout.read_md5sums(tmp_path / "m.txt") == {"a/x.txt": "5d41402abc4b2a76b9719d911017c592"}
    (tmp_path / "bad.txt").write_text("nothex  a\n")
    with pytest.raises(DatasetFormatError, match=r"bad\.txt, line 1"):
        layout.read_md5sums(tmp_path / "bad.txt")


# ---------------------------------------------------------------------------------------------- check_layout
def test_check_layout_accepts_valid_tree(tmp_path):
    write_dataset(tmp_path, n_frames=5, lidar=True, oxts=True)
    stems = layout.check_layout(tmp_path, require_lidar=True, require_oxts=True)
    assert stems == [layout.stem(k) for k in range(5)]
    assert layout.check_md5sums(tmp_path) == []


def test_check_layout_missing_root_mentions_how_to_get_data(tmp_path):
    with pytest.raises(DatasetLayoutError, match="does not exist or is not a folder") as info:
        layout.check_layout(tmp_path / "nope")
    msg = str(info.value)
    assert "nope" in msg and "python -m bev360.data download" in msg and "python -m bev360.data synth" in msg
    assert "labels/" in msg  # the expected tree is shown


def test_check_layout_missing_split(tmp_path):
    write_dataset(tmp_path, n_frames=3, val=(0, 1))
    layout.Layout(tmp_path).split_path().unlink()
    with pytest.raises(DatasetLayoutError, match="dataset_indices.pkl"):
        layout.check_layout(tmp_path)
    assert len(layout.check_layout(tmp_path, require_split=False)) == 3


def test_check_layout_timestamp_count_mismatch(tmp_path):
    write_dataset(tmp_path, n_frames=3, val=(0, 1))
    lay = layout.Layout(tmp_path)
    layout.write_timestamps(lay.timestamps_path("labels"), ["a", "b"])
    with pytest.raises(
        DatasetLayoutError, match=r"image/timestamps.txt: 3 lines.*labels/timestamps.txt: 2 lines"
    ):
        layout.check_layout(tmp_path)


def test_check_layout_missing_label_file(tmp_path):
    write_dataset(tmp_path, n_frames=4, val=(0, 1))
    layout.Layout(tmp_path).label_path(layout.stem(2)).unlink()
    with pytest.raises(DatasetLayoutError, match=r"1 of 4 frames .* no labels file.*0000000002\.txt"):
        layout.check_layout(tmp_path)


def test_check_layout_requires_lidar_only_when_asked(tmp_path):
    write_dataset(tmp_path, n_frames=3, val=(0, 1))
    assert len(layout.check_layout(tmp_path)) == 3
    with pytest.raises(DatasetLayoutError, match="ouster_points"):
        layout.check_layout(tmp_path, require_lidar=True)
    with pytest.raises(DatasetLayoutError, match="oxts"):
        layout.check_layout(tmp_path, require_oxts=True)


def test_check_layout_split_out_of_range(tmp_path):
    write_dataset(tmp_path, n_frames=4, val=(0, 1))
    layout.write_split(layout.Layout(tmp_path).split_path(), [0, 1, 2], [7])
    with pytest.raises(DatasetLayoutError, match=r"test_indices refers to frame position 7 but only 4"):
        layout.check_layout(tmp_path)


def test_check_layout_no_frames_of_version(tmp_path):
    write_dataset(tmp_path, n_frames=3, val=(0, 1))
    with pytest.raises(DatasetLayoutError, match="no frames of version 'extended'"):
        layout.check_layout(tmp_path, version="extended")


def test_write_md5sums_with_relative_root(tmp_path, monkeypatch):
    from bev360.data import layout

    monkeypatch.chdir(tmp_path)
    (tmp_path / "rel" / "set" / "image").mkdir(parents=True)
    (tmp_path / "rel" / "set" / "image" / "a.txt").write_text("x")
    md5 = layout.write_md5sums(Path("rel/set"))
    assert layout.read_md5sums(md5) == {"image/a.txt": "9dd4e461268c8034f5c8564e155c67a6"}
    assert layout.check_md5sums(Path("rel/set")) == []
