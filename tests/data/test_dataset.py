import numpy as np
import pytest
import torch

from bev360.data import Dur360BEVDataset, collate_bev, layout, raw_to_upright
from bev360.data.errors import DatasetFormatError, DatasetLayoutError, FrameLoadError
from bev360.data.targets import class_boxes, rasterize_labels
from helpers.data import frame_image, frame_objects, write_dataset


@pytest.fixture
def root(tmp_path):
    return write_dataset(tmp_path / "ds", n_frames=7, val=(3, 2), oxts=True)


def test_split_lengths_and_indices(root):
    train = Dur360BEVDataset(root, split="train")
    val = Dur360BEVDataset(root, split="val")
    everything = Dur360BEVDataset(root, split="all")
    assert (len(train), len(val), len(everything)) == (5, 2, 7)
    assert [val[i]["index"] for i in range(2)] == [3, 4]
    assert [train[i]["stem"] for i in range(len(train))] == [layout.stem(k) for k in (0, 1, 2, 5, 6)]
    assert val[-1]["stem"] == layout.stem(4)
    with pytest.raises(IndexError, match="item 2 out of range for the 'val' split of 2 frames"):
        val[2]


def test_len_counts_items_not_timestamp_lines(root):
    # Reference bug (docs/reference.md#quirk-length-counts-timestamp-lines): len() was the line count of
    # image/timestamps.txt.
    lay = layout.Layout(root)
    for modality in ("image", "labels", "oxts"):
        layout.write_timestamps(lay.timestamps_path(modality), [str(k) for k in range(50)])
    assert len(Dur360BEVDataset(root, split="all")) == 7


def test_item_contents_match_files(root):
    ds = Dur360BEVDataset(root, split="all")
    item = ds[1]
    assert item["stem"] == layout.stem(1) and item["index"] == 1
    img = item["image"]
    assert img.dtype == torch.float32 and img.shape == (3, 16, 32)
    expected = raw_to_upright(frame_image(1, (16, 32))).astype(np.float32) / 255
    np.testing.assert_allclose(img.permute(1, 2, 0).numpy(), expected, atol=1e-7)
    targets = rasterize_labels(frame_objects(1))
    for key in ("bev_seg", "center", "offset"):
        assert item[key].dtype == torch.float32
        np.testing.assert_array_equal(item[key].numpy(), targets[key])
    assert item["bev_seg"].sum() > 0
    np.testing.assert_allclose(item["boxes"].numpy(), class_boxes(frame_objects(1)), rtol=1e-6)
    assert item["boxes"].shape == (1, 7)
    assert "points" not in item
    assert "oxts" not in item


def test_full_resolution_frame_shape(tmp_path):
    root = write_dataset(tmp_path, n_frames=1, val=(0, 1), image_hw=(640, 1280))
    item = Dur360BEVDataset(root, split="val")[0]
    assert item["image"].shape == (3, 640, 1280)
    assert 0.0 <= item["image"].min() and item["image"].max() <= 1.0


def test_empty_frame_boxes_are_0_by_7(root):
    item = Dur360BEVDataset(root, split="all")[0]  # frame 0 has only a pedestrian and a cyclist
    assert item["boxes"].shape == (0, 7) and item["boxes"].dtype == torch.float32
    assert item["bev_seg"].sum() == 0 and item["center"].sum() == 0


def test_target_mode_and_pedestrian_channel(root):
    item = Dur360BEVDataset(root, split="all", target_mode="exact", classes=("vehicle", "pedestrian"))[2]
    targets = rasterize_labels(frame_objects(2), mode="exact", classes=("vehicle", "pedestrian"))
    assert item["bev_seg"].shape == (2, 200, 200)
    np.testing.assert_array_equal(item["bev_seg"].numpy(), targets["bev_seg"])
    assert item["bev_seg"][1].sum() > 0


