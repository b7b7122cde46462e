"""One-command check of a CUDA machine: ``python -m bev360.gpu_check [--out DIR]`` (``make gpu-check``).

On one CUDA device, within a time budget (8 minutes by default), it runs:

1. ``debug=smoke`` training (train, validate, test) of the dense and the coarse/fine sampler in bf16-mixed
   (``trainer=gpu``), and one fp32 ``deterministic=true`` run (warn-only determinism on CUDA);
2. ``bench`` of both paper presets (``paper_dense_rn101``, ``paper_coarse_fine_enb4``) at batch 1 and 6 in fp32
   and bf16: latency at batch 1, images/s at the batch, training-step time and peak memory;
3. eval parity against CPU: the smoke checkpoints of step 1 on a few held-out frames, fp32 on CPU and on the GPU
   (and bf16 autocast on the GPU): max |Δ| of the logits, and the IoUs computed from each side.

Each run is a subprocess (its log under ``DIR/logs``); the figures go to ``DIR/gpu_check.json`` and a table is
printed. Without CUDA it says so and exits with status 2, running nothing; a failed step gives status 1.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

#: Wall-clock budget of the whole check, in seconds.
DEFAULT_BUDGET_S = 480.0
#: The paper presets timed by ``bench``, and the batches and precisions they are timed at.
BENCH_EXPERIMENTS = ("paper_dense_rn101", "paper_coarse_fine_enb4")
BENCH_BATCHES = (1, 6)
BENCH_PRECISIONS = ("fp32", "bf16")
#: Frames of the synthetic set the smoke runs train on (its held-out quarter serves validation, test, parity).
DATA_FRAMES = 16
#: fp32 parity: the largest |Δ| of the logits allowed, as a fraction of the largest logit (TF32 convolutions).
PARITY_FP32_RTOL = 1e-2
#: fp32 parity: the least IoU of the device's predicted cells against the CPU's, at every range.
PARITY_MIN_AGREEMENT = 0.99
PARITY_FRAMES = 4
EXIT_NO_CUDA = 2
EXIT_FAILED = 1


@dataclass
class Step:
    """One subprocess of the check: a name, its argv, where its log goes and what it leaves behind."""

    name: str
    kind: str  # "train" or "bench"
    argv: list[str]
    log: Path
    out: Path  # the run dir (train) or the JSON file (bench)
    info: dict[str, Any] = field(default_factory=dict)


def cuda_refusal() -> str | None:
    """Why the check cannot run here (no CUDA device), or None when it can."""
    if torch.cuda.is_available():
        return None
    built = torch.version.cuda
    return (
        "bev360.gpu_check needs a CUDA device, and torch "
        f"{torch.__version__} ({'built for CUDA ' + built if built else 'a CPU-only build'}) sees none: "
        "torch.cuda.is_available() is False. Nothing was run; start it on a machine with an NVIDIA GPU."
    )


def plan(out: Path, python: str = sys.executable) -> list[Step]:
    """The subprocesses of the check, in order: three smoke trainings, then four bench runs."""
    data = out / "data"
    base = [
        "debug=smoke",
        "trainer=gpu",
        f"data.root={data}",
        "data.synthetic=null",
        "logger=csv",
        f"paths.log_dir={out / 'logs'}",
    ]
    trains = [
        ("smoke_dense_bf16", ["sampler=dense", "trainer.precision=bf16-mixed"]),
        ("smoke_coarse_fine_bf16", ["sampler=coarse_fine", "trainer.precision=bf16-mixed"]),
        (
            "smoke_dense_fp32_deterministic",
            ["sampler=dense", "trainer.precision=32-true", "deterministic=true"],
        ),
    ]
    steps = []
    for name, extra in trains:
        run = out / "runs" / name
        argv = [python, "-m", "bev360.train", *base, *extra, f"hydra.run.dir={run}"]
        info: dict[str, Any] = {"sampler": extra[0].split("=", 1)[1], "precision": extra[1].split("=", 1)[1]}
        info["deterministic"] = "deterministic=true" in extra
        steps.append(Step(name, "train", argv, out / "logs" / f"{name}.log", run, info))
    for experiment in BENCH_EXPERIMENTS:
        for batch in BENCH_BATCHES:
            name = f"bench_{experiment}_b{batch}"
            result = out / "bench" / f"{name}.json"
            argv = [
                python,
                "-m",
                "bev360.bench",
                f"experiment={experiment}",
                "bench.device=cuda",
                f"bench.batch={batch}",
                f"bench.precisions=[{','.join(BENCH_PRECISIONS)}]",
                "bench.runtimes=[torch]",
                "bench.warmup=3",
                "bench.repeats=10",
                f"bench.out={result}",
                f"hydra.run.dir={out / 'bench' / name}",
                f"paths.log_dir={out / 'logs'}",
            ]
            info = {"experiment": experiment, "batch": batch}
            steps.append(Step(name, "bench", argv, out / "logs" / f"{name}.log", result, info))
    return steps


def _tail(path: Path, chars: int = 1500) -> str:
    try:
        return path.read_text(errors="replace")[-chars:]
    except OSError:
        return ""


def run_step(step: Step, timeout_s: float) -> dict[str, Any]:
    """Run one step as a subprocess (output to its log) and collect its figures."""
    step.log.parent.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {"name": step.name, **step.info, "argv": step.argv[1:], "log": str(step.log)}
    if timeout_s < 10:
        return {**record, "ok": False, "status": "skipped: time budget spent"}
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with step.log.open("w") as log:
        try:
            proc = subprocess.run(step.argv, stdout=log, stderr=subprocess.STDOUT, timeout=timeout_s, env=env)
            rc: int | None = proc.returncode
        except subprocess.TimeoutExpired:
            rc = None
    record["wall_s"] = round(time.perf_counter() - t0, 1)
    record["rc"] = rc
    if rc != 0:
        status = f"timed out after {timeout_s:.0f} s" if rc is None else f"exit {rc}"
        return {**record, "ok": False, "status": status, "log_tail": _tail(step.log)}
    try:
        figures = _train_figures(step) if step.kind == "train" else _bench_figures(step)
    except (OSError, ValueError, KeyError) as err:
        return {**record, "ok": False, "status": f"no results: {err}", "log_tail": _tail(step.log)}
    return {**record, "ok": True, "status": "ok", **figures}


def _train_figures(step: Step) -> dict[str, Any]:
    summary = json.loads((step.out / "metrics.json").read_text())
    checkpoint = summary.get("checkpoint") or str(step.out / "checkpoints" / "last.ckpt")
    log = step.log.read_text(errors="replace")
    return {
        "steps": summary.get("steps"),
        "iou_100": summary.get("iou_100"),
        "trainer_precision": summary.get("precision"),
        "checkpoint": checkpoint,
        # warn-only mode names each op that has no deterministic CUDA kernel once per call site
        "nondeterministic_warnings": log.count("does not have a deterministic implementation"),
    }


def _bench_figures(step: Step) -> dict[str, Any]:
    result = json.loads(step.out.read_text())
    return {
        "device": result.get("device"),
        "params_m": result.get("params_m"),
        "gmacs": result.get("gmacs"),
        "image_size": result.get("image_size"),
        "timing": result.get("timing"),
    }


# ---------------------------------------------------------------------------------------------- parity
def _load_run(checkpoint: str | Path) -> tuple[Any, Any]:
    """(BEVLitModule with the checkpoint's weights on CPU, eval mode; the stored run config)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from bev360.runs import read_checkpoint, stored_run_config

    ckpt = read_checkpoint(checkpoint)
    # Checked as data (no interpolation left for OmegaConf to resolve when built), then the parts built: model, data.
    cfg = OmegaConf.create(stored_run_config(ckpt, checkpoint, build=("model", "data")))
    model = instantiate(cfg.model)
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), cfg


