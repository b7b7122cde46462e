"""bench: figures of run_bench and the CLI that composes conf/train.yaml."""

from __future__ import annotations

import functools
import json
import math
import time
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException

from bev360.bench import bench, format_table, run_bench
from bev360.config import compose_config
from bev360.geometry import BEVGrid
from bev360.models import Backbone, BEVNet, DenseSampler

SMALL = BEVGrid(rows=40, cols=40, resolution=2.5)


def _net() -> BEVNet:
    torch.manual_seed(0)
    return BEVNet(Backbone("resnet18"), functools.partial(DenseSampler), grid=SMALL)


def test_run_bench_counts_without_timing() -> None:
    net = _net()
    res = run_bench(net, image_size=(32, 64), batch=1, device="cpu", timing=False)
    assert {"params", "params_m", "gmacs", "params_parts", "params_paper_counted", "gmacs_parts"} <= set(res)
    assert res["params"] == sum(p.numel() for p in net.parameters())
    assert res["params_m"] == pytest.approx(res["params"] / 1e6)
    assert res["params_paper_counted"] == res["params"] + 3  # the learned loss weights
    assert res["timing"] is None
    # Neck MACs are known in closed form: two 3×3 convs and a 1×1 on the 4 × 8 stride-8 map.
    hw = 4 * 8
    neck_macs = hw * 9 * ((128 + 256) * 512 + 512 * 512) + hw * 512 * 128
    assert res["gmacs_parts"]["neck"] == pytest.approx(neck_macs / 1e9)
    assert sum(res["gmacs_parts"].values()) == pytest.approx(res["gmacs"])
    json.dumps(res)  # serialisable


class FakeClock:
    """``time.perf_counter`` for bench: each call moves the clock on by the next of ``steps`` seconds."""

    def __init__(self, steps: list[float]) -> None:
        self.steps = list(steps)
        self.now = 100.0

    def perf_counter(self) -> float:
        self.now += self.steps.pop(0)
        return self.now

    def sleep(self, seconds: float) -> None:  # the RSS sampler's thread polls with real sleeps
        time.sleep(seconds)


def _timed(durations: list[float], warmup: int = 0) -> list[float]:
    """Clock steps of one bench timing loop whose timed calls take ``durations``: a warmup call reads the clock
    once (its start), each timed call twice (start, a gap of 1 s after the previous reading; end)."""
    steps = [1.0] * warmup
    for d in durations:
        steps += [1.0, d]
    return steps


def _phase(scale: float) -> list[float]:
    """One timing loop at warmup=1, repeats=3: calls of 10, 30 and 20 ms, all × ``scale``."""
    return _timed([0.010 * scale, 0.030 * scale, 0.020 * scale], warmup=1)


