"""The CPU experiments train in bf16-mixed only where bf16 is fast: ``${bev360.fast_precision:}``."""

from __future__ import annotations

import logging
import platform
from pathlib import Path

import pytest
import torch

from bev360 import config
from bev360.config import compose_config, fast_precision


@pytest.fixture
def bf16_fast(monkeypatch: pytest.MonkeyPatch):
    """Pretend the CPU has (True) or lacks (False) oneDNN's bf16 path."""

    def set_fast(value: bool) -> None:
        monkeypatch.setattr(config, "cpu_has_fast_bf16", lambda: value)

    return set_fast


def test_a_cpu_without_native_bf16_trains_in_fp32_and_says_why(bf16_fast, caplog) -> None:
    bf16_fast(False)
    with caplog.at_level(logging.WARNING, logger="bev360.config"):
        assert fast_precision("cpu") == "32-true"
    assert "no native bf16" in caplog.text and "trainer.precision=bf16-mixed" in caplog.text


def test_a_cpu_with_native_bf16_and_any_gpu_train_in_bf16(bf16_fast, caplog) -> None:
    bf16_fast(True)
    with caplog.at_level(logging.WARNING, logger="bev360.config"):
        assert fast_precision("cpu") == "bf16-mixed"
    assert caplog.text == ""
    bf16_fast(False)
    assert fast_precision("gpu") == "bf16-mixed"
    assert fast_precision("cuda") == "bf16-mixed"


def test_auto_accelerator_follows_cuda_availability(bf16_fast, monkeypatch) -> None:
    bf16_fast(False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert fast_precision("auto") == "32-true"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert fast_precision("auto") == "bf16-mixed"


@pytest.mark.parametrize("experiment", ["quickstart", "lidar_teacher", "distill"])
def test_cpu_experiments_resolve_their_precision_from_the_cpu(bf16_fast, experiment: str) -> None:
    bf16_fast(False)
    assert compose_config("train", [f"experiment={experiment}"]).trainer.precision == "32-true"
    bf16_fast(True)
    assert compose_config("train", [f"experiment={experiment}"]).trainer.precision == "bf16-mixed"
    # a GPU trainer keeps bf16 whatever the CPU; an explicit precision replaces the resolver
    bf16_fast(False)
    assert (
        compose_config("train", [f"experiment={experiment}", "trainer=gpu"]).trainer.precision == "bf16-mixed"
    )
    forced = compose_config("train", [f"experiment={experiment}", "trainer.precision=bf16-mixed"])
    assert forced.trainer.precision == "bf16-mixed"


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"),
    reason="reads x86 /proc/cpuinfo",
)
def test_the_probe_agrees_with_the_cpu_flags() -> None:
    flags: set[str] = set()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    # oneDNN's bf16 path needs AVX-512 BW, VL and DQ (AMX machines have them too)
    expected = {"avx512bw", "avx512vl", "avx512dq"} <= flags
    config.cpu_has_fast_bf16.cache_clear()
    assert config.cpu_has_fast_bf16() is expected


def test_a_torch_without_the_onednn_probe_falls_back_to_the_avx512_flag(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def missing() -> bool:
        raise AttributeError("no such op")

    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", missing)
    monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: True)
    config.cpu_has_fast_bf16.cache_clear()
    try:
        assert config.cpu_has_fast_bf16() is True
        monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: False)
        config.cpu_has_fast_bf16.cache_clear()
        assert config.cpu_has_fast_bf16() is False
    finally:
        config.cpu_has_fast_bf16.cache_clear()
