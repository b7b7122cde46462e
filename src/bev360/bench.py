"""Cost of a model configuration: parameters, GMACs, latency, throughput, training-step time, peak memory.

Usage::

    python -m bev360.bench experiment=paper_dense_rn101 [bench.out=F.json] [bench.timing=false] \
        [bench.batch=B] [bench.device=cpu|cuda] [bench.precisions=[fp32,bf16]] [bench.repeats=N] \
        [bench.image_size=[H,W]] [bench.keep_pretrained=true] [bench.runtimes=[torch,onnxruntime]] \
        [any other train.yaml override]

A Hydra app on ``conf/bench.yaml``, which composes ``conf/train.yaml`` and adds the ``bench`` options (``--help``
lists them). Figures are measurements, not pass/fail checks.

Runtimes: ``torch`` times the network at each of ``bench.precisions`` on ``bench.device``; ``onnxruntime`` exports
the deployed network (evaluation mode, random flips off) to a temporary ONNX file with the exporter of
``bev360.export`` and times it in onnxruntime on the CPU (``CPUExecutionProvider``, fp32, as many intra-op threads
as torch uses), beside the largest |Δ| of its ``seg`` logits against torch fp32 on the timed batch.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import statistics
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode

from bev360.cli import hydra_command
from bev360.config import CONFIG_DIR, check_config
from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.metrics import count_parameters
from bev360.models.net import BEVNet, build_net
from bev360.runs import user_errors

PRECISIONS = ("fp32", "bf16")
RUNTIMES = ("torch", "onnxruntime")
#: Key of the onnxruntime figures in ``result["timing"]`` (beside the torch precisions).
ORT_KEY = "onnxruntime"
PART_NAMES = ("backbone", "neck", "sampler")


def run_bench(
    cfg_model: Any,
    grid: BEVGrid | None = None,
    camera: DualFisheyeCamera | None = None,
    image_size: Sequence[int] = (640, 1280),
    batch: int = 2,
    device: str | torch.device | None = None,
    precisions: Sequence[str] = PRECISIONS,
    repeats: int = 5,
    timing: bool = True,
    warmup: int = 1,
    runtimes: Sequence[str] = ("torch",),
) -> dict[str, Any]:
    """Benchmark the net of a Hydra ``model`` node (or a ready BEVNet) and return the figures as a dict.

    ``runtimes``: ``torch`` (each of ``precisions`` on ``device``) and/or ``onnxruntime`` (an fp32 ONNX export run
    on the CPU); their figures share ``result["timing"]``, keyed by precision and ``"onnxruntime"``.
    """
    h, w = int(image_size[0]), int(image_size[1])
    if h % 16 or w % 16:
        raise ValueError(f"bench image_size must be divisible by 16, got {(h, w)}")
    if batch < 1 or repeats < 1 or warmup < 0:
        raise ValueError(f"bench needs batch ≥ 1, repeats ≥ 1, warmup ≥ 0; got {batch}, {repeats}, {warmup}")
    bad = [p for p in precisions if p not in PRECISIONS]
    if bad:
        raise ValueError(f"bench.precisions {bad} unknown; use a subset of {list(PRECISIONS)}")
    bad = [r for r in runtimes if r not in RUNTIMES]
    if bad or not runtimes:
        raise ValueError(f"bench.runtimes {list(runtimes)}: use a non-empty subset of {list(RUNTIMES)}")
    dev = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("bench.device=cuda but no CUDA device is available; use bench.device=cpu")
    torch.manual_seed(0)
    net = cfg_model if isinstance(cfg_model, BEVNet) else build_net(cfg_model, grid, camera)
    loss_fn = _make_loss(cfg_model)
    net.to(dev)
    if loss_fn is not None:
        loss_fn.to(dev)
    # outputs (and so the loss's targets) live on the output grid; the sampler may work on a coarser lattice
    rows, cols = net.out_grid.rows, net.out_grid.cols

    parts = net.param_breakdown()
    total = count_parameters(net)
    loss_params = 0 if loss_fn is None else count_parameters(loss_fn)
    result: dict[str, Any] = {
        "device": _device_name(dev),
        "image_size": [h, w],
        "grid": [rows, cols],
        "lattice": [net.grid.rows, net.grid.cols],
        "batch": batch,
        "params": total,
        "params_m": total / 1e6,
        "params_parts": parts,
        # The reference's printed counts include the 3 learned loss weights
        # (docs/reference.md#parameter-counts).
        "params_paper_counted": total + loss_params,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    image1 = torch.rand(1, 3, h, w, device=dev)
    result["gmacs"], result["gmacs_parts"] = count_gmacs(net, image1)
    if not timing:
        result["timing"] = None
        return result

    # CPU: growth of the sampled RSS above its level before each call; pages the allocator kept from an
    # earlier phase (e.g. the fp32 pass) are reused without growth, so later figures can read low.
    result["memory_method"] = "cuda_max_memory_allocated" if dev.type == "cuda" else "cpu_peak_rss_sampled"
    image_b = torch.rand(batch, 3, h, w, device=dev)
    targets = _random_targets(batch, rows, cols, dev)
    timings: dict[str, Any] = {}
    if "torch" in runtimes:
        for precision in precisions:
            timings[precision] = _time_precision(
                net, loss_fn, image1, image_b, targets, dev, precision, repeats, warmup
            )
    net.eval()
    if "onnxruntime" in runtimes:
        timings[ORT_KEY] = _time_onnxruntime(net, image1.cpu(), image_b.cpu(), repeats, warmup)
    result["timing"] = timings
    result["runtimes"] = list(runtimes)
    return result


def _time_onnxruntime(
    net: BEVNet, image1: Tensor, image_b: Tensor, repeats: int, warmup: int
) -> dict[str, Any]:
    """Export a deployed CPU copy of ``net`` to a temporary ONNX file; latency, throughput, memory in onnxruntime."""
    import copy
    import tempfile

    from bev360.export import onnx_runner, reference_outputs, save_onnx

    cpu_net = copy.deepcopy(net).float().cpu().deploy()
    threads = torch.get_num_threads()
    cpu = torch.device("cpu")
    with tempfile.TemporaryDirectory(prefix="bev360-bench-") as tmp:
        t0 = time.perf_counter()
        path = save_onnx(cpu_net, image1.shape[-2:], Path(tmp) / "bench.onnx")
        export_s = time.perf_counter() - t0
        run = onnx_runner(path, threads=threads)
        delta = float(
            (torch.from_numpy(run(image_b)[0]) - reference_outputs(cpu_net, image_b)[0]).abs().max()
        )
        lat, mem_infer = measure_peak(
            cpu, lambda: _times(lambda: run(image1), cpu, contextlib.nullcontext, repeats, warmup)
        )
        thr = _times(lambda: run(image_b), cpu, contextlib.nullcontext, repeats, warmup)
        size = path.stat().st_size
    return {
        "latency_ms_median": 1e3 * statistics.median(lat),
        "latency_ms_iqr": 1e3 * _iqr(lat),
        "throughput_img_s": image_b.shape[0] / statistics.median(thr),
        "train_step_s_median": None,
        "peak_mem_infer_mb": mem_infer / 2**20,
        "peak_mem_train_mb": None,
        "device": "cpu",
        "precision": "fp32",
        "threads": threads,
        "onnx_mb": size / 2**20,
        "export_s": export_s,
        "seg_max_abs_diff_vs_torch_fp32": delta,
    }


def _time_precision(
    net: BEVNet,
    loss_fn: nn.Module | None,
    image1: Tensor,
    image_b: Tensor,
    targets: dict[str, Tensor],
    dev: torch.device,
    precision: str,
    repeats: int,
    warmup: int,
) -> dict[str, float]:
    """Latency (batch 1), throughput (batch B), training-step time and peak memory at one precision."""
    ctx = _precision(precision, dev)
    net.eval()
    with torch.no_grad():
        lat, mem_infer = measure_peak(dev, lambda: _times(lambda: net(image1), dev, ctx, repeats, warmup))
        thr = _times(lambda: net(image_b), dev, ctx, repeats, warmup)
    step_times, mem_train = measure_peak(
        dev, lambda: _train_step_times(net, loss_fn, image_b, targets, dev, ctx, repeats, warmup)
    )
    return {
        "latency_ms_median": 1e3 * statistics.median(lat),
        "latency_ms_iqr": 1e3 * _iqr(lat),
        "throughput_img_s": image_b.shape[0] / statistics.median(thr),
        "train_step_s_median": statistics.median(step_times),
        "peak_mem_infer_mb": mem_infer / 2**20,
        "peak_mem_train_mb": mem_train / 2**20,
    }


def count_gmacs(net: BEVNet, image: Tensor) -> tuple[float, dict[str, float]]:
    """Forward GMACs per sample (FLOPs / 2 from FlopCounterMode), total and per part."""
    net.eval()
    counter = FlopCounterMode(display=False, depth=2)
    with torch.no_grad(), counter:
        net(image)
    n = image.shape[0]
    counts = counter.get_flop_counts()
    parts = {}
    for part in PART_NAMES:
        key = next((k for k in counts if k.endswith(f".{part}")), None)
        parts[part] = sum(counts[key].values()) / 2e9 / n if key else 0.0
    return counter.get_total_flops() / 2e9 / n, parts


def measure_peak(device: torch.device, fn: Callable[[], Any]) -> tuple[Any, int]:
    """Run ``fn`` and return (its result, peak extra memory in bytes above the level before the call)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        out = fn()
        torch.cuda.synchronize(device)
        return out, torch.cuda.max_memory_allocated(device) - base
    with _RSSSampler() as sampler:
        out = fn()
    return out, sampler.peak - sampler.base


