import sys
import types

import numpy as np
import pytest
import torch

import bev360.data
from bev360.data import Dur360BEVDataModule, layout
from bev360.data.errors import DatasetLayoutError
from helpers.data import write_dataset

#: These loader tests read the split pickle's blocks as they are: 5 training frames leave no room to carve a
#: validation block (tests/data/test_val_split.py covers data.val_source=train_holdout).
TEST_BLOCK = {"val_source": "test_block"}


@pytest.fixture
def root(tmp_path):
    return write_dataset(tmp_path / "ds", n_frames=8, val=(5, 3))


def _stems(loader):
    return [s for batch in loader for s in batch["stem"]]


def test_loaders_cover_splits_in_order(root):
    dm = Dur360BEVDataModule(root, batch_size=2, shuffle_train=False, **TEST_BLOCK)
    dm.setup("fit")
    assert _stems(dm.val_dataloader()) == [layout.stem(k) for k in (5, 6, 7)]
    assert _stems(dm.train_dataloader()) == [layout.stem(k) for k in range(5)]
    dm.setup("test")
    assert _stems(dm.test_dataloader()) == _stems(dm.val_dataloader())  # test_block: val is the test block


def test_train_shuffles_and_drop_last(root):
    dm = Dur360BEVDataModule(root, batch_size=2, drop_last=True, **TEST_BLOCK)
    dm.setup("fit")
    torch.manual_seed(0)
    orders = {tuple(_stems(dm.train_dataloader())) for _ in range(6)}
    assert len(orders) > 1 and all(len(o) == 4 for o in orders)
    assert not dm.val_dataloader().drop_last
    assert dm.train_dataloader().drop_last


def test_batches_with_worker_processes(root):
    dm = Dur360BEVDataModule(
        root, batch_size=3, num_workers=2, persistent_workers=True, shuffle_train=False, **TEST_BLOCK
    )
    dm.setup("fit")
    loader = dm.train_dataloader()
    assert loader.persistent_workers
    batches = list(loader)
    assert [b["image"].shape[0] for b in batches] == [3, 2]
    assert batches[0]["bev_seg"].shape == (3, 1, 200, 200)
    assert [len(b["boxes"]) for b in batches] == [3, 2]
    assert _stems(batches) == [layout.stem(k) for k in range(5)]


def test_persistent_workers_off_without_workers(root):
    dm = Dur360BEVDataModule(root, num_workers=0, persistent_workers=True, **TEST_BLOCK)
    dm.setup("validate")
    assert dm.train_set is None
    assert not dm.val_dataloader().persistent_workers


def test_dataset_options_are_forwarded(root):
    dm = Dur360BEVDataModule(
        root,
        batch_size=1,
        target_mode="exact",
        image_size=[8, 16],
        classes=["vehicle", "pedestrian"],
        **TEST_BLOCK,
    )
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))
    assert batch["image"].shape == (1, 3, 8, 16) and batch["bev_seg"].shape == (1, 2, 200, 200)
    assert dm.val_set.target_mode == "exact"


def test_missing_dataset_error_at_setup(tmp_path):
    dm = Dur360BEVDataModule(tmp_path / "none")
    dm.prepare_data()  # nothing to do without `synthetic`
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        dm.setup("fit")


@pytest.fixture
def fake_generator(monkeypatch):
    # Stands in for bev360.data.synthetic (owned elsewhere) with the agreed generate(out, frames, seed=0, ...).
    calls = []

    def generate(out, frames, seed=0, lidar=False):
        calls.append({"out": out, "frames": frames, "seed": seed, "lidar": lidar})
        return write_dataset(out, n_frames=frames, val=(frames - 2, 2), lidar=lidar)

    module = types.ModuleType("bev360.data.synthetic")
    module.generate = generate
    monkeypatch.setitem(sys.modules, "bev360.data.synthetic", module)
    monkeypatch.setattr(bev360.data, "synthetic", module, raising=False)
    return calls


def test_prepare_data_generates_synthetic_once(tmp_path, fake_generator):
    root = tmp_path / "synth"
    dm = Dur360BEVDataModule(root, batch_size=2, synthetic={"frames": 5, "seed": 3}, **TEST_BLOCK)
    dm.prepare_data()
    assert fake_generator == [{"out": root, "frames": 5, "seed": 3, "lidar": False}]
    dm.prepare_data()  # the dataset now exists: not generated again
    assert len(fake_generator) == 1
    dm.setup("fit")
    assert (len(dm.train_set), len(dm.val_set)) == (3, 2)


def test_prepare_data_refuses_non_empty_foreign_folder(tmp_path, fake_generator):
    (tmp_path / "notes.txt").write_text("mine")
    dm = Dur360BEVDataModule(tmp_path, synthetic={"frames": 4})
    with pytest.raises(DatasetLayoutError, match="not empty"):
        dm.prepare_data()
    assert fake_generator == []


def test_prepare_data_resumes_partial_tree(tmp_path, fake_generator):
    root = tmp_path / "partial"
    layout.write_image(
        layout.Layout(root).image_path(layout.stem(0)), np.zeros((16, 32, 3), np.uint8)
    )  # interrupted: no split yet
    Dur360BEVDataModule(root, synthetic={"frames": 4}).prepare_data()
    assert len(fake_generator) == 1


def test_bad_arguments(root):
    with pytest.raises(ValueError, match="batch_size must be positive, got 0"):
        Dur360BEVDataModule(root, batch_size=0)
    with pytest.raises(TypeError, match="synthetic must be a mapping .* got int"):
        Dur360BEVDataModule(root, synthetic=5)
    with pytest.raises(RuntimeError, match="setup"):
        Dur360BEVDataModule(root).train_dataloader()


def test_the_data_fingerprint_changes_with_the_split_file_and_the_frame_count(tmp_path):
    a = write_dataset(tmp_path / "a", n_frames=6, val=(4, 2))
    b = write_dataset(tmp_path / "b", n_frames=6, val=(4, 2))
    c = write_dataset(tmp_path / "c", n_frames=6, val=(3, 3))  # another split of the same frames
    d = write_dataset(tmp_path / "d", n_frames=8, val=(4, 2))  # two more frames, the same split pickle
    fp = {n: Dur360BEVDataModule(r, **TEST_BLOCK).data_fingerprint() for n, r in zip("abcd", (a, b, c, d))}
    assert fp["a"] == fp["b"] and fp["a"].endswith("/6")
    assert fp["c"] != fp["a"] and fp["d"] != fp["a"] and fp["d"].endswith("/8")


def test_generation_goes_only_into_generate_into(tmp_path, fake_generator):
    mine = tmp_path / "mine"
    mine.mkdir()
    dm = Dur360BEVDataModule(mine, synthetic={"frames": 4}, generate_into=tmp_path / "default")
    with pytest.raises(DatasetLayoutError, match=r"data\.root=.*mine holds no data set.*bev360\.data synth"):
        dm.prepare_data()
    assert fake_generator == [] and list(mine.iterdir()) == []
    Dur360BEVDataModule(
        tmp_path / "default", synthetic={"frames": 4}, generate_into=tmp_path / "default"
    ).prepare_data()
    assert len(fake_generator) == 1
