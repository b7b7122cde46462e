"""bev360.export: ONNX and torch.export parity for both samplers, dynamic batch, the hf folder and its push, refusals."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
import torch
from hydra.core.global_hydra import GlobalHydra

from bev360 import export as exporter
from bev360.data.dataset import Dur360BEVDataset
from bev360.export import (
    ExportError,
    ExportOptions,
    ParityError,
    export_model,
    onnx_runner,
    parity_frames,
    program_runner,
    reference_outputs,
)
from bev360.inference import LoadedModel, load_model
from bev360.lit_module import CONFIG_KEY
from bev360.models import BEVNet
from bev360.models.net import build_net
from helpers.ci import marker_node
from helpers.config import TINY_COARSE_FINE, TINY_GRID, TINY_IMAGE, compose_config

TOL = 1e-3


@pytest.fixture(scope="module")
def dense_ckpt(trained_run: dict[str, Any]) -> Path:
    """The trained dense run's checkpoint (its data root, the tiny set, gives the parity frames)."""
    return Path(trained_run["output_dir"]) / "checkpoints" / "last.ckpt"


@pytest.fixture(scope="module")
def coarse_fine_model() -> LoadedModel:
    """A coarse/fine quickstart net on the tiny grid, built from the config (no run: synthetic parity frames)."""
    cfg = compose_config(
        "train", ["experiment=quickstart", "sampler=coarse_fine", *TINY_GRID, *TINY_COARSE_FINE]
    )
    GlobalHydra.instance().clear()
    torch.manual_seed(0)
    net = build_net(cfg.model, cfg.grid, cfg.camera)
    net.image_size = TINY_IMAGE
    return LoadedModel(net=net.deploy(), image_size=TINY_IMAGE, source="coarse/fine net built by the test")


def model_for(sampler: str, dense_ckpt: Path, coarse_fine_model: LoadedModel) -> LoadedModel:
    return load_model(dense_ckpt) if sampler == "dense" else coarse_fine_model


def three_frames(loaded: LoadedModel) -> torch.Tensor:
    """Batch 3 (the export was traced at batch 2 and checked at 1 and 2): the synthetic renderer's frames."""
    return exporter.synthetic_frames(loaded.image_size, count=3, seed=7)


def assert_close_to_pytorch(loaded: LoadedModel, outputs, image: torch.Tensor) -> None:
    expected = reference_outputs(loaded.net, image)
    for name, ref, got in zip(exporter.OUTPUT_NAMES, expected, outputs, strict=True):
        assert tuple(np.asarray(got).shape) == tuple(ref.shape), name
        assert float(np.abs(np.asarray(got) - ref.numpy()).max()) <= TOL, name


def read_record(out: Path) -> dict[str, Any]:
    return json.loads(out.with_name(out.name + exporter.RECORD_SUFFIX).read_text())


@pytest.mark.parametrize("sampler", ["dense", "coarse_fine"])
def test_onnx_export_matches_pytorch_at_any_batch(
    sampler: str, dense_ckpt: Path, coarse_fine_model: LoadedModel, tmp_path: Path
) -> None:
    loaded = model_for(sampler, dense_ckpt, coarse_fine_model)
    out = tmp_path / "model.onnx"
    record = export_model(loaded, "onnx", out)
    assert record == {**read_record(out), "record": str(out.with_name("model.onnx.export.json"))}
    assert record["opset"] == 18 and record["size_bytes"] == out.stat().st_size > 0
    assert set(record["parity"]["max_abs_diff"]) == {"1", "2"}
    for deltas in record["parity"]["max_abs_diff"].values():
        assert set(deltas) == {"seg", "center", "offset"} and max(deltas.values()) <= TOL
    expected_frames = "data root" if sampler == "dense" else "synthetic renderer"
    assert expected_frames in record["parity"]["frames"]
    # named input and outputs, a symbolic batch dimension
    model = onnx.load(str(out))
    assert [i.name for i in model.graph.input] == ["image"]
    assert [o.name for o in model.graph.output] == ["seg", "center", "offset"]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [3, *TINY_IMAGE]
    image = three_frames(loaded)
    assert_close_to_pytorch(loaded, onnx_runner(out)(image), image)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "model.onnx.export.json"]


@pytest.mark.parametrize("sampler", ["dense", "coarse_fine"])
def test_torch_export_program_matches_pytorch_at_any_batch(
    sampler: str, dense_ckpt: Path, coarse_fine_model: LoadedModel, tmp_path: Path
) -> None:
    loaded = model_for(sampler, dense_ckpt, coarse_fine_model)
    out = tmp_path / "model.pt2"
    record = export_model(loaded, "torch_export", out)
    assert record["format"] == "torch_export" and record["opset"] is None and record["dynamic_batch"]
    for deltas in record["parity"]["max_abs_diff"].values():
        assert max(deltas.values()) <= TOL
    program = torch.export.load(str(out))
    assert [
        spec.arg.name for spec in program.graph_signature.input_specs if spec.kind.name == "USER_INPUT"
    ] == ["image"]
    image = three_frames(loaded)
    assert_close_to_pytorch(loaded, program_runner(out)(image), image)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt2", "model.pt2.export.json"]