def test_run_bench_figures_are_the_median_iqr_and_rate_of_the_timed_calls(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Per precision: latency (batch 1), throughput (batch 2) and the training step, each timed warmup + 3 times;
    the clock is injected, so every figure is known: median 20 ms × scale, IQR 10 ms × scale, 2 / median."""
    import bev360.bench as bench_module

    clock = FakeClock([d for scale in (1, 2, 3, 4, 5, 6) for d in _phase(scale)])
    monkeypatch.setattr(bench_module, "time", clock)
    res = run_bench(_net(), image_size=(32, 64), batch=2, device="cpu", repeats=3, warmup=1, timing=True)
    assert clock.steps == []  # every phase was timed warmup + repeats times, and nothing else
    assert set(res["timing"]) == {"fp32", "bf16"}
    for precision, first in (("fp32", 1), ("bf16", 4)):  # scales: latency, throughput, training step
        t = res["timing"][precision]
        assert t["latency_ms_median"] == pytest.approx(20.0 * first)
        assert t["latency_ms_iqr"] == pytest.approx(10.0 * first)  # quartiles 15 and 25 ms of 10, 20, 30
        assert t["throughput_img_s"] == pytest.approx(2 / (0.020 * (first + 1)))
        assert t["train_step_s_median"] == pytest.approx(0.020 * (first + 2))
        assert t["peak_mem_infer_mb"] >= 0 and t["peak_mem_train_mb"] >= 0
    assert res["memory_method"] == "cpu_peak_rss_sampled"
    table = format_table(res)
    assert "bf16" in table and "80.0" in table  # bf16's latency in ms


@pytest.mark.slow
def test_run_bench_with_the_real_clock_gives_finite_consistent_figures() -> None:
    res = run_bench(_net(), image_size=(32, 64), batch=2, device="cpu", repeats=2, warmup=0, timing=True)
    keys = {
        "latency_ms_median",
        "latency_ms_iqr",
        "throughput_img_s",
        "train_step_s_median",
        "peak_mem_infer_mb",
        "peak_mem_train_mb",
    }
    for t in res["timing"].values():
        assert set(t) == keys and all(math.isfinite(t[k]) for k in keys)
        assert t["latency_ms_median"] > 0 and t["latency_ms_iqr"] >= 0 and t["train_step_s_median"] > 0
        assert t["throughput_img_s"] > 0


def test_training_step_is_timed_on_the_output_grid_of_a_coarser_lattice(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import bev360.bench as bench_module

    torch.manual_seed(0)
    coarse = BEVGrid(rows=20, cols=20, resolution=5.0, heights=(-0.875, 1.625))
    net = BEVNet(Backbone("resnet18"), functools.partial(DenseSampler), grid=coarse, out_grid=SMALL)
    clock = FakeClock(_timed([0.5, 0.5, 0.25]))  # latency, throughput, training step at repeats=1
    monkeypatch.setattr(bench_module, "time", clock)
    res = run_bench(net, image_size=(32, 64), batch=1, device="cpu", precisions=["bf16"], repeats=1, warmup=0)
    assert res["grid"] == [40, 40] and res["lattice"] == [20, 20]
    assert res["timing"]["bf16"]["train_step_s_median"] == pytest.approx(0.25) and clock.steps == []


def test_onnxruntime_row_beside_torch() -> None:
    """The onnxruntime runtime exports the deployed net and times it on the CPU; the table shows its row."""
    net = _net()
    res = run_bench(
        net, image_size=(32, 64), batch=2, device="cpu", repeats=1, warmup=0, runtimes=["onnxruntime"]
    )
    assert set(res["timing"]) == {"onnxruntime"} and res["runtimes"] == ["onnxruntime"]
    ort = res["timing"]["onnxruntime"]
    assert ort["latency_ms_median"] > 0 and ort["throughput_img_s"] > 0 and ort["peak_mem_infer_mb"] >= 0
    assert ort["train_step_s_median"] is None and ort["peak_mem_train_mb"] is None
    assert ort["threads"] == torch.get_num_threads() and ort["onnx_mb"] > 0
    assert 0 <= ort["seg_max_abs_diff_vs_torch_fp32"] <= 1e-3
    table = format_table(res)
    row = next(line for line in table.splitlines() if line.startswith("ort fp32 "))
    assert row.split()[-1] == "–" and "onnxruntime CPUExecutionProvider" in table
    json.dumps(res)  # serialisable
    assert net.training is False  # the bench's own net is left as it was (eval), the export used a copy


def test_bench_options_are_validated() -> None:
    cfg = compose_config("bench", ["experiment=quickstart", "bench.timing=false", "bench.precisions=[bf16]"])
    assert cfg.bench.timing is False and list(cfg.bench.precisions) == ["bf16"] and cfg.bench.repeats == 5
    assert list(cfg.bench.runtimes) == ["torch", "onnxruntime"]
    with pytest.raises(ValueError, match=r"bench.runtimes \['tensorrt'\]: use a non-empty subset"):
        run_bench(_net(), image_size=(32, 64), runtimes=["tensorrt"], timing=False)
    with pytest.raises(ValueError, match=r"bench.runtimes \[\]"):
        run_bench(_net(), image_size=(32, 64), runtimes=[], timing=False)
    # a misspelt option is refused at composition, naming the key
    with pytest.raises(ConfigCompositionException, match=r"bench\.repeat"):
        compose_config("bench", ["bench.repeat=3"])
    with pytest.raises(ValueError, match="precisions"):
        run_bench(_net(), image_size=(32, 64), precisions=["fp16"], timing=False)
    with pytest.raises(ValueError, match="divisible by 16"):
        run_bench(_net(), image_size=(30, 64), timing=False)


def test_cli_composes_train_config_and_writes_json(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    cfg = compose_config(
        "bench",
        [
            "experiment=quickstart",
            "grid.rows=40",
            "grid.cols=40",
            "grid.resolution=2.5",
            "bench.image_size=[32,64]",
            "bench.timing=false",
            f"bench.out={out}",
        ],
        run_dir=tmp_path / "run",
    )
    bench(cfg)
    res = json.loads(out.read_text())
    assert res["backbone"] == "resnet18" and res["sampler"] == "DenseSampler"
    # the quickstart's sampler lattice is the grid coarsened ×2
    assert res["grid"] == [40, 40] and res["lattice"] == [20, 20] and res["image_size"] == [32, 64]
    assert res["params"] == sum(res["params_parts"].values())
    assert res["gmacs"] > 0
    assert {"cpu", "git_rev", "date"} <= res.keys()  # every bench JSON names its CPU, commit and date
    assert "GMACs" in capsys.readouterr().out


def test_bench_json_records_the_cpu_commit_and_date(monkeypatch, tmp_path: Path) -> None:
    import re
    import subprocess

    from bev360 import bench as bench_module

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse avx2 avx512f\n")
    real_path = bench_module.Path
    monkeypatch.setattr(
        bench_module,
        "Path",
        lambda p, *a: real_path(cpuinfo) if str(p) == "/proc/cpuinfo" else real_path(p, *a),
    )
    record = bench_module.provenance()
    assert record["cpu"] == "Test CPU 9000, avx512f"
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", record["date"])
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert record["git_rev"] is None or record["git_rev"].removesuffix("-dirty") == head
