"""Label plausibility: every implausible line is an error naming its file, line, token and limit, wherever read."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from bev360.data import Dur360BEVDataset, layout
from bev360.data import synthetic as S
from bev360.data.errors import DatasetFormatError
from bev360.data.targets import DEFAULT_CLASS_MAP, rasterize, rasterize_labels
from helpers.data import write_dataset

GOOD = "Car 1.5 1.8 4.5 10 -5 -0.4 0.25"


@pytest.mark.parametrize(
    "bad, what",
    [
        ("Car 1.5 -1.8 4.5 10 -5 -0.4 0.25", r"size w = -1\.8 m must be > 0"),
        ("Car 0 1.8 4.5 10 -5 -0.4 0.25", r"size h = 0\.0 m must be > 0"),
        (
            "Car 1.5 1.8 1e12 10 -5 -0.4 0.25",
            r"size l = 1000000000000\.0 m exceeds the limit of 30 m per side",
        ),
        ("Car 1.5 1.8 4.5 nan -5 -0.4 0.25", r"non-finite value x = nan"),
        ("Car 1.5 1.8 4.5 10 -5 -0.4 inf", r"non-finite value yaw = inf"),
        ("Car 1.5 1.8 4.5 10 -250 -0.4 0.25", r"centre y = -250\.0 m is outside \|y\| <= 200 m"),
        ("Car 1.5 1.8 4.5 10 -5 35 0.25", r"centre z = 35\.0 m is outside \|z\| <= 20 m .*max_z_m"),
        ("Car 1.5 1.8 4.5 10 -5", r"expected 8 tokens 'class h w l x y z yaw', got 6"),
    ],
    ids=["negative-size", "zero-size", "1e12-box", "nan-x", "inf-yaw", "far-y", "high-z", "too-few-tokens"],
)
def test_implausible_line_names_file_line_token_and_limit(tmp_path: Path, bad: str, what: str):
    path = tmp_path / "0000000007.txt"
    path.write_text(f"{GOOD}\n{bad}\n{GOOD}\n")
    with pytest.raises(DatasetFormatError, match=rf"0000000007\.txt, line 2: {what}") as info:
        layout.read_labels(path)
    assert info.value.path == path and info.value.line == 2


def test_negative_size_is_refused_in_both_modes_not_rasterised(tmp_path: Path):
    # Once 40 cells in legacy mode and 0 in exact mode from the same line; now the dataset refuses the file.
    root = write_dataset(tmp_path / "ds", n_frames=3, val=(2, 1))
    victim = layout.Layout(root).label_path(layout.stem(1))
    victim.write_text(f"{GOOD}\nCar 1.5 -1.8 4.5 10 -5 -0.4 0.25\n")
    for mode in ("legacy", "exact"):
        with pytest.raises(DatasetFormatError, match=rf"{victim}, line 2: size w = -1\.8"):
            Dur360BEVDataset(root, split="train", target_mode=mode)
    assert len(Dur360BEVDataset(root, split="val")) == 1  # the other split does not hold that frame


def test_limits_are_configurable_and_checked(tmp_path: Path):
    path = tmp_path / "l.txt"
    path.write_text("Truck 4 2.5 40 10 -5 -0.4 0.25\n")  # a 40 m road train
    with pytest.raises(
        DatasetFormatError, match=r"exceeds the limit of 30 m .*data\.label_limits\.max_size_m"
    ):
        layout.read_labels(path)
    (obj,) = layout.read_labels(path, layout.LabelLimits.of({"max_size_m": 50}))
    assert obj.box[3] == 40.0
    assert layout.LabelLimits.of(None) == layout.LABEL_LIMITS == layout.LabelLimits(30.0, 200.0, 20.0)
    with pytest.raises(ValueError, match=r"data\.label_limits has unknown key\(s\) \['max_size'\]"):
        layout.LabelLimits.of({"max_size": 50})
    with pytest.raises(ValueError, match=r"data\.label_limits\.max_xy_m must be a positive finite number"):
        layout.LabelLimits.of({"max_xy_m": -1})
    root = write_dataset(tmp_path / "ds", n_frames=2, val=(1, 1))
    layout.Layout(root).label_path(layout.stem(0)).write_text("Truck 4 2.5 40 10 -5 -0.4 0.25\n")
    with pytest.raises(DatasetFormatError, match="40"):
        Dur360BEVDataset(root, split="all")
    ds = Dur360BEVDataset(root, split="all", label_limits={"max_size_m": 50.0})
    assert ds[0]["boxes"].shape == (1, 7)


def test_writer_refuses_what_the_reader_refuses(tmp_path: Path):
    bad = layout.LabelObject("Car", np.array([10.0, -5.0, -0.4, 4.5, -1.8, 1.5, 0.25]))
    with pytest.raises(ValueError, match=r"object 1 \(Car\): size w = -1\.8 m must be > 0"):
        layout.write_labels(tmp_path / "l.txt", [layout.LabelObject("Car", np.abs(bad.box)), bad])
    assert not (tmp_path / "l.txt").exists()


def test_rasteriser_refuses_boxes_its_int32_corners_cannot_hold():
    huge = [0.0, 0.0, 0.0, 1e12, 1e12, 1.5, 0.3]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once a RuntimeWarning from the int32 cast, and 0 cells
        with pytest.raises(ValueError, match="int32"):
            rasterize([huge], mode="legacy")
    assert rasterize([huge], mode="exact")["bev_seg"].all()  # exact mode has no cast: the box covers the grid
    negative = layout.LabelObject("Car", np.array([10.0, -5.0, -0.4, 4.5, -1.8, 1.5, 0.25]))
    with pytest.raises(ValueError, match="negative extent"):
        rasterize_labels([negative])  # objects built in code meet the same check as rasterize()


def test_generated_synthetic_data_passes_every_check(small_set: Path):
    # The generator's labels, straight from its scene sampler (many frames, no rendering) ...
    for seed in (0, 2):
        for index in range(60):
            objects = S.frame_scene(seed, index).labels()
            for obj in objects:
                x, y, z, dx, dy, dz, yaw = obj.box
                assert (
                    layout.LABEL_LIMITS.problem(layout.LABEL_TOKENS[1:], (dz, dy, dx, x, y, z, yaw)) is None
                )
                assert obj.cls in DEFAULT_CLASS_MAP, obj.cls
    # ... and a written set: built without error or warning, every label read back.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = Dur360BEVDataset(small_set, split="all")
    assert ds.unknown_classes == {} and sum(ds.class_counts.values()) > 0


def test_datamodule_forwards_and_checks_label_limits(tmp_path: Path):
    from bev360.data import Dur360BEVDataModule

    root = write_dataset(tmp_path / "ds", n_frames=2, val=(1, 1))
    layout.Layout(root).label_path(layout.stem(0)).write_text("Truck 4 2.5 40 10 -5 -0.4 0.25\n")
    with pytest.raises(ValueError, match=r"data\.label_limits has unknown key"):
        Dur360BEVDataModule(root, label_limits={"max_length": 50.0})
    # one training frame: nothing to carve a validation block from, so the pickle's blocks as they are
    strict = Dur360BEVDataModule(root, val_source="test_block")
    with pytest.raises(DatasetFormatError, match=r"0000000000\.txt, line 1: size l = 40\.0 m"):
        strict.setup("fit")
    loose = Dur360BEVDataModule(root, label_limits={"max_size_m": 50.0}, val_source="test_block")
    loose.setup("fit")
    assert loose.train_set is not None and loose.train_set.label_limits.max_size_m == 50.0
