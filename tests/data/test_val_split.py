"""Validation apart from the test block: the carved train / val / test splits (docs/validation.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from bev360.data import Dur360BEVDataModule, layout
from bev360.data.dataset import Dur360BEVDataset, carve_splits
from bev360.record import RecordError, RunRecord, read_record, write_record
from helpers.config import compose_config
from helpers.data import write_dataset

#: A pickle shaped like the real one: training frames on both sides of one held-out block.
N_FRAMES, TEST_START, TEST_LEN = 1000, 700, 100


def _pickle() -> tuple[np.ndarray, np.ndarray]:
    return layout.contiguous_split(N_FRAMES, TEST_START, TEST_LEN)


def _runs(frames: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) frame of each run of consecutive frame numbers."""
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    return [(int(run[0]), int(run[-1])) for run in np.split(frames, breaks)]


def _distance_to(frames: np.ndarray, others: np.ndarray) -> np.ndarray:
    return np.abs(frames[:, None] - others[None, :]).min(axis=1)


def test_train_holdout_carves_evenly_spaced_contiguous_blocks_with_guard_gaps() -> None:
    train, test = _pickle()
    splits = carve_splits(train, test, "train_holdout", val_fraction=0.1, val_blocks=4, val_guard=5)
    val = splits["val"]
    np.testing.assert_array_equal(splits["test"], test)
    assert val.size == round(0.1 * train.size) == 90
    blocks = _runs(val)
    assert len(blocks) == 4 and sorted(last - first + 1 for first, last in blocks) == [22, 22, 23, 23]
    # evenly spaced: one block in each quarter of the training frames, none across the held-out block
    quarters = np.array_split(train, 4)
    for (first, last), quarter in zip(blocks, quarters, strict=True):
        assert quarter[0] <= first <= last <= quarter[-1]
    assert not np.intersect1d(val, test).size
    # train: every training frame more than 5 frames from a val frame, and no other
    assert not np.intersect1d(splits["train"], val).size and not np.intersect1d(splits["train"], test).size
    assert _distance_to(splits["train"], val).min() == 6
    far = train[_distance_to(train, val) > 5]
    np.testing.assert_array_equal(splits["train"], far)
    assert splits["train"].size == train.size - 90 - 4 * 2 * 5
    # deterministic: no random generator, the same pickle always gives the same split
    again = carve_splits(train, test, "train_holdout", val_fraction=0.1, val_blocks=4, val_guard=5)
    assert all(np.array_equal(splits[k], again[k]) for k in splits)


def test_a_block_whose_centre_falls_beside_the_test_block_is_slid_off_it() -> None:
    # 90 training frames around the held-out 45..54: one 18-frame block centred on position 45 would span the gap
    train, test = layout.contiguous_split(100, 45, 10)
    splits = carve_splits(train, test, "train_holdout", val_fraction=0.2, val_blocks=1, val_guard=0)
    # inside the stretch after the held-out block, consecutive frames
    assert _runs(splits["val"]) == [(55, 72)]
    assert splits["train"].size == 90 - 18


def test_test_block_validates_on_the_held_out_block_and_trains_on_every_training_frame() -> None:
    train, test = _pickle()
    splits = carve_splits(train, test, "test_block", val_fraction=0.3, val_guard=50)
    np.testing.assert_array_equal(splits["val"], test)
    np.testing.assert_array_equal(splits["test"], test)
    np.testing.assert_array_equal(splits["train"], train)


@pytest.mark.parametrize(
    ("options", "key"),
    [
        ({"val_fraction": 0.0}, "data.val_fraction"),
        ({"val_fraction": -0.1}, "data.val_fraction"),
        ({"val_fraction": 0.6}, "data.val_fraction"),
        ({"val_fraction": 1.0}, "data.val_fraction"),
        ({"val_fraction": float("nan")}, "data.val_fraction"),
        ({"val_fraction": "0.1"}, "data.val_fraction"),
        ({"val_fraction": True}, "data.val_fraction"),
        ({"val_source": "random"}, "data.val_source"),
        ({"val_blocks": 0}, "data.val_blocks"),
        ({"val_blocks": 2.5}, "data.val_blocks"),
        ({"val_guard": -1}, "data.val_guard"),
    ],
)
def test_bad_validation_options_are_refused_naming_the_key(tmp_path: Path, options: dict, key: str) -> None:
    # refused when the data module is built, before anything is read (the root does not even exist)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        Dur360BEVDataModule(tmp_path / "unused", **options)
    train, test = _pickle()
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        carve_splits(train, test, **{"val_source": "train_holdout", **options})


def test_too_few_training_frames_for_a_carving_name_the_key_and_the_way_out() -> None:
    train, test = layout.contiguous_split(8, 5, 3)  # 5 training frames
    with pytest.raises(ValueError, match=r"data\.val_guard=2: .*none of the 5 training frames.*test_block"):
        carve_splits(train, test, "train_holdout", val_fraction=0.2, val_blocks=1, val_guard=2)
    with pytest.raises(ValueError, match=r"data\.val_fraction=0\.5: 1 training frame\(s\).*test_block"):
        carve_splits(train[:1], test, "train_holdout", val_fraction=0.5)


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return write_dataset(tmp_path / "ds", n_frames=60, val=(42, 6))


def _stems(loader) -> list[str]:
    return [s for batch in loader for s in batch["stem"]]