def test_image_size_resizes_image_only(root):
    item = Dur360BEVDataset(root, split="all", image_size=(8, 16))[2]
    assert item["image"].shape == (3, 8, 16)
    assert item["bev_seg"].shape == (1, 200, 200)
    np.testing.assert_array_equal(item["bev_seg"].numpy(), rasterize_labels(frame_objects(2))["bev_seg"])


def test_cache_serves_identical_items_from_memory_after_the_first_load(root):
    plain = Dur360BEVDataset(root, split="all", image_size=(8, 16))
    cached = Dur360BEVDataset(root, split="all", image_size=(8, 16), cache=True)
    first = [cached[i] for i in range(len(cached))]
    lay = layout.Layout(root)
    for i in range(len(cached)):  # the files are gone: later epochs must not need them
        lay.image_path(layout.stem(i)).unlink()
        lay.label_path(layout.stem(i)).unlink()
    for i, item in enumerate(first):
        again = cached[i]
        for key in ("image", "bev_seg", "center", "offset", "boxes"):
            torch.testing.assert_close(again[key], item[key], rtol=0, atol=0)
        assert again["stem"] == layout.stem(i) and again["image"].dtype == torch.float32
        # a consumer scribbling on its image does not reach the cache
        again["image"].zero_()
        assert cached[i]["image"].max() > 0
    with pytest.raises(FrameLoadError, match="label file is missing"):
        plain[0]  # without the cache, the missing files are read (and named)


def test_lidar_is_never_read_unless_asked(tmp_path):
    root = write_dataset(tmp_path, n_frames=3, val=(0, 1), lidar=True)
    lay = layout.Layout(root)
    lay.lidar_path(layout.stem(1)).write_bytes(b"\x00" * 7)  # corrupt: not a multiple of 36 bytes
    lay.lidar_path(layout.stem(2)).unlink()  # missing
    cam_only = Dur360BEVDataset(root, split="all")
    assert [cam_only[i]["stem"] for i in range(3)] == [layout.stem(k) for k in range(3)]
    with pytest.raises(DatasetLayoutError, match="ouster_points"):
        Dur360BEVDataset(root, split="all", load_lidar=True)


def test_lidar_and_oxts_when_asked(tmp_path):
    root = write_dataset(tmp_path, n_frames=2, val=(0, 1), lidar=True, oxts=True, points_per_frame=5)
    item = Dur360BEVDataset(root, split="all", load_lidar=True, load_oxts=True)[1]
    assert item["points"].shape == (5, 9) and item["points"].dtype == torch.float32
    np.testing.assert_array_equal(
        item["points"].numpy(), layout.read_lidar(layout.Layout(root).lidar_path(layout.stem(1)))
    )
    assert item["oxts"].dtype == torch.float64
    assert item["oxts"][0].item() == pytest.approx(54.77 + 1e-6, abs=1e-12)


def test_corrupt_png_and_bad_label_name_the_file(root):
    lay = layout.Layout(root)
    lay.image_path(layout.stem(5)).write_bytes(b"garbage")
    ds = Dur360BEVDataset(root, split="all")
    with pytest.raises(FrameLoadError, match=r"0000000005\.png") as info:
        ds[5]
    assert isinstance(info.value.__cause__, DatasetFormatError)
    lay.label_path(layout.stem(6)).write_text("Car 1 2 3\n")
    # a bad label line is found when the dataset is built, before any frame is loaded
    with pytest.raises(DatasetFormatError, match=r"0000000006\.txt, line 1"):
        Dur360BEVDataset(root, split="all")


def test_construction_fails_with_clear_layout_errors(tmp_path):
    with pytest.raises(DatasetLayoutError, match="python -m bev360.data synth"):
        Dur360BEVDataset(tmp_path / "missing")
    root = write_dataset(tmp_path / "ds", n_frames=4, val=(1, 1))
    layout.Layout(root).split_path().unlink()
    with pytest.raises(DatasetLayoutError, match="dataset_indices.pkl"):
        Dur360BEVDataset(root, split="train")
    assert len(Dur360BEVDataset(root, split="all")) == 4
    layout.write_split(layout.Layout(root).split_path(), [0, 1], [9])
    with pytest.raises(DatasetLayoutError, match="out of range|refers to frame position 9"):
        Dur360BEVDataset(root, split="val")