class _RSSSampler:
    """Polls the process's resident set size in a thread; ru_maxrss alone only reports the lifetime peak."""

    def __init__(self, interval_s: float = 0.002) -> None:
        self.interval_s = interval_s
        self.base = self.peak = _rss_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.interval_s)

    def __enter__(self) -> _RSSSampler:
        self.base = self.peak = _rss_bytes()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: fall back to the lifetime peak (KiB on Linux/BSD, bytes on macOS)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return rss if sys.platform == "darwin" else rss * 1024


def _times(
    fn: Callable[[], Any], device: torch.device, ctx: Callable[[], Any], repeats: int, warmup: int
) -> list[float]:
    out = []
    for i in range(warmup + repeats):
        _sync(device)
        t0 = time.perf_counter()
        with ctx():
            fn()
        _sync(device)
        if i >= warmup:
            out.append(time.perf_counter() - t0)
    return out


def _train_step_times(
    net: BEVNet,
    loss_fn: nn.Module | None,
    image: Tensor,
    targets: dict[str, Tensor],
    device: torch.device,
    ctx: Callable[[], Any],
    repeats: int,
    warmup: int,
) -> list[float]:
    params = list(net.parameters()) + ([] if loss_fn is None else list(loss_fn.parameters()))
    opt = torch.optim.AdamW(params, lr=5e-5, weight_decay=1e-7)
    net.train()

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with ctx():
            out = net(image)
            if loss_fn is not None:
                loss = loss_fn(out, targets)["loss"]
            else:
                loss = sum(out[k].float().mean() for k in ("seg", "center", "offset"))
        loss.backward()
        opt.step()

    try:
        return _times(step, device, contextlib.nullcontext, repeats, warmup)
    finally:
        opt.zero_grad(set_to_none=True)
        net.eval()


