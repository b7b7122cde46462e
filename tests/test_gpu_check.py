"""bev360.gpu_check without a GPU: the refusal, the plan of runs, running a step, the report, the tables, parity."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from rich.console import Console

from bev360 import gpu_check
from bev360.gpu_check import Step
from helpers.config import compose_config

TIMING = {
    "fp32": {
        "latency_ms_median": 41.25,
        "throughput_img_s": 55.5,
        "train_step_s_median": 0.1234,
        "peak_mem_infer_mb": 812.4,
        "peak_mem_train_mb": 9120.6,
    },
    "bf16": {
        "latency_ms_median": 22.0,
        "throughput_img_s": 101.0,
        "train_step_s_median": 0.0712,
        "peak_mem_infer_mb": 455.0,
        "peak_mem_train_mb": 5010.0,
    },
}


def _fake_report() -> dict[str, Any]:
    train = [
        {"name": "smoke_dense_bf16", "sampler": "dense", "precision": "bf16-mixed", "deterministic": False,
         "ok": True, "status": "ok", "steps": 2, "iou_100": 0.01234, "wall_s": 20.0, "nondeterministic_warnings": 0},
        {"name": "smoke_dense_fp32_deterministic", "sampler": "dense", "precision": "32-true",
         "deterministic": True, "ok": True, "status": "ok", "steps": 2, "iou_100": 0.0, "wall_s": 25.5,
         "nondeterministic_warnings": 3},
    ]  # fmt: skip
    bench = [
        {"name": "bench_paper_dense_rn101_b6", "experiment": "paper_dense_rn101", "batch": 6, "ok": True,
         "status": "ok", "image_size": [640, 1280], "timing": TIMING},
        {"name": "bench_paper_coarse_fine_enb4_b6", "experiment": "paper_coarse_fine_enb4", "batch": 6,
         "ok": False, "status": "exit 1"},
    ]  # fmt: skip
    parity = [
        {"name": "smoke_dense_bf16", "ok": True, "status": "ok", "frames": 4, "max_abs_logit": 3.5,
         "max_abs_diff_fp32": 2.5e-6, "max_abs_diff_bf16": 0.031, "cpu": {"iou_100": 0.25},
         "device_fp32": {"iou_100": 0.25}, "device_bf16": {"iou_100": 0.2487}},
    ]  # fmt: skip
    env = {"device": "NVIDIA Test GPU", "torch": "2.x"}
    return gpu_check.build_report(env, train, bench, parity, wall_s=123.456, budget_s=480)


# ---------------------------------------------------------------------------- refusal and --help
def test_refuses_without_cuda_and_runs_nothing(monkeypatch, tmp_path: Path, capsys) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "check"
    assert gpu_check.main(["--out", str(out)]) == gpu_check.EXIT_NO_CUDA == 2
    err = capsys.readouterr().err
    assert "needs a CUDA device" in err and "Nothing was run" in err
    assert not out.exists()


@pytest.mark.slow
def test_command_line_refuses_without_cuda(tmp_path: Path) -> None:
    # CUDA_VISIBLE_DEVICES="" hides every GPU, so this holds on a GPU machine too.
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, "-m", "bev360.gpu_check", "--out", str(tmp_path / "check")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "needs a CUDA device" in proc.stderr
    assert not (tmp_path / "check").exists()


def test_help_exits_zero(capsys) -> None:
    with pytest.raises(SystemExit, match="^0$") as exc:
        gpu_check.parse_args(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--out" in text and "--budget-s" in text and "deterministic=true" in text


# ---------------------------------------------------------------------------- the plan
def test_plan_runs_the_smoke_trainings_then_both_presets_at_batch_1_and_6(tmp_path: Path) -> None:
    steps = gpu_check.plan(tmp_path)
    assert [s.name for s in steps] == [
        "smoke_dense_bf16",
        "smoke_coarse_fine_bf16",
        "smoke_dense_fp32_deterministic",
        "bench_paper_dense_rn101_b1",
        "bench_paper_dense_rn101_b6",
        "bench_paper_coarse_fine_enb4_b1",
        "bench_paper_coarse_fine_enb4_b6",
    ]
    assert all(s.argv[:2] == [sys.executable, "-m"] for s in steps)
    assert len({s.log for s in steps}) == len(steps) and len({s.out for s in steps}) == len(steps)


def _overrides(step: Step) -> list[str]:
    return [a for a in step.argv[3:] if not a.startswith("hydra.")]


def test_planned_training_runs_compose_on_the_gpu_trainer(tmp_path: Path) -> None:
    trains = [s for s in gpu_check.plan(tmp_path) if s.kind == "train"]
    targets = {"dense": "DenseSampler", "coarse_fine": "CoarseFineSampler"}
    try:
        for step in trains:
            assert step.argv[2] == "bev360.train"
            cfg = compose_config("train", _overrides(step))
            # debug=smoke picks trainer=cpu; the command line's trainer=gpu and precision win over it
            assert cfg.trainer.accelerator == "gpu" and cfg.trainer.devices == 1
            assert cfg.trainer.precision == step.info["precision"]
            assert cfg.trainer.limit_train_batches == 2 and cfg.data.image_size == [64, 128]
            assert cfg.trainer.deterministic is step.info["deterministic"]
            assert cfg.model.sampler._target_.endswith(targets[step.info["sampler"]])
            assert cfg.data.root == str(tmp_path / "data") and cfg.data.synthetic is None
    finally:
        GlobalHydra.instance().clear()
    assert [s.info["precision"] for s in trains] == ["bf16-mixed", "bf16-mixed", "32-true"]
    assert [s.info["deterministic"] for s in trains] == [False, False, True]


def test_planned_bench_runs_compose_with_their_options(tmp_path: Path) -> None:
    benches = [s for s in gpu_check.plan(tmp_path) if s.kind == "bench"]
    try:
        for step in benches:
            assert step.argv[2] == "bev360.bench"
            cfg = compose_config("bench", _overrides(step))
            assert cfg.bench.device == "cuda" and cfg.bench.batch == step.info["batch"]
            assert list(cfg.bench.precisions) == ["fp32", "bf16"]
            assert cfg.bench.out == str(step.out)
            assert cfg.task_name == step.info["experiment"]  # the preset was applied
    finally:
        GlobalHydra.instance().clear()
    assert {(s.info["experiment"], s.info["batch"]) for s in benches} == {
        (e, b) for e in ("paper_dense_rn101", "paper_coarse_fine_enb4") for b in (1, 6)
    }


# ---------------------------------------------------------------------------- running a step
def _script_step(tmp_path: Path, code: str, kind: str = "bench") -> Step:
    out = tmp_path / "result.json"
    return Step("probe", kind, [sys.executable, "-c", code, str(out)], tmp_path / "logs" / "probe.log", out)


def test_run_step_reads_the_results_of_a_finished_step(tmp_path: Path) -> None:
    code = (
        "import json, sys; print('working'); "
        "json.dump({'device': 'cuda:X', 'params_m': 1.5, 'gmacs': 2.0, 'image_size': [640, 1280], "
        "'timing': {'fp32': {'latency_ms_median': 3.0}}}, open(sys.argv[1], 'w'))"
    )
    record = gpu_check.run_step(_script_step(tmp_path, code), timeout_s=60)
    assert record["ok"] and record["rc"] == 0 and record["status"] == "ok"
    assert record["timing"]["fp32"]["latency_ms_median"] == 3.0 and record["params_m"] == 1.5
    assert "working" in (tmp_path / "logs" / "probe.log").read_text()


def test_run_step_records_a_failure_with_its_log_tail(tmp_path: Path) -> None:
    code = "import sys; print('loading the preset'); sys.exit('CUDA error: out of memory')"
    record = gpu_check.run_step(_script_step(tmp_path, code), timeout_s=60)
    assert not record["ok"] and record["rc"] == 1 and record["status"] == "exit 1"
    assert "out of memory" in record["log_tail"]
    # a run that exits 0 but leaves no results fails too
    record = gpu_check.run_step(_script_step(tmp_path, "pass"), timeout_s=60)
    assert not record["ok"] and record["status"].startswith("no results")


def test_run_step_skips_when_the_budget_is_spent(tmp_path: Path) -> None:
    step = _script_step(tmp_path, "import sys; open(sys.argv[1], 'w').write('{}')")
    record = gpu_check.run_step(step, timeout_s=3)
    assert not record["ok"] and record["status"].startswith("skipped")
    assert not step.out.exists()  # it never started


def test_run_check_runs_every_step_then_parity_of_both_smoke_checkpoints(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(gpu_check, "DATA_FRAMES", 4)
    calls: list[tuple[str, float]] = []

    def runner(step: Step, timeout_s: float) -> dict[str, Any]:
        calls.append((step.name, timeout_s))
        extra = {"checkpoint": f"{step.name}.ckpt"} if step.kind == "train" else {"timing": TIMING}
        return {"name": step.name, **step.info, "ok": True, "status": "ok", **extra}

    checked: list[tuple[str, str | None]] = []

    def parity(name: str, checkpoint: str | None) -> dict[str, Any]:
        checked.append((name, checkpoint))
        return {"name": f"parity {name}", "ok": name != "smoke_coarse_fine_bf16", "status": "x"}

    report = gpu_check.run_check(tmp_path, budget_s=300, runner=runner, parity=parity)
    assert [c[0] for c in calls] == [s.name for s in gpu_check.plan(tmp_path)]
    assert all(0 < t < 300 for _, t in calls)  # each step gets what is left, minus the parity reserve
    assert checked == [
        ("smoke_dense_bf16", "smoke_dense_bf16.ckpt"),
        ("smoke_coarse_fine_bf16", "smoke_coarse_fine_bf16.ckpt"),
    ]
    assert len(report["train"]) == 3 and len(report["bench"]) == 4 and len(report["parity"]) == 2
    assert not report["ok"] and report["failed"] == ["parity smoke_coarse_fine_bf16"]
    assert (tmp_path / "data" / "image").is_dir()  # the synthetic set the smoke runs read


# ---------------------------------------------------------------------------- report and tables
def test_report_is_ok_only_when_every_step_is() -> None:
    report = _fake_report()
    assert not report["ok"] and report["failed"] == ["bench_paper_coarse_fine_enb4_b6"]
    assert report["wall_s"] == 123.5 and report["budget_s"] == 480 and report["device"] == "NVIDIA Test GPU"
    json.dumps(report)  # plain JSON
    good = gpu_check.build_report({}, report["train"], report["bench"][:1], report["parity"], 1.0, 480)
    assert good["ok"] and good["failed"] == []
    assert not gpu_check.build_report({}, [], [], [], 1.0, 480)["ok"]  # nothing ran: not a pass


def test_rows_format_every_figure() -> None:
    report = _fake_report()
    assert gpu_check.train_rows(report) == [
        ("smoke_dense_bf16", "dense", "bf16-mixed", "ok", "2", "0.0123", "20.0", "0"),
        ("smoke_dense_fp32_deterministic", "dense", "32-true det.", "ok", "2", "0.0000", "25.5", "3"),
    ]
    rows = gpu_check.bench_rows(report)
    assert rows[0] == (
        "paper_dense_rn101", "640×1280", "6", "fp32", "41.2", "55.5", "0.123", "812", "9121", "ok"
    )  # fmt: skip
    assert rows[1][3:5] == ("bf16", "22.0")
    assert rows[2] == ("paper_coarse_fine_enb4", "–", "6", "–", "–", "–", "–", "–", "–", "exit 1")
    assert gpu_check.parity_rows(report) == [
        ("smoke_dense_bf16", "4", "3.5", "2.50e-06", "3.10e-02", "0.2500", "0.2500", "0.2487", "ok")
    ]
    for rows, columns in (
        (gpu_check.train_rows(report), gpu_check.TRAIN_COLUMNS),
        (gpu_check.bench_rows(report), gpu_check.BENCH_COLUMNS),
        (gpu_check.parity_rows(report), gpu_check.PARITY_COLUMNS),
    ):
        assert all(len(r) == len(columns) for r in rows)


def test_tables_render_the_report() -> None:
    console = Console(record=True, width=220)
    for table in gpu_check.build_tables(_fake_report()):
        console.print(table)
    text = console.export_text()
    for needle in (
        "NVIDIA Test GPU",
        "smoke_dense_fp32_deterministic",
        "paper_dense_rn101",
        "9121",
        "2.50e-06",
    ):
        assert needle in text


# ---------------------------------------------------------------------------- parity (CPU against CPU, and a perturbed stand-in)
def test_eval_parity_compares_the_same_frames_and_weights(trained_run) -> None:
    result = gpu_check.eval_parity(trained_run["summary"]["checkpoint"], device="cpu", frames=4)
    assert result["frames"] == 2  # the tiny set holds 2 held-out frames
    assert result["max_abs_logit"] > 0
    assert result["max_abs_diff_fp32"] == 0.0 and result["cells_flipped_fp32"] == 0
    assert result["device_fp32"] == result["cpu"]
    assert result["cpu"]["iou_100"] == pytest.approx(trained_run["summary"]["val"]["iou_100"], abs=1e-6)
    assert 0 < result["max_abs_diff_bf16"] < 1.0  # bf16 autocast moves the logits a little
    record = gpu_check.parity_record("missing", "/no/such.ckpt", device="cpu")
    assert not record["ok"] and record["status"].startswith("skipped")


def test_eval_parity_reports_a_device_whose_logits_differ(trained_run, monkeypatch) -> None:
    """A stand-in "GPU" copy whose seg logits are 5 higher on the first BEV row: the figures show it."""
    real_deepcopy = copy.deepcopy

    def perturbed_copy(model: Any) -> Any:
        other = real_deepcopy(model)

        def shift_first_row(module: Any, args: Any, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            seg = out["seg"].clone()
            seg[..., 0, :] += 5.0
            return {**out, "seg": seg}

        other.register_forward_hook(shift_first_row)
        return other

    monkeypatch.setattr(gpu_check, "copy", SimpleNamespace(deepcopy=perturbed_copy))
    result = gpu_check.eval_parity(trained_run["summary"]["checkpoint"], device="cpu", frames=4)
    assert result["max_abs_diff_fp32"] == pytest.approx(5.0, abs=1e-4)
    assert result["max_abs_diff_bf16"] >= 4.5
    # the 3-step model's logits lie within ±5: first-row cells it called empty now read occupied, and only
    # those (40 columns: helpers.config.TINY_GRID)
    assert 1 <= result["cells_flipped_fp32"] <= result["frames"] * 40
    assert result["agreement_fp32"]["iou_100"] < 1.0
    assert result["device_fp32"] != result["cpu"]
    # the CPU side is the checkpoint's own: the IoU its run logged
    assert result["cpu"]["iou_100"] == pytest.approx(trained_run["summary"]["val"]["iou_100"], abs=1e-6)
    # and the check's verdict: such a device fails, naming the difference
    assert gpu_check.parity_problem(result).startswith("fp32 logits differ from the CPU's by up to 5")
    record = gpu_check.parity_record("perturbed", trained_run["summary"]["checkpoint"], device="cpu")
    assert not record["ok"] and record["status"].startswith("failed: fp32 logits differ")


def test_parity_fails_on_disagreeing_cells_within_the_logit_tolerance() -> None:
    same = {
        "max_abs_logit": 10.0,
        "max_abs_diff_fp32": 0.01,
        "agreement_fp32": {"iou_100": 1.0, "iou_20": 1.0},
    }
    assert gpu_check.parity_problem(same) is None
    flipped = {**same, "agreement_fp32": {"iou_100": 1.0, "iou_20": 0.9}}
    assert "agree with the CPU's at IoU 0.900" in gpu_check.parity_problem(flipped)
    assert "allowed 0.1" in gpu_check.parity_problem({**same, "max_abs_diff_fp32": 0.5})