def run_cli(monkeypatch: pytest.MonkeyPatch, *overrides: str) -> None:
    """``python -m bev360.export <overrides>`` in this process (Hydra's main, sys.exit on failure)."""
    monkeypatch.setattr(sys, "argv", ["bev360.export", *overrides])
    GlobalHydra.instance().clear()
    try:
        exporter.main()
    finally:
        GlobalHydra.instance().clear()


def test_cli_writes_the_program_and_the_record_and_nothing_else(
    dense_ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out" / "model.pt2"
    run_cli(monkeypatch, f"ckpt_path={dense_ckpt}", "format=torch_export", f"out={out}")
    printed = capsys.readouterr().out
    assert (
        f"as torch_export → {out}" in printed
        and "max |Δ| batch 1: seg" in printed
        and "tolerance 0.001" in printed
    )
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["model.pt2", "model.pt2.export.json", "out"]


def test_parity_failure_exits_non_zero_names_the_delta_and_leaves_nothing(
    dense_ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = exporter.reference_outputs

    def perturbed(net: BEVNet, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        seg, center, offset = real(net, image)
        return seg + 0.01, center, offset

    monkeypatch.setattr(exporter, "reference_outputs", perturbed)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out" / "model.pt2"
    with pytest.raises(SystemExit, match="^2$") as exit_info:
        run_cli(monkeypatch, f"ckpt_path={dense_ckpt}", "format=torch_export", f"out={out}")
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error: ParityError:" in err and "max |Δ| of `seg` at batch 1 is 0.01" in err
    assert "Traceback" not in err
    assert "export.tolerance=0.001" in err
    # neither the program, its partial file, the record nor the folder made for them
    assert list(tmp_path.iterdir()) == []


def test_parity_check_catches_each_output_and_a_fixed_batch() -> None:
    """check_parity fails on the first output above the tolerance, on NaN, and on a batch that did not follow."""
    net_out = (torch.zeros(2, 1, 4, 4), torch.zeros(2, 1, 4, 4), torch.zeros(2, 2, 4, 4))
    frames = torch.zeros(2, 3, 16, 32)

    def fake_runner(shift: dict[str, float], fixed: int | None = None):
        def run(image: torch.Tensor):
            b = fixed or image.shape[0]
            return [
                np.full((b, *t.shape[1:]), shift.get(n, 0.0), np.float32)
                for n, t in zip(exporter.OUTPUT_NAMES, net_out)
            ]

        return run

    def reference(net: Any, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(t[: image.shape[0]] for t in net_out)

    check = exporter.check_parity
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(exporter, "reference_outputs", reference)
        small = 2.0**-11  # below the tolerance, exact in float32
        deltas = check(None, fake_runner({"offset": small}), frames, 1e-3)  # type: ignore[arg-type]
        assert deltas == {b: {"seg": 0.0, "center": 0.0, "offset": small} for b in ("1", "2")}
        with pytest.raises(ParityError, match=r"`offset` at batch 1 is 0.002 .*tolerance=0.001"):
            check(None, fake_runner({"offset": 2e-3}), frames, 1e-3)  # type: ignore[arg-type]
        with pytest.raises(ParityError, match=r"`center` at batch 1 is nan"):
            check(None, fake_runner({"center": float("nan")}), frames, 1e-3)  # type: ignore[arg-type]
        with pytest.raises(ExportError, match=r"`seg` of shape \(2, 1, 4, 4\) for a batch of 1.*not dynamic"):
            check(None, fake_runner({}, fixed=2), frames, 1e-3)  # type: ignore[arg-type]


def test_an_onnx_file_with_a_fixed_batch_is_refused_and_removed(tmp_path: Path) -> None:
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [2, 3, 16, 32])
    y = helper.make_tensor_value_info("seg", TensorProto.FLOAT, [2, 3, 16, 32])
    model = helper.make_model(
        helper.make_graph([helper.make_node("Identity", ["image"], ["seg"])], "g", [x], [y])
    )
    path = tmp_path / "fixed.onnx"
    onnx.save(model, str(path))
    with pytest.raises(ExportError, match="fixed the batch dimension of `image` to 2"):
        exporter._check_onnx_batch(path)
    assert not path.exists()


def test_crafted_checkpoint_is_refused_with_nothing_written(dense_ckpt: Path, tmp_path: Path) -> None:
    ckpt = torch.load(dense_ckpt, map_location="cpu", weights_only=True)
    marker = tmp_path / "called"
    ckpt[CONFIG_KEY]["model"]["backbone"] = marker_node("builtins.open", marker)
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    out = tmp_path / "out" / "model.onnx"
    proc = subprocess.run(
        [sys.executable, "-m", "bev360.export", f"ckpt_path={crafted}", "format=onnx", f"out={out}"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert (
        "error: UnregisteredTargetError" in proc.stderr
        and "model.backbone._target_ = 'builtins.open'" in proc.stderr
        and "Traceback" not in proc.stderr
    )
    assert not marker.exists() and not (tmp_path / "out").exists() and list(cwd.iterdir()) == []


def test_bad_options_are_refused_before_anything_is_written(dense_ckpt: Path, tmp_path: Path) -> None:
    loaded = load_model(dense_ckpt)
    out = tmp_path / "out" / "m.onnx"
    with pytest.raises(ExportError, match="format='tflite': expected one of onnx, torch_export, hf"):
        export_model(loaded, "tflite", out)
    with pytest.raises(ExportError, match="opset=13: 4-D GridSample needs an ONNX opset ≥ 16"):
        export_model(loaded, "onnx", out, ExportOptions(opset=13))
    with pytest.raises(ExportError, match="tolerance=0: must be a positive number"):
        export_model(loaded, "onnx", out, ExportOptions(tolerance=0))
    (tmp_path / "folder").mkdir()
    with pytest.raises(ExportError, match="is a folder; format=onnx writes one file"):
        export_model(loaded, "onnx", tmp_path / "folder")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="is a file; format=hf writes a folder"):
        export_model(loaded, "hf", tmp_path / "file")
    assert not (tmp_path / "out").exists()
    cfg = compose_config(
        "export", [f"ckpt_path={dense_ckpt}", "format=onnx", f"out={out}", "hub.repo_id=u/m"]
    )
    GlobalHydra.instance().clear()
    with pytest.raises(ExportError, match="hub.repo_id pushes a pretrained folder: use it with format=hf"):
        exporter.export(cfg)
    cfg = compose_config("export", ["format=onnx", f"out={out}"])
    GlobalHydra.instance().clear()
    with pytest.raises(ExportError, match="export needs ckpt_path="):
        exporter.export(cfg)
    assert not (tmp_path / "out").exists()


def test_parity_frames_come_from_the_data_root_then_the_frames_option(
    dense_ckpt: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    loaded = load_model(dense_ckpt)
    dataset = Dur360BEVDataset(tiny_dataset, split="all", image_size=TINY_IMAGE)
    frames, source = parity_frames(loaded)
    assert str(tiny_dataset) in source
    torch.testing.assert_close(
        frames, torch.stack([dataset[0]["image"], dataset[1]["image"]]), rtol=0, atol=0
    )
    # without a data root: the images of export.frames (raw frames, loaded as the dataset loads them)
    loaded.run_config = None
    folder = tmp_path / "frames"
    folder.mkdir()
    for stem in dataset.stems[2:4]:
        shutil.copy(dataset.layout.image_path(stem), folder / f"{stem}.png")
    frames, source = parity_frames(loaded, folder)
    assert source == f"2 images of {folder}"
    torch.testing.assert_close(
        frames, torch.stack([dataset[2]["image"], dataset[3]["image"]]), rtol=0, atol=0
    )
    (folder / f"{dataset.stems[3]}.png").unlink()
    with pytest.raises(ExportError, match="needs a folder of at least 2 images .*it holds 1"):
        parity_frames(loaded, folder)
    (folder / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ExportError, match=r"broken\.png: OpenCV cannot decode it"):
        parity_frames(loaded, folder)
    # neither: the synthetic renderer, at the model's input size
    frames, source = parity_frames(loaded)
    assert source == "2 frames of the synthetic renderer" and frames.shape == (2, 3, *TINY_IMAGE)
    assert 0.0 <= float(frames.min()) and float(frames.max()) <= 1.0 and float(frames.std()) > 0.01


def test_hf_folder_has_the_card_and_round_trips(
    dense_ckpt: Path, trained_run: dict[str, Any], tmp_path: Path
) -> None:
    loaded = load_model(dense_ckpt)
    assert loaded.record is not None
    out = tmp_path / "bev360-tiny"
    record = export_model(loaded, "hf", out)
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    assert record["size_bytes"] == sum(p.stat().st_size for p in out.iterdir())
    card = (out / "README.md").read_text()
    for key in ("iou_100", "iou_50", "iou_20"):
        assert f"{getattr(loaded.record, key):.4f}" in card
    assert str(dense_ckpt) in card
    assert json.loads((out / "config.json").read_text())["image_size"] == list(TINY_IMAGE)
    net = BEVNet.from_pretrained(out)
    image = exporter.synthetic_frames(loaded.image_size, count=2)
    with torch.no_grad():
        got, expected = net(image), loaded.net(image)
    for key in ("seg", "center", "offset"):
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0)


class FakeHfApi:
    """Stands in for huggingface_hub.HfApi: records the calls and the folder's files at upload time."""

    calls: list[tuple[str, dict[str, Any]]] = []

    def __init__(self, token: str | None = None, **kwargs: Any) -> None:
        FakeHfApi.calls.append(("init", {"token": token}))

    def create_repo(self, repo_id: str, **kwargs: Any) -> None:
        FakeHfApi.calls.append(("create_repo", {"repo_id": repo_id, **kwargs}))

    def upload_folder(self, *, repo_id: str, folder_path: str, **kwargs: Any) -> None:
        files = sorted(p.name for p in Path(folder_path).iterdir())
        FakeHfApi.calls.append(
            ("upload_folder", {"repo_id": repo_id, "folder_path": folder_path, "files": files})
        )


def test_hf_push_uses_the_environment_token(
    dense_ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import huggingface_hub

    FakeHfApi.calls = []
    monkeypatch.setattr(huggingface_hub, "HfApi", FakeHfApi)
    monkeypatch.setenv("HF_TOKEN", "hf_from_the_environment")
    out = tmp_path / "pushed"
    record = export_model(load_model(dense_ckpt), "hf", out, ExportOptions(repo_id="someone/bev360-tiny"))
    assert record["hub_repo_id"] == "someone/bev360-tiny"
    assert FakeHfApi.calls[0] == ("init", {"token": "hf_from_the_environment"})
    assert (
        FakeHfApi.calls[1][0] == "create_repo" and FakeHfApi.calls[1][1]["repo_id"] == "someone/bev360-tiny"
    )
    assert FakeHfApi.calls[2] == (
        "upload_folder",
        {
            "repo_id": "someone/bev360-tiny",
            "folder_path": str(out),
            "files": ["README.md", "config.json", "model.safetensors"],
        },
    )
    assert "pushed to https://huggingface.co/someone/bev360-tiny" in exporter.format_summary(record)


def test_hf_push_without_a_token_is_refused_before_writing(
    dense_ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import huggingface_hub

    FakeHfApi.calls = []
    monkeypatch.setattr(huggingface_hub, "HfApi", FakeHfApi)
    monkeypatch.setattr(huggingface_hub, "get_token", lambda: None)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    out = tmp_path / "pushed"
    with pytest.raises(ExportError, match=r"no Hugging Face token was found: .*HF_TOKEN.*`hf auth login`"):
        export_model(load_model(dense_ckpt), "hf", out, ExportOptions(repo_id="someone/bev360-tiny"))
    assert not out.exists() and FakeHfApi.calls == []


@pytest.fixture
def read_only_dir(tmp_path: Path) -> Iterator[Path]:
    """A folder this process cannot write into: mode 0555, and immutable (``chattr +i``) when running as root,
    whom permissions do not stop. Skips where neither makes it read-only."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    immutable = (
        os.geteuid() == 0
        and shutil.which("chattr") is not None
        and subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
    )
    try:
        try:
            (folder / "probe").touch()
        except OSError:
            pass
        else:
            (folder / "probe").unlink()
            pytest.skip("this filesystem lets this user write into a 0555 folder and has no chattr +i")
        yield folder
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        folder.chmod(0o755)


def test_export_into_a_read_only_folder_is_one_line_naming_out(
    dense_ckpt: Path,
    read_only_dir: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    loaded = load_model(dense_ckpt)
    out = read_only_dir / "model.onnx"
    where = re.escape(str(read_only_dir))
    with pytest.raises(
        ExportError, match=rf"^out={where}/model\.onnx: cannot write into {where} \(.+\); pass"
    ):
        export_model(loaded, "onnx", out)
    # An existing hf folder that is read-only itself, in a writable folder.
    with pytest.raises(ExportError, match=rf"^out={where}: cannot write into {where} "):
        export_model(loaded, "hf", read_only_dir)
    blocker = read_only_dir.parent / "model.onnx"
    blocker.write_text("x")
    with pytest.raises(ExportError, match=r"model\.onnx is a file, so nothing can be written under it"):
        export_model(loaded, "onnx", blocker / "m.onnx")
    monkeypatch.chdir(read_only_dir.parent)
    with pytest.raises(SystemExit, match="^2$"):
        run_cli(monkeypatch, f"ckpt_path={dense_ckpt}", "format=onnx", f"out={out}")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.match(
        rf"^error: (ExportError: )?out={where}/model\.onnx: cannot write", err[0]
    ), err
    assert list(read_only_dir.iterdir()) == []  # no hidden temporary file either