def _precision(name: str, device: torch.device) -> Callable[[], Any]:
    if name == "bf16":
        return lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _iqr(values: Sequence[float]) -> float:
    if len(values) < 2:
        return 0.0
    q = statistics.quantiles(values, n=4, method="inclusive")
    return q[2] - q[0]


def _random_targets(batch: int, rows: int, cols: int, device: torch.device) -> dict[str, Tensor]:
    seg = (torch.rand(batch, 1, rows, cols, device=device) < 0.05).float()
    return {
        "bev_seg": seg,
        "center": torch.rand(batch, 1, rows, cols, device=device) * seg,
        "offset": torch.randn(batch, 2, rows, cols, device=device) * seg,
    }


def _make_loss(cfg_model: Any) -> nn.Module | None:
    """BEVLoss from ``model.loss`` when configured, else the default BEVLoss; None if losses are unavailable."""
    try:
        from bev360.losses import BEVLoss
    except ImportError:
        return None
    loss_cfg = None if isinstance(cfg_model, nn.Module) else _get(cfg_model, "loss")
    if loss_cfg is None:
        return BEVLoss()
    from hydra.utils import instantiate

    return instantiate(loss_cfg)


def _get(cfg: Any, key: str) -> Any:
    return cfg.get(key) if hasattr(cfg, "get") else getattr(cfg, key, None)


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda:{torch.cuda.get_device_name(device)}"
    return f"cpu ({os.cpu_count()} cores visible, {torch.get_num_threads()} threads)"


# ---------------------------------------------------------------------------------------------- CLI
def bench_from_config(cfg: Any) -> dict[str, Any]:
    """Run the benchmark for a composed ``conf/bench.yaml`` (a train config plus its ``bench`` options)."""
    from hydra.utils import instantiate
    from omegaconf import open_dict

    opts = cfg.get("bench")
    if opts is None:
        raise KeyError(
            "bench_from_config needs the `bench` options: compose conf/bench.yaml, not conf/train.yaml"
        )
    # Before anything is built: every _target_ registered, every value of its declared type.
    check_config(cfg, source="the composed bench config")
    if not opts["keep_pretrained"] and cfg.model.backbone.get("pretrained") is not None:
        # Cost does not depend on the weights; never download or read a checkpoint just to time a net.
        with open_dict(cfg):
            cfg.model.backbone.pretrained = None
    grid = instantiate(cfg.grid)
    camera = instantiate(cfg.camera)
    image_size = opts["image_size"] or _config_image_size(cfg, camera)
    result = run_bench(
        cfg.model,
        grid,
        camera,
        image_size=image_size,
        batch=int(opts["batch"]),
        device=opts["device"],
        precisions=list(opts["precisions"]),
        repeats=int(opts["repeats"]),
        timing=bool(opts["timing"]),
        warmup=int(opts["warmup"]),
        runtimes=list(opts["runtimes"]),
    )
    result["backbone"] = cfg.model.backbone.get("name")
    sampler_target = str(cfg.model.sampler.get("_target_", ""))
    result["sampler"] = sampler_target.rsplit(".", 1)[-1]
    result["compat"] = cfg.get("compat", {}).get("name") if cfg.get("compat") is not None else None
    result.update(provenance())
    return result


