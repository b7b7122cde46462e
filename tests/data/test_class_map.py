"""Class names through ``data.class_map``: the default keeps the reference's classes, unknown names are counted
and reported once per split, and a mapped ``car`` line is rasterised."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from bev360 import config
from bev360.data import Dur360BEVDataset, layout
from bev360.data.errors import UnknownLabelClassWarning
from bev360.data.targets import DEFAULT_CLASS_MAP, check_class_map, rasterize, rasterize_labels
from helpers.data import write_dataset

BOX = [10.0, -5.0, -0.4, 4.5, 1.8, 1.5, 0.25]  # x y z dx dy dz yaw


def _labels(frame: int) -> list[layout.LabelObject]:
    """Frame 1: one `car` (lower case); frame 2: a `Van` and a `car`; frame 3: a `Car`; others: a pedestrian."""
    names = {1: ["car"], 2: ["Van", "car"], 3: ["Car"]}.get(frame, ["Pedestrian"])
    return [layout.LabelObject(n, np.array(BOX) + [k, 0, 0, 0, 0, 0, 0]) for k, n in enumerate(names)]


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return write_dataset(tmp_path / "ds", n_frames=5, val=(3, 2), objects=_labels)


def _build(root: Path, **kwargs) -> tuple[Dur360BEVDataset, list[warnings.WarningMessage]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = Dur360BEVDataset(root, **kwargs)
        items = [
            ds[i] for i in range(len(ds))
        ]  # loading frames adds no warning: one per split, not per frame
    assert len(items) == len(ds)
    return ds, [w for w in caught if issubclass(w.category, UnknownLabelClassWarning)]


def test_unknown_names_are_counted_in_one_warning_per_split(root: Path):
    train, caught = _build(root, split="train")  # frames 0, 1, 2
    assert len(caught) == 1
    text = str(caught[0].message)
    assert "3 labelled object(s) in the 'train' split" in text and str(root) in text
    assert "Van: 1, car: 2 (did you mean Car?)" in text and "+data.class_map.Van=vehicle" in text
    assert train.unknown_classes == {"Van": 1, "car": 2} and train.class_counts["Pedestrian"] == 1
    assert train[1]["bev_seg"].sum() == 0  # the `car` is ignored (and reported), as the reference ignores it
    val, caught = _build(root, split="val")  # frames 3, 4: Car and Pedestrian, nothing unknown
    assert caught == [] and val.unknown_classes == {}


def test_mapping_car_to_vehicle_rasterises_the_box(root: Path):
    class_map = {**DEFAULT_CLASS_MAP, "car": "vehicle", "Van": None}
    ds, caught = _build(root, split="all", class_map=class_map)
    assert caught == [] and ds.unknown_classes == {}
    item = ds[1]
    expected = rasterize([BOX])
    assert item["bev_seg"].sum() == expected["bev_seg"].sum() > 0
    np.testing.assert_array_equal(item["bev_seg"].numpy(), expected["bev_seg"])
    np.testing.assert_array_equal(item["center"].numpy(), expected["center"])
    assert item["boxes"].shape == (1, 7)
    assert ds[2]["boxes"].shape == (1, 7)  # the Van stays out


def test_class_map_from_the_config(root: Path, compose_fast):
    cfg = compose_fast([f"data.root={root}", "+data.class_map.car=vehicle"])
    assert cfg.data.class_map.car == "vehicle" and cfg.data.class_map.Car == "vehicle"
    datamodule = instantiate(cfg.data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        datamodule.setup("fit")
    unknown = [str(w.message) for w in caught if issubclass(w.category, UnknownLabelClassWarning)]
    assert len(unknown) == 1 and "'train' split" in unknown[0] and "Van: 1" in unknown[0]
    assert "car" not in datamodule.train_set.unknown_classes
    assert datamodule.train_set[1]["bev_seg"].sum() > 0
    with pytest.raises(
        InstantiationException, match=r"data\.class_map\.car: 'vehicles' is not a class group"
    ):
        instantiate(compose_fast([f"data.root={root}", "+data.class_map.car=vehicles"]).data)


def test_default_keeps_the_reference_classes():
    assert {n: g for n, g in DEFAULT_CLASS_MAP.items() if g} == {
        "Car": "vehicle",
        "Bus": "vehicle",
        "Truck": "vehicle",
        "Pedestrian": "pedestrian",
    }
    for data in ("synthetic", "dur360bev"):  # the configs spell out the same map and limits
        cfg = config.compose_config("train", [f"data={data}"])
        assert dict(cfg.data.class_map) == DEFAULT_CLASS_MAP
        assert layout.LabelLimits.of(dict(cfg.data.label_limits)) == layout.LABEL_LIMITS
    objs = [layout.LabelObject(n, BOX) for n in ("Car", "Bus", "Truck", "Pedestrian", "Cyclist", "CAR")]
    out = rasterize_labels(objs, classes=("vehicle", "pedestrian"))
    assert out["bev_seg"][0].sum() == rasterize([BOX])["bev_seg"].sum()
    assert out["bev_seg"][1].sum() > 0


def test_bad_class_maps_name_the_key():
    with pytest.raises(ValueError, match=r"data\.class_map\.Van: 'lorry' is not a class group"):
        check_class_map({"Car": "vehicle", "Van": "lorry"})
    with pytest.raises(ValueError, match=r"maps no label name to 'vehicle'"):
        check_class_map({"car": None, "Pedestrian": "pedestrian"})
    with pytest.raises(ValueError, match=r"'Big Car' is not a label name"):
        check_class_map({"Car": "vehicle", "Big Car": "vehicle"})
    with pytest.raises(TypeError, match="data.class_map must map"):
        check_class_map(["Car"])  # type: ignore[arg-type]  # the wrong type on purpose
