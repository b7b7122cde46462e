"""Typed configs: a value of the wrong type is refused before anything is built, naming its key and the type."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import pytest

from bev360.config import ConfigTypeError, check_config, check_types, compose_config
from bev360.data.datamodule import Dur360BEVDataModule
from bev360.lit_module import BEVLitModule
from helpers.config import fast_overrides

#: Every option of every group, each alone on the default train config (the product is tests/test_configs.py's).
GROUP_OPTIONS = sorted(
    f"{group.name}={option.stem}"
    for group in (Path(__file__).parents[1] / "conf").iterdir()
    if group.is_dir() and group.name not in ("hydra", "paths")
    for option in group.glob("*.yaml")
)


@pytest.fixture
def nothing_built(monkeypatch: pytest.MonkeyPatch) -> None:
    """Building the data module or the model fails the test: the check must come first."""
    for cls in (Dur360BEVDataModule, BEVLitModule):

        @functools.wraps(cls.__init__)  # the same signature and hints for the check to read
        def refuse(self: object, *args: object, **kwargs: object) -> None:
            raise AssertionError(f"{type(self).__name__} was built before the config was checked")

        monkeypatch.setattr(cls, "__init__", refuse)


@pytest.mark.parametrize(
    ("override", "line"),
    [
        ("data.batch_size='4'", "data.batch_size: expected int, got str '4'"),
        ("data.batch_size=2.5", "data.batch_size: expected int, got float 2.5"),
        ("model.loss.gamma=two", "model.loss.gamma: expected float, got str 'two'"),
    ],
)
def test_train_refuses_a_wrong_type_naming_the_key(
    compose_fast, nothing_built: None, tmp_path: Path, override: str, line: str
) -> None:
    from bev360.train import train

    cfg = compose_fast([override, "data.synthetic={frames: 2}", f"data.root={tmp_path / 'fresh'}"])
    with pytest.raises(ConfigTypeError, match=r"1 config value\(s\)") as err:
        train(cfg)
    assert str(err.value).startswith("the composed train config: 1 config value(s)")
    assert f"\n  {line}\n" in str(err.value)
    assert not (tmp_path / "fresh").exists()  # no data generated


def test_the_cli_names_the_key_and_exits_non_zero(tiny_dataset: Path, tmp_path: Path) -> None:
    overrides = fast_overrides(tiny_dataset, tmp_path / "run", tmp_path / "logs")
    proc = subprocess.run(
        [sys.executable, "-m", "bev360.train", *overrides, "model.loss.gamma=two", "logger=none"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "model.loss.gamma: expected float, got str 'two'" in proc.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_every_bad_key_is_listed_with_its_full_path(compose_fast) -> None:
    cfg = compose_fast(
        [
            "trainer=ddp",
            "trainer.plugins.0.enabled=yes",
            "model.optimizer.lr=fast",
            "data.image_size=[64,wide]",
            "+data.batchsize=3",
            "trainer.devices=true",
        ]
    )
    with pytest.raises(ConfigTypeError, match="data.batchsize: not a parameter") as err:
        check_config(cfg, source="test")
    assert [x.strip() for x in str(err.value).splitlines()[1:-1]] == [
        "data.image_size: expected Sequence[int] | None, got list [64, 'wide']",
        "data.batchsize: not a parameter of bev360.data.Dur360BEVDataModule; did you mean data.batch_size?",
        "model.optimizer.lr: expected float | Tensor, got str 'fast'",
        "model.scheduler.max_lr: expected float | list[float], got str 'fast'",  # ${model.optimizer.lr}
        "trainer.devices: expected Union[list[int], str, int], got bool True",
        "trainer.plugins[0].enabled: expected bool, got str 'yes'",
    ]


def test_config_data_fits_as_config_data() -> None:
    """A YAML list fits a tuple, an int fits a float, a string fits a Path; a bool is no int, 2.0 no int."""
    grid = {"_target_": "bev360.geometry.BEVGrid", "rows": 40, "resolution": 1, "heights": [1, 2.5]}
    camera = {"_target_": "bev360.geometry.DualFisheyeCamera", "image_size": [64, 128]}
    check_types({"grid": grid, "camera": camera}, source="test")
    data = {"_target_": "bev360.data.Dur360BEVDataModule", "root": "data/x", "image_size": [64, 128]}
    check_types({"data": data}, source="test")
    for value, got in ((True, "got bool True"), (2.0, "got float 2.0")):
        with pytest.raises(ConfigTypeError, match=rf"grid\.rows: expected int, {got}"):
            check_types({"grid": {**grid, "rows": value}}, source="test")


def test_a_nested_partial_target_is_checked_on_its_own_not_against_the_parent_hint(compose_fast) -> None:
    # model.sampler is a _partial_ DenseSampler node given to BEVLitModule's `sampler: Callable` parameter
    cfg = compose_fast(["model.sampler.bev_flips=no", "model.lattice_stride=1"])
    with pytest.raises(ConfigTypeError, match="model.sampler.bev_flips: expected bool") as err:
        check_config(cfg, source="test")
    assert [x.strip() for x in str(err.value).splitlines()[1:-1]] == [
        "model.sampler.bev_flips: expected bool, got str 'no'"
    ]


@pytest.mark.parametrize("option", GROUP_OPTIONS)
def test_every_shipped_option_validates(option: str, tmp_path: Path) -> None:
    cfg = compose_config("train", [option], run_dir=tmp_path / "run")
    check_config(cfg, source=option)