def cpu_model() -> str:
    """The CPU's model name and its widest vector extension (``AMD EPYC, avx2``), from /proc/cpuinfo where there is one."""
    import platform

    name: str = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    widest = next((f for f in ("amx_tile", "avx512_bf16", "avx512f", "avx2") if f in flags), None)
    return f"{name}, {widest}" if widest else name


def provenance() -> dict[str, Any]:
    """Where a figure comes from: CPU model, commit and UTC date, recorded in every bench JSON file."""
    from datetime import datetime, timezone

    from bev360.runs import git_revision

    return {
        "cpu": cpu_model(),
        "git_rev": git_revision(Path(__file__).resolve().parent),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def _config_image_size(cfg: Any, camera: DualFisheyeCamera) -> list[int]:
    data = cfg.get("data")
    size = data.get("image_size") if data is not None else None
    return list(size) if size is not None else list(camera.image_size)


def format_table(result: dict[str, Any]) -> str:
    """Plain-text summary of a benchmark result."""
    lines = [
        f"device {result['device']}  image {result['image_size'][0]}×{result['image_size'][1]}  "
        f"grid {result['grid'][0]}×{result['grid'][1]}",
        f"params {result['params']:,} ({result['params_m']:.3f} M; paper-counted {result['params_paper_counted']:,})",
        "  " + "  ".join(f"{k} {v:,}" for k, v in result["params_parts"].items()),
        f"GMACs/sample {result['gmacs']:.2f}  ("
        + ", ".join(f"{k} {v:.2f}" for k, v in result["gmacs_parts"].items())
        + ")",
    ]
    if result.get("timing"):
        lines.append(
            f"{'precision':<10}{'lat b1 ms':>12}{'IQR ms':>10}{'img/s b' + str(result['batch']):>12}"
            f"{'train s':>10}{'mem inf MB':>12}{'mem trn MB':>12}"
        )
        for name, t in result["timing"].items():
            label = "ort fp32" if name == ORT_KEY else name
            lines.append(
                f"{label:<10}{t['latency_ms_median']:>12.1f}{t['latency_ms_iqr']:>10.1f}"
                f"{t['throughput_img_s']:>12.2f}{_cell(t['train_step_s_median'], 10, '.2f')}"
                f"{t['peak_mem_infer_mb']:>12.0f}{_cell(t['peak_mem_train_mb'], 12, '.0f')}"
            )
        lines.append(f"memory: {result['memory_method']}")
        ort = result["timing"].get(ORT_KEY)
        if ort:
            lines.append(
                f"ort fp32: onnxruntime CPUExecutionProvider, {ort['threads']} threads, inference only; "
                f"ONNX {ort['onnx_mb']:.1f} MB exported in {ort['export_s']:.1f} s; "
                f"seg max |Δ| vs torch fp32 {ort['seg_max_abs_diff_vs_torch_fp32']:.1e}"
            )
    return "\n".join(lines)


def _cell(value: float | None, width: int, spec: str) -> str:
    return f"{'–':>{width}}" if value is None else f"{value:>{width}{spec}}"


def bench(cfg: Any) -> dict[str, Any]:
    """Benchmark a composed ``conf/bench.yaml``: print the table and write ``bench.out`` when set."""
    from hydra.core.hydra_config import HydraConfig

    result = bench_from_config(cfg)
    if HydraConfig.initialized():
        result["overrides"] = list(HydraConfig.get().overrides.task)
    print(format_table(result))
    out_path = cfg.bench.get("out")
    if out_path:
        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))
        print(f"wrote {out}")
    return result


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="bench")
def main(cfg: DictConfig) -> None:
    """Hydra entry point: ``python -m bev360.bench experiment=NAME bench.*=...``; bad input is one line, exit 2."""
    with user_errors():
        bench(cfg)


if __name__ == "__main__":
    hydra_command(main, "bench")
