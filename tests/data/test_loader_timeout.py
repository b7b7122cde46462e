"""``data.timeout``: a loader worker that hangs stops the run with an error naming the key; bad values are refused."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from torch.utils.data import Dataset

from bev360.data.datamodule import DataLoaderTimeoutError, Dur360BEVDataModule
from helpers.config import compose_config


class SlowFrames(Dataset):
    """Frames that each take ``delay`` seconds to load: a stuck read (network storage, a hung decoder)."""

    def __init__(self, n: int, delay: float) -> None:
        self.n, self.delay = n, delay

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict:
        time.sleep(self.delay)
        return {"image": torch.zeros(3, 4, 8), "stem": f"{index:010d}"}


def module(tmp_path: Path, **options) -> Dur360BEVDataModule:
    return Dur360BEVDataModule(tmp_path / "unused", batch_size=1, **options)


@pytest.mark.parametrize("train", [True, False])
def test_hung_worker_raises_an_error_naming_data_timeout(tmp_path: Path, train: bool) -> None:
    dm = module(tmp_path, num_workers=1, timeout=0.5)
    loader = dm._loader(SlowFrames(2, delay=30.0), train=train)  # the loader every stage gets
    start = time.monotonic()
    with pytest.raises(DataLoaderTimeoutError, match="no batch came from the DataLoader workers") as info:
        next(iter(loader))
    assert time.monotonic() - start < 20  # gave up at the limit, did not wait for the worker
    message = str(info.value)
    assert message.startswith("data.timeout=0.5: no batch came from the DataLoader workers within 0.5 s")
    assert "raise data.timeout" in message
    assert isinstance(info.value, RuntimeError)  # still what DataLoader raises, for code that catches that
    assert "timed out" in str(info.value.__cause__)  # torch's own error is kept as the cause


def test_slow_worker_within_the_limit_and_timeout_zero_wait(tmp_path: Path) -> None:
    for timeout in (10.0, 0.0):
        loader = module(tmp_path, num_workers=1, timeout=timeout)._loader(
            SlowFrames(2, delay=0.3), train=False
        )
        assert loader.timeout == timeout
        assert [b["stem"] for b in loader] == [["0000000000"], ["0000000001"]]


def test_without_workers_the_timeout_is_not_passed_on(tmp_path: Path) -> None:
    # DataLoader requires timeout=0 without worker processes: there is no worker to wait for.
    loader = module(tmp_path, num_workers=0, timeout=120)._loader(SlowFrames(1, delay=0.0), train=True)
    assert loader.timeout == 0
    assert len(list(loader)) == 1


@pytest.mark.parametrize("value", [-1, float("nan"), float("inf"), "10", True, None])
def test_bad_timeout_is_refused_naming_the_key(tmp_path: Path, value) -> None:
    with pytest.raises(ValueError, match=r"data\.timeout=.*must be a number of seconds >= 0"):
        module(tmp_path, timeout=value)


def test_timeout_is_a_config_key_with_a_default(tmp_path: Path) -> None:
    cfg = compose_config("train", [f"data.root={tmp_path}", "data.synthetic=null"])
    assert cfg.data.timeout == 120
    assert instantiate(cfg.data).timeout == 120.0
    cfg = compose_config("train", [f"data.root={tmp_path}", "data.timeout=-5"])
    with pytest.raises(InstantiationException, match=r"data\.timeout=-5"):
        instantiate(cfg.data)