def eval_parity(
    checkpoint: str | Path, device: str | torch.device = "cuda", frames: int = PARITY_FRAMES
) -> dict[str, Any]:
    """Same weights, same held-out frames on CPU (fp32) and on ``device`` (fp32 and bf16 autocast).

    Returns the max |Δ| of the segmentation logits, the IoUs (and per-range precision/recall) from the CPU and
    from the device logits against the targets, and the IoU of the device's predicted cells against the CPU's.
    """
    from hydra.utils import instantiate

    from bev360.data.dataset import collate_bev
    from bev360.metrics import RangeIoU

    device = torch.device(device)
    model, cfg = _load_run(checkpoint)
    datamodule = instantiate(cfg.data)
    datamodule.setup("test")
    dataset = datamodule.test_set
    n = min(int(frames), len(dataset))
    if n < 1:
        raise ValueError(f"the held-out split of {cfg.data.root} is empty; parity needs at least one frame")
    batch = collate_bev([dataset[i] for i in range(n)])
    image, target = batch["image"], batch["bev_seg"]
    with torch.no_grad():
        cpu = model(image)["seg"].float()
        other = copy.deepcopy(model).to(device)
        dev_image = image.to(device)
        fp32 = other(dev_image)["seg"].float().cpu()
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            bf16 = other(dev_image)["seg"].float().cpu()

    def ious(logits: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
        metric = RangeIoU(model.hparams.ranges_m, grid=model.grid)
        metric.update(logits, truth)
        return {k: float(v) for k, v in metric.compute().items()}

    return {
        "checkpoint": str(checkpoint),
        "device": str(device),
        "frames": n,
        "max_abs_logit": float(cpu.abs().max()),
        "max_abs_diff_fp32": float((fp32 - cpu).abs().max()),
        "max_abs_diff_bf16": float((bf16 - cpu).abs().max()),
        "cells_flipped_fp32": int(((fp32 > 0) != (cpu > 0)).sum()),
        "cpu": ious(cpu, target),
        "device_fp32": ious(fp32, target),
        "device_bf16": ious(bf16, target),
        # the device's predicted cells scored against the CPU's: 1.0 when both predict the same cells
        "agreement_fp32": ious(fp32, (cpu > 0).float()),
    }


def parity_record(name: str, checkpoint: str | Path | None, device: str = "cuda") -> dict[str, Any]:
    """``eval_parity`` of one smoke checkpoint as a report entry (never raises: a failure is recorded)."""
    record: dict[str, Any] = {"name": name}
    if checkpoint is None or not Path(checkpoint).is_file():
        return {**record, "ok": False, "status": "skipped: its smoke run left no checkpoint"}
    t0 = time.perf_counter()
    try:
        result = eval_parity(checkpoint, device)
    except Exception as err:  # recorded in the report, so the other figures still come out
        return {**record, "ok": False, "status": f"failed: {type(err).__name__}: {err}"[:1500]}
    problem = parity_problem(result)
    status = "ok" if problem is None else f"failed: {problem}"
    wall = round(time.perf_counter() - t0, 1)
    return {**record, "ok": problem is None, "status": status, "wall_s": wall, **result}


def parity_problem(result: Mapping[str, Any]) -> str | None:
    """Why the device's fp32 logits do not match the CPU's, else None (bf16 figures are reported, not judged).

    The fp32 logits may differ by :data:`PARITY_FP32_RTOL` of the largest logit (cuDNN convolutions run in TF32 by
    default), and the device's predicted cells must agree with the CPU's at IoU >= :data:`PARITY_MIN_AGREEMENT` at
    every range.
    """
    limit = PARITY_FP32_RTOL * max(1.0, float(result["max_abs_logit"]))
    if result["max_abs_diff_fp32"] > limit:
        return (
            f"fp32 logits differ from the CPU's by up to {result['max_abs_diff_fp32']:.3g} (allowed {limit:.3g}, "
            f"{PARITY_FP32_RTOL:g} of the largest logit)"
        )
    worst = min(result["agreement_fp32"].values(), default=1.0)
    if worst < PARITY_MIN_AGREEMENT:
        return (
            f"the device's predicted cells agree with the CPU's at IoU {worst:.3f} < {PARITY_MIN_AGREEMENT}"
        )
    return None


# ---------------------------------------------------------------------------------------------- report
def build_report(
    environment: Mapping[str, Any],
    train: Sequence[Mapping[str, Any]],
    bench: Sequence[Mapping[str, Any]],
    parity: Sequence[Mapping[str, Any]],
    wall_s: float,
    budget_s: float,
) -> dict[str, Any]:
    """The JSON document of one check: environment, every step's record and one ``ok`` over all of them."""
    steps = [*train, *bench, *parity]
    return {
        "tool": "bev360.gpu_check",
        **dict(environment),
        "budget_s": budget_s,
        "wall_s": round(wall_s, 1),
        "ok": bool(steps) and all(s.get("ok") for s in steps),
        "failed": [s["name"] for s in steps if not s.get("ok")],
        "train": [dict(s) for s in train],
        "bench": [dict(s) for s in bench],
        "parity": [dict(s) for s in parity],
    }


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "–"
    return format(value, spec)


def train_rows(report: Mapping[str, Any]) -> list[tuple[str, ...]]:
    """Rows (run, sampler, precision, status, steps, IoU_100, wall s, non-deterministic warnings)."""
    rows: list[tuple[str, ...]] = []
    for r in report["train"]:
        rows.append(
            (
                r["name"],
                str(r.get("sampler", "")),
                str(r.get("precision", "")) + (" det." if r.get("deterministic") else ""),
                str(r.get("status", "")),
                _fmt(r.get("steps"), "d"),
                _fmt(r.get("iou_100"), ".4f"),
                _fmt(r.get("wall_s"), ".1f"),
                _fmt(r.get("nondeterministic_warnings"), "d"),
            )
        )
    return rows


def bench_rows(report: Mapping[str, Any]) -> list[tuple[str, ...]]:
    """Rows (preset, input, batch, precision, latency b1 ms, img/s, train step s, peak mem infer/train MB, status)."""
    rows: list[tuple[str, ...]] = []
    for r in report["bench"]:
        timing = r.get("timing") or {}
        if not r.get("ok") or not timing:
            name = r.get("experiment", r["name"])
            rows.append((name, "–", str(r.get("batch", "")), "–", *["–"] * 5, str(r.get("status", ""))))
            continue
        size = r.get("image_size") or ["?", "?"]
        for precision, t in timing.items():
            rows.append(
                (
                    r["experiment"],
                    f"{size[0]}×{size[1]}",
                    str(r["batch"]),
                    precision,
                    _fmt(t.get("latency_ms_median"), ".1f"),
                    _fmt(t.get("throughput_img_s"), ".1f"),
                    _fmt(t.get("train_step_s_median"), ".3f"),
                    _fmt(t.get("peak_mem_infer_mb"), ".0f"),
                    _fmt(t.get("peak_mem_train_mb"), ".0f"),
                    "ok",
                )
            )
    return rows


def parity_rows(report: Mapping[str, Any]) -> list[tuple[str, ...]]:
    """Rows (checkpoint, frames, max|logit|, max|Δ| fp32, max|Δ| bf16, IoU_100 CPU, GPU fp32, GPU bf16, status)."""
    rows: list[tuple[str, ...]] = []
    for r in report["parity"]:
        rows.append(
            (
                r["name"],
                _fmt(r.get("frames"), "d"),
                _fmt(r.get("max_abs_logit"), ".3g"),
                _fmt(r.get("max_abs_diff_fp32"), ".2e"),
                _fmt(r.get("max_abs_diff_bf16"), ".2e"),
                _fmt((r.get("cpu") or {}).get("iou_100"), ".4f"),
                _fmt((r.get("device_fp32") or {}).get("iou_100"), ".4f"),
                _fmt((r.get("device_bf16") or {}).get("iou_100"), ".4f"),
                str(r.get("status", "")),
            )
        )
    return rows


TRAIN_COLUMNS = ("run", "sampler", "precision", "status", "steps", "IoU_100", "wall s", "non-det. warnings")
BENCH_COLUMNS = (
    "preset",
    "input",
    "batch",
    "precision",
    "latency b1 ms",
    "img/s",
    "train step s",
    "mem infer MB",
    "mem train MB",
    "status",
)
PARITY_COLUMNS = (
    "checkpoint",
    "frames",
    "max |logit|",
    "max |Δ| fp32",
    "max |Δ| bf16",
    "IoU_100 CPU",
    "GPU fp32",
    "GPU bf16",
    "status",
)


def build_tables(report: Mapping[str, Any]) -> list[Any]:
    """rich Tables of a report: smoke trainings, bench figures, eval parity."""
    from rich.table import Table

    tables = []
    for title, columns, rows in (
        ("smoke training on " + str(report.get("device", "?")), TRAIN_COLUMNS, train_rows(report)),
        ("bench of the paper presets", BENCH_COLUMNS, bench_rows(report)),
        ("eval parity against CPU", PARITY_COLUMNS, parity_rows(report)),
    ):
        table = Table(title=title)
        for column in columns:
            table.add_column(column)
        for row in rows:
            table.add_row(*row)
        tables.append(table)
    return tables


def environment() -> dict[str, Any]:
    """Device, driver-side CUDA and library versions of this machine."""
    import lightning

    env: dict[str, Any] = {
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "lightning": lightning.__version__,
        "python": sys.version.split()[0],
    }
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        env.update(
            device=torch.cuda.get_device_name(0),
            device_memory_gib=round(props.total_memory / 2**30, 1),
            device_count=torch.cuda.device_count(),
            bf16_supported=torch.cuda.is_bf16_supported(),
        )
    return env


# ---------------------------------------------------------------------------------------------- CLI
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line options (``--help`` lists them)."""
    parser = argparse.ArgumentParser(
        prog="python -m bev360.gpu_check",
        description=(
            "Check a CUDA machine: debug=smoke training of both samplers in bf16 plus one deterministic=true "
            "run, bench of both paper presets at batch 1 and 6 in fp32 and bf16, and eval parity against CPU. "
            "Writes OUT/gpu_check.json and prints a table; exits 2 without CUDA, 1 if a step failed."
        ),
    )
    parser.add_argument(
        "--out", type=Path, default=Path("logs/gpu_check"), help="output folder (logs/gpu_check)"
    )
    parser.add_argument(
        "--budget-s",
        type=float,
        default=DEFAULT_BUDGET_S,
        help=f"wall-clock budget in seconds; steps that no longer fit are recorded as skipped ({DEFAULT_BUDGET_S:.0f})",
    )
    return parser.parse_args(argv)


def run_check(
    out: Path,
    budget_s: float = DEFAULT_BUDGET_S,
    runner: Callable[[Step, float], dict[str, Any]] = run_step,
    parity: Callable[[str, str | None], dict[str, Any]] = parity_record,
) -> dict[str, Any]:
    """Generate the data, run every step within ``budget_s``, then the parity checks; returns the report."""
    from bev360.data import synthetic

    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    # Writes only the frames that are missing, so a second check reuses the set.
    synthetic.generate(
        out / "data", frames=DATA_FRAMES, seed=0, val_fraction=0.25, image_size=(128, 256), progress=False
    )

    def left() -> float:
        return budget_s - (time.perf_counter() - start)

    # Leave the parity checks (about half a minute) room at the end of the budget.
    reserve = min(45.0, 0.1 * budget_s)
    train: list[dict[str, Any]] = []
    bench: list[dict[str, Any]] = []
    for step in plan(out):
        record = runner(step, left() - reserve)
        (train if step.kind == "train" else bench).append(record)
    checks = [parity(r["name"], r.get("checkpoint") if r.get("ok") else None) for r in train[:2]]
    return build_report(environment(), train, bench, checks, time.perf_counter() - start, budget_s)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit status (0 all ok, 1 a step failed, 2 no CUDA)."""
    args = parse_args(argv)
    refusal = cuda_refusal()
    if refusal is not None:
        print(refusal, file=sys.stderr)
        return EXIT_NO_CUDA
    from rich.console import Console

    report = run_check(args.out, args.budget_s)
    path = args.out / "gpu_check.json"
    path.write_text(json.dumps(report, indent=2))
    console = Console()
    for table in build_tables(report):
        console.print(table)
    verdict = "all steps ok" if report["ok"] else f"FAILED: {', '.join(report['failed'])}"
    console.print(f"{verdict} in {report['wall_s']:.0f} s; wrote {path}")
    return 0 if report["ok"] else EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