def test_bad_arguments(root):
    with pytest.raises(ValueError, match="split"):
        Dur360BEVDataset(root, split="validation")
    with pytest.raises(ValueError, match="target_mode"):
        Dur360BEVDataset(root, target_mode="clean")
    with pytest.raises(ValueError, match="classes"):
        Dur360BEVDataset(root, classes=("lane",))
    with pytest.raises(ValueError, match="image_size"):
        Dur360BEVDataset(root, image_size=(0, 4))


def test_collate_variable_box_counts(root):
    ds = Dur360BEVDataset(root, split="all", load_oxts=True)
    batch = collate_bev([ds[0], ds[1], ds[2]])
    assert batch["image"].shape == (3, 3, 16, 32)
    assert batch["bev_seg"].shape == (3, 1, 200, 200) and batch["offset"].shape == (3, 2, 200, 200)
    assert [b.shape[0] for b in batch["boxes"]] == [0, 1, 2]
    assert batch["stem"] == [layout.stem(k) for k in range(3)]
    assert batch["index"].tolist() == [0, 1, 2]
    assert batch["oxts"].shape == (3, 6)
    with pytest.raises(ValueError, match="keys"):
        collate_bev([ds[0], {"image": ds[0]["image"]}])


# ---------------------------------------------------------------------------------------------- a failed frame
def test_corrupt_png_error_names_stem_split_and_file(root):
    victim = layout.Layout(root).image_path(layout.stem(4))
    victim.write_bytes(victim.read_bytes()[:40])  # truncated PNG
    val = Dur360BEVDataset(root, split="val")  # frames 3, 4
    assert val[0]["stem"] == layout.stem(3)
    with pytest.raises(FrameLoadError, match="corrupt") as info:
        val[1]
    err = info.value
    assert (err.stem, err.split, err.path, err.index) == (layout.stem(4), "val", victim, 4)
    text = str(err)
    assert f"frame {layout.stem(4)} of the 'val' split" in text and str(victim) in text and "corrupt" in text
    assert isinstance(err.__cause__, DatasetFormatError) and err.__cause__.path == victim


def test_label_broken_after_construction_names_the_frame(root):
    train = Dur360BEVDataset(root, split="train")  # frames 0, 1, 2, 5, 6
    victim = layout.Layout(root).label_path(layout.stem(5))
    victim.write_bytes(b"Car 1.5 1.8 4.5 10 -5 -0.4 0.25\n\xff\xfe 1 2\n")
    with pytest.raises(FrameLoadError, match=rf"frame 0000000005 of the 'train' split .*{victim}") as info:
        train[3]
    assert info.value.__cause__.line == 2  # the reader's own error, chained


def test_any_failure_while_building_a_frame_names_it(root, monkeypatch):
    import bev360.data.dataset as dataset_module

    def broken(*args, **kwargs):
        raise RuntimeError("rasteriser exploded")

    ds = Dur360BEVDataset(root, split="all", cache=True)
    monkeypatch.setattr(dataset_module, "rasterize_labels", broken)
    with pytest.raises(
        FrameLoadError, match=r"frame 0000000002 of the 'all' split .*RuntimeError: rasteriser"
    ):
        ds[2]
    monkeypatch.undo()
    assert ds[2]["bev_seg"].sum() > 0  # the failure was not cached: the frame loads once the fault is gone


def test_failed_frame_is_named_across_a_loader_worker(root):
    layout.Layout(root).image_path(layout.stem(1)).write_bytes(b"garbage")
    loader = torch.utils.data.DataLoader(
        Dur360BEVDataset(root, split="all"), batch_size=1, num_workers=1, collate_fn=collate_bev
    )
    with pytest.raises(FrameLoadError, match=r"frame 0000000001 of the 'all' split .*0000000001\.png"):
        for _ in loader:
            pass