def test_split_stems_are_disjoint_and_each_loader_serves_its_split(root: Path) -> None:
    dm = Dur360BEVDataModule(root, batch_size=4, shuffle_train=False, val_fraction=0.1, val_guard=1)
    stems = dm.split_stems()
    train, val, test = (set(stems[k]) for k in ("train", "val", "test"))
    assert not train & val and not train & test and not val & test
    assert stems["test"] == [layout.stem(k) for k in range(42, 48)]
    assert len(val) == round(0.1 * 54) == 5 and len(train) == 54 - 5 - 4 * 2 * 1
    assert dm.split_frames() == {"train": len(train), "val": 5, "test": 6}
    dm.setup("validate")
    assert dm.train_set is None and dm.test_set is None
    assert _stems(dm.val_dataloader()) == stems["val"]
    dm.setup("fit")
    assert _stems(dm.train_dataloader()) == stems["train"]
    dm.setup("test")
    assert _stems(dm.test_dataloader()) == stems["test"]
    assert (dm.train_set.split, dm.val_set.split, dm.test_set.split) == ("train", "val", "test")


def test_dataset_refuses_indices_outside_its_frames(root: Path) -> None:
    with pytest.raises(ValueError, match=r"'val' split run from 3 to 60, outside the 60 frames"):
        Dur360BEVDataset(root, split="val", indices=[3, 60])


@pytest.fixture
def compose_real():
    """The real train config (compat and data options as shipped), pointed at a dataset root."""

    def _compose(dataset: Path, *overrides: str):
        paths = [f"paths.output_dir={dataset.parent / 'out'}", f"paths.log_dir={dataset.parent / 'logs'}"]
        return compose_config("train", [*paths, f"data.root={dataset}", "data.synthetic=null", *overrides])

    yield _compose
    GlobalHydra.instance().clear()


def test_compat_paper_validates_on_the_test_block_and_clean_apart_from_it(root: Path, compose_real) -> None:
    paper = instantiate(compose_real(root, "compat=paper").data)
    assert paper.val_source == "test_block"
    stems = paper.split_stems()
    assert stems["val"] == stems["test"] == [layout.stem(k) for k in range(42, 48)]
    assert len(stems["train"]) == 54
    clean = instantiate(compose_real(root).data)
    assert clean.val_source == "train_holdout" and clean.val_guard == 2  # conf/data/synthetic.yaml
    stems = clean.split_stems()
    assert not set(stems["val"]) & set(stems["test"]) and not set(stems["train"]) & set(stems["val"])
    # one quirk alone, as every compat switch
    alone = instantiate(compose_real(root, "compat.val_source=test_block").data)
    assert alone.split_stems()["val"] == stems["test"]


def test_a_bad_val_fraction_in_the_config_names_the_key(root: Path, compose_real) -> None:
    # the config names the data module, which refuses the value when built (hydra wraps its ValueError)
    with pytest.raises(InstantiationException, match=r"data\.val_fraction=0\.9: must be a fraction"):
        instantiate(compose_real(root, "data.val_fraction=0.9").data)


def test_a_train_holdout_run_records_its_split_counts_and_tests_on_the_held_out_block(
    compose_fast, tiny_dataset: Path, tmp_path: Path
) -> None:
    from bev360.eval import evaluate
    from bev360.train import train

    # the tiny set: 6 training frames, 2 held out; one 1-frame val block with a 1-frame guard either side
    carve = ["data.val_source=train_holdout", "data.val_fraction=0.2", "data.val_blocks=1"]
    carve += ["data.val_guard=1"]
    cfg = compose_fast(
        [*carve, "trainer.max_epochs=1", "trainer.limit_train_batches=1", "trainer.num_sanity_val_steps=0"]
    )
    assert cfg.callbacks.model_checkpoint.monitor == "val/iou_100"  # the best checkpoint is chosen on val
    _, objects = train(cfg)
    datamodule = objects["datamodule"]
    stems = datamodule.split_stems()
    assert not set(stems["val"]) & set(stems["test"])
    record = read_record(tmp_path / "run" / "metrics.json", legacy=False)
    assert record.val_source == "train_holdout"
    assert record.split_frames == {"train": 3, "val": 1, "test": 2} == datamodule.split_frames()
    # validated during fit, tested once at the end
    assert record.stage == "test" and record.val and record.test
    # eval of the tested checkpoint evaluates the same held-out block, not the run's val block
    metrics, evaluated = evaluate(
        compose_config(
            "eval",
            [
                f"ckpt_path={record.best_checkpoint}",
                f"paths.output_dir={tmp_path / 'eval'}",
                f"paths.log_dir={tmp_path / 'logs'}",
            ],
        )
    )
    assert evaluated["record"].split_frames == record.split_frames
    assert evaluated["record"].val_source == "train_holdout"
    for r in (100, 50, 20):
        assert metrics[f"test/iou_{r}"] == pytest.approx(record.test[f"iou_{r}"], abs=1e-7)


def test_records_keep_split_counts_and_older_records_read_without_them(tmp_path: Path) -> None:
    record = RunRecord(split_frames={"train": 380, "val": 43, "test": 48}, val_source="train_holdout")
    path = write_record(tmp_path / "metrics.json", record)
    assert read_record(path) == record
    older = RunRecord.from_dict({"schema_version": 1, "iou_100": 0.2, "stage": "test"})
    assert older.split_frames == {} and older.val_source is None


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ({"holdout": 3}, r"`split_frames` names splits \['holdout'\]"),
        ({"val": -1}, r"`split_frames.val` must be a frame count ≥ 0"),
        ({"val": 2.5}, r"`split_frames.val` must be an integer"),
        ([3, 1, 2], r"`split_frames` must be an object of split name → frame count"),
    ],
)
def test_a_bad_split_count_in_a_record_is_refused_naming_the_field(value: object, message: str) -> None:
    with pytest.raises(RecordError, match=message):
        RunRecord.from_dict({"schema_version": 1, "split_frames": value})
