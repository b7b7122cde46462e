"""LiDAR-teacher distillation end to end on a tiny synthetic set with LiDAR: the teacher's and the student's smoke
runs, what the student's run record and checkpoint hold, the frozen teacher, and every refused input."""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from bev360.data import layout, synthetic
from bev360.data.datamodule import Dur360BEVDataModule
from bev360.distill import DistillModule, load_teacher
from bev360.inference import load_model
from bev360.lit_module import CONFIG_KEY
from bev360.losses import DistillLoss, binary_kd
from bev360.metrics import count_parameters
from bev360.models.net import build_net
from bev360.record import read_record
from bev360.registry import UnregisteredTargetError
from bev360.train import train
from helpers.config import TINY_COARSE_FINE, TINY_FRAMES, TINY_IMAGE, compose_config

SMOKE = ["debug=smoke", "logger=none"]


@pytest.fixture(scope="module")
def lidar_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny synthetic set (8 frames at 64 × 128) with its OS1-128 sweeps."""
    root = tmp_path_factory.mktemp("synthetic_lidar") / "tiny"
    synthetic.generate(
        root, frames=TINY_FRAMES, seed=0, lidar=True, val_fraction=0.25, image_size=TINY_IMAGE, progress=False
    )
    return root


def _compose(dataset: Path, tmp: Path, overrides: list[str], run: str = "run") -> Any:
    return compose_config("train", overrides, dataset, tmp / run, tmp / "logs")


def _train(dataset: Path, tmp: Path, overrides: list[str]) -> dict[str, Any]:
    try:
        metrics, objects = train(_compose(dataset, tmp, overrides))
    finally:
        GlobalHydra.instance().clear()
    return {"metrics": metrics, **objects, "out": tmp / "run"}


@pytest.fixture(scope="module")
def teacher_run(tmp_path_factory: pytest.TempPathFactory, lidar_dataset: Path) -> dict[str, Any]:
    """`experiment=lidar_teacher debug=smoke` on the tiny LiDAR set."""
    return _train(lidar_dataset, tmp_path_factory.mktemp("teacher"), ["experiment=lidar_teacher", *SMOKE])


@pytest.fixture(scope="module")
def student_run(
    tmp_path_factory: pytest.TempPathFactory, lidar_dataset: Path, teacher_run: dict[str, Any]
) -> dict[str, Any]:
    """`experiment=distill debug=smoke model.teacher_ckpt=<the teacher's last.ckpt>`."""
    ckpt = teacher_run["record"].checkpoint
    return _train(
        lidar_dataset,
        tmp_path_factory.mktemp("student"),
        ["experiment=distill", *SMOKE, f"model.teacher_ckpt={ckpt}"],
    )


@pytest.fixture
def clear_hydra() -> Iterator[None]:
    yield
    GlobalHydra.instance().clear()


def _student(dataset: Path, tmp: Path, *overrides: str) -> DistillModule:
    cfg = _compose(dataset, tmp, ["experiment=distill", *SMOKE, *overrides])
    torch.manual_seed(0)
    model = instantiate(cfg.model)
    assert isinstance(model, DistillModule)
    return model


# ---------------------------------------------------------------------------------------------- the two runs
def test_the_teacher_smoke_run_trains_on_lidar_and_writes_its_record(teacher_run: dict[str, Any]) -> None:
    record = read_record(teacher_run["out"] / "metrics.json")
    model = teacher_run["model"]
    assert record.stage == "test" and record.steps == 2 and record.experiment == "lidar_teacher"
    assert record.sampler == "PillarEncoder" and record.iou_100 is not None and 0 <= record.iou_100 <= 1
    assert record.neck is None  # the LiDAR network has no neck (not the name of None's type)
    assert record.params_m == pytest.approx(count_parameters(model.net) / 1e6)
    assert record.checkpoint is not None and Path(record.checkpoint).is_file()
    assert "teacher" not in record.extra


def test_the_distilled_students_record_names_its_teacher_and_counts_the_student_only(
    student_run: dict[str, Any], teacher_run: dict[str, Any], lidar_dataset: Path
) -> None:
    record = read_record(student_run["out"] / "metrics.json")
    teacher_ckpt = Path(teacher_run["record"].checkpoint).resolve()
    teacher_params = count_parameters(teacher_run["model"].net)
    assert record.extra["teacher"]["checkpoint"] == str(teacher_ckpt)
    assert record.extra["teacher"]["params"] == teacher_params
    assert record.extra["teacher"]["iou_100"] == pytest.approx(teacher_run["record"].iou_100)
    # the student-only network, built from the same model config without any distillation part
    cfg = student_run["cfg"]
    alone = build_net(cfg.model, instantiate(cfg.grid), instantiate(cfg.camera))
    assert record.params_m == pytest.approx(count_parameters(alone) / 1e6, abs=1e-9)
    assert record.eff_score == pytest.approx(100 * record.iou_100 / record.params_m, rel=1e-5)
    assert record.experiment == "distill" and record.steps == 2 and record.sampler == "dense"


def test_the_students_checkpoint_holds_no_teacher_weight_and_deploys_alone(
    student_run: dict[str, Any], teacher_run: dict[str, Any]
) -> None:
    ckpt = Path(student_run["record"].checkpoint)
    state = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]
    teacher_keys = set(teacher_run["model"].net.state_dict())
    assert not any("teacher" in k for k in state)
    assert not {k.removeprefix("net.") for k in state if k.startswith("net.")} & (
        teacher_keys - set(student_run["model"].net.state_dict())
    )
    assert {k.split(".")[0] for k in state} <= {"net", "loss", "feature_adapter", "val_best"}
    loaded = load_model(ckpt)  # predict's and export's loader: the network alone, loaded strictly
    assert count_parameters(loaded.net) / 1e6 == pytest.approx(student_run["record"].params_m, abs=1e-9)


def test_the_teacher_stays_frozen_through_training(
    student_run: dict[str, Any], teacher_run: dict[str, Any]
) -> None:
    model = student_run["model"]
    teacher = model.teacher
    assert teacher is not None and not any(p.requires_grad for p in teacher.parameters())
    stored = torch.load(teacher_run["record"].checkpoint, map_location="cpu", weights_only=True)["state_dict"]
    after = teacher.state_dict()
    # weights and batch-norm statistics exactly as in its checkpoint after the student's training steps
    for name, value in after.items():
        assert torch.equal(value.cpu(), stored[f"net.{name}"]), name


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")  # a step outside a Trainer
def test_a_training_step_moves_the_student_and_not_the_teacher(
    teacher_run: dict[str, Any], lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    model = _student(lidar_dataset, tmp_path, f"model.teacher_ckpt={teacher_run['record'].checkpoint}")
    model.setup("fit")
    model.train()
    teacher = model.teacher
    assert teacher is not None
    teacher_before = {k: v.clone() for k, v in teacher.state_dict().items()}
    student_before = [p.detach().clone() for p in model.net.parameters()]
    losses = model._training_losses(_batch(teacher_run))
    assert float(losses["loss_kd_feature"]) > 0 and float(losses["loss_kd_logit"]) >= 0
    # experiment=distill: both weights 1
    assert torch.allclose(losses["loss_distill"], losses["loss_kd_feature"] + losses["loss_kd_logit"])
    assert torch.allclose(losses["loss"], losses["loss_supervised"] + losses["loss_distill"])
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    losses["loss"].backward()
    optimizer.step()
    assert model.feature_adapter is not None and model.feature_adapter.weight.grad is not None
    assert all(p.grad is None for p in teacher.parameters())
    assert all(torch.equal(v, teacher_before[k]) for k, v in teacher.state_dict().items())
    assert any(not torch.equal(p, q) for p, q in zip(model.net.parameters(), student_before))


def test_the_teacher_is_absent_at_evaluation(
    student_run: dict[str, Any], lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    import lightning as L

    # a student rebuilt from its checkpoint, as bev360.eval does, with its teacher's file gone
    stored = torch.load(student_run["record"].checkpoint, map_location="cpu", weights_only=True)
    model = _student(lidar_dataset, tmp_path, f"model.teacher_ckpt={tmp_path / 'gone.ckpt'}")
    model.load_state_dict(stored["state_dict"])
    # the run's own data, without the LiDAR sweeps: evaluation needs none
    datamodule = instantiate(student_run["cfg"].data, load_lidar=False)
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_progress_bar=False, enable_checkpointing=False
    )
    trainer.test(model, datamodule=datamodule)
    assert model.teacher is None and "test/iou_100" in trainer.callback_metrics
    # and the trained student's teacher never runs outside training
    trained = student_run["model"]
    calls: list[int] = []
    trained.teacher.register_forward_hook(lambda *args: calls.append(1))
    trainer.validate(trained, datamodule=datamodule)
    trainer.test(trained, datamodule=datamodule)
    assert calls == []


# ---------------------------------------------------------------------------------------------- refused inputs
def test_distill_without_a_teacher_checkpoint_names_the_key(
    lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    # Hydra wraps the constructor's ValueError; its message is the module's
    with pytest.raises(
        InstantiationException, match=r"model\.teacher_ckpt is not set.*experiment=lidar_teacher"
    ):
        _student(lidar_dataset, tmp_path)


def test_the_teacher_model_with_an_image_backbone_names_the_groups_to_drop(
    lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    cfg = _compose(
        lidar_dataset, tmp_path, ["model=lidar_teacher", *SMOKE]
    )  # backbone, sampler: the defaults'
    with pytest.raises(
        InstantiationException, match=r"model\.backbone, model\.sampler set.*experiment=lidar_teacher"
    ):
        instantiate(cfg.model)


def test_a_missing_teacher_file_is_refused_when_fitting_starts(
    lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    model = _student(lidar_dataset, tmp_path, f"model.teacher_ckpt={tmp_path / 'none.ckpt'}")
    with pytest.raises(FileNotFoundError, match="model.teacher_ckpt=.*none.ckpt"):
        model.setup("fit")


def test_a_camera_checkpoint_is_no_teacher(
    student_run: dict[str, Any], lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    model = _student(lidar_dataset, tmp_path, f"model.teacher_ckpt={student_run['record'].checkpoint}")
    with pytest.raises(ValueError, match="not of a LiDAR teacher"):
        model.setup("fit")


def test_a_teacher_whose_stored_config_names_an_unregistered_target_builds_nothing(
    teacher_run: dict[str, Any], tmp_path: Path
) -> None:
    checkpoint = torch.load(teacher_run["record"].checkpoint, map_location="cpu", weights_only=True)
    checkpoint[CONFIG_KEY]["model"]["lidar_net"]["_target_"] = "os.system"
    bad = tmp_path / "bad.ckpt"
    torch.save(checkpoint, bad)
    with pytest.raises(UnregisteredTargetError, match=r"model\.lidar_net\._target_ = 'os\.system'"):
        load_teacher(bad, teacher_run["model"].grid)


def test_a_teacher_on_another_grid_is_refused(teacher_run: dict[str, Any]) -> None:
    from bev360.geometry import BEVGrid

    with pytest.raises(ValueError, match="grid.rows, grid.cols and grid.resolution"):
        load_teacher(teacher_run["record"].checkpoint, BEVGrid(rows=20, cols=20, resolution=5.0))


def test_a_teacher_feature_width_other_than_configured_names_the_value_to_set(
    teacher_run: dict[str, Any], lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    model = _student(
        lidar_dataset,
        tmp_path,
        f"model.teacher_ckpt={teacher_run['record'].checkpoint}",
        "model.distill.teacher_channels=32",
    )
    with pytest.raises(ValueError, match="set model.distill.teacher_channels=64"):
        model.setup("fit")


def test_feature_distillation_with_the_coarse_fine_sampler_says_to_distil_the_logits(
    lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    overrides = ["sampler=coarse_fine", *TINY_COARSE_FINE, "model.teacher_ckpt=t.ckpt"]
    with pytest.raises(InstantiationException, match="model.distill.feature_weight=0"):
        _student(lidar_dataset, tmp_path, *overrides)
    model = _student(lidar_dataset, tmp_path, *overrides, "model.distill.feature_weight=0")
    assert model.feature_adapter is None  # the logits only: no adapter either


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")  # a step outside a Trainer
def test_a_training_pass_that_never_reaches_the_heads_is_named(
    teacher_run: dict[str, Any], lidar_dataset: Path, tmp_path: Path, clear_hydra: None
) -> None:
    model = _student(lidar_dataset, tmp_path, f"model.teacher_ckpt={teacher_run['record'].checkpoint}")
    model.setup("fit")
    model.train()
    model.net.sampler.heads._forward_pre_hooks.clear()  # the features never reach the capture
    with pytest.raises(RuntimeError, match="model.distill.feature_weight=0"):
        model._training_losses(_batch(teacher_run))


def test_a_batch_without_points_asks_for_data_load_lidar(teacher_run: dict[str, Any]) -> None:
    model = teacher_run["model"]
    batch = {k: v for k, v in _batch(teacher_run).items() if k != "points"}
    with pytest.raises(KeyError, match="data.load_lidar=true"):
        model._shared_step(batch)


def _batch(run: dict[str, Any]) -> dict[str, Any]:
    datamodule = run["datamodule"]
    datamodule.setup("test")
    return next(iter(datamodule.test_dataloader()))


# ---------------------------------------------------------------------------------------------- data with LiDAR
def test_the_camera_path_reads_no_lidar_even_where_the_sweeps_exist(lidar_dataset: Path) -> None:
    kwargs: dict[str, Any] = {"image_size": list(TINY_IMAGE), "batch_size": 2, "val_source": "test_block"}
    datamodule = Dur360BEVDataModule(lidar_dataset, **kwargs)
    datamodule.setup("test")
    assert "points" not in next(iter(datamodule.test_dataloader()))
    datamodule = Dur360BEVDataModule(lidar_dataset, load_lidar=True, **kwargs)
    datamodule.setup("test")
    points = next(iter(datamodule.test_dataloader()))["points"]
    assert isinstance(points, list) and len(points) == 2 and points[0].shape[1] == len(layout.LIDAR_FIELDS)


def test_load_lidar_train_reads_the_sweeps_of_the_training_frames_only(lidar_dataset: Path) -> None:
    kwargs: dict[str, Any] = {"image_size": list(TINY_IMAGE), "batch_size": 2, "val_source": "test_block"}
    datamodule = Dur360BEVDataModule(lidar_dataset, load_lidar="train", **kwargs)
    datamodule.setup("fit")
    datamodule.setup("test")
    assert (
        datamodule.train_set is not None
        and datamodule.val_set is not None
        and datamodule.test_set is not None
    )
    assert datamodule.train_set[0]["points"].shape[1] == len(layout.LIDAR_FIELDS)
    assert "points" not in datamodule.val_set[0] and "points" not in datamodule.test_set[0]


def test_the_distill_experiment_reads_lidar_in_training_only(lidar_dataset: Path, tmp_path: Path) -> None:
    cfg = _compose(lidar_dataset, tmp_path, ["experiment=distill", *SMOKE, "model.teacher_ckpt=t.ckpt"])
    assert cfg.data.load_lidar == "train"
    assert instantiate(cfg.data).lidar_splits == ("train",)
    teacher = _compose(lidar_dataset, tmp_path, ["experiment=lidar_teacher", *SMOKE], run="teacher")
    assert instantiate(teacher.data).lidar_splits == ("train", "val", "test")


@pytest.mark.parametrize("value", ["val", "yes", 1])
def test_a_bad_load_lidar_value_names_the_key_and_the_choices(lidar_dataset: Path, value: Any) -> None:
    with pytest.raises(ValueError, match=r"data.load_lidar=.*true .* false .* train"):
        Dur360BEVDataModule(lidar_dataset, load_lidar=value)


def test_a_camera_only_synthetic_set_asked_for_lidar_is_completed(tmp_path: Path) -> None:
    root = tmp_path / "set"
    synthetic.generate(root, frames=4, seed=0, val_fraction=0.25, image_size=(32, 64), progress=False)
    tree = layout.Layout(root)
    image = tree.image_path(layout.stem(0)).read_bytes()
    assert not tree.data_dir("ouster_points").exists()
    kwargs = {
        "synthetic": {"frames": 4, "seed": 0, "val_fraction": 0.25, "image_size": [32, 64], "progress": False}
    }
    # without data.synthetic.lidar, asking for points is an error naming the switch
    plain = Dur360BEVDataModule(root, load_lidar=True, val_source="test_block", **kwargs)
    plain.prepare_data()
    with pytest.raises(layout.DatasetLayoutError, match="data.synthetic.lidar=true"):
        plain.setup("test")
    kwargs["synthetic"]["lidar"] = True
    datamodule = Dur360BEVDataModule(root, load_lidar=True, val_source="test_block", **kwargs)
    datamodule.prepare_data()
    assert tree.timestamps_path("ouster_points").is_file() and len(tree.list_stems("initial")) == 4
    assert tree.image_path(layout.stem(0)).read_bytes() == image  # the camera frames are kept as they were
    datamodule.setup("test")
    assert datamodule.test_set is not None and datamodule.test_set[0]["points"].shape[1] == len(
        layout.LIDAR_FIELDS
    )


def test_a_real_root_without_lidar_asked_for_points_names_the_fix(tmp_path: Path) -> None:
    root = tmp_path / "set"
    synthetic.generate(root, frames=4, seed=0, val_fraction=0.25, image_size=(32, 64), progress=False)
    datamodule = Dur360BEVDataModule(root, load_lidar=True, val_source="test_block")
    with pytest.raises(layout.DatasetLayoutError, match="data.load_lidar=false"):
        datamodule.setup("test")
    shutil.rmtree(root)


# ---------------------------------------------------------------------------------------------- the loss
def test_binary_kd_is_zero_where_the_student_agrees_and_grows_as_it_departs() -> None:
    teacher = torch.tensor([[[[-3.0, 0.0, 4.0]]]])
    assert float(binary_kd(teacher.clone(), teacher, temperature=2.0)) == pytest.approx(0.0, abs=1e-7)
    near = float(binary_kd(teacher + 0.5, teacher, temperature=2.0))
    far = float(binary_kd(teacher + 3.0, teacher, temperature=2.0))
    assert 0 < near < far
    # masked cells are left out: departing only where the mask is off costs nothing
    mask = torch.tensor([[[[True, True, False]]]])
    moved = teacher.clone()
    moved[..., 2] += 5.0
    assert float(binary_kd(moved, teacher, mask=mask)) == pytest.approx(0.0, abs=1e-7)


def _bernoulli_kl(p: float, q: float) -> float:
    """KL(Bernoulli(p) ‖ Bernoulli(q)) in nats, written out."""
    return p * math.log(p / q) + (1 - p) * math.log((1 - p) / (1 - q))


def _sigmoid(x: float) -> float:
    return 1 / (1 + math.exp(-x))


def test_binary_kd_is_t_squared_times_the_forward_kl_worked_by_hand() -> None:
    """Two cells at T = 2: T² · mean KL(teacher ‖ student) of the tempered probabilities; neither the reverse
    KL(student ‖ teacher) nor the KL without T² gives the same figure."""
    teacher, student, temperature = [6.0, -1.0], [0.0, 1.5], 2.0
    p = [_sigmoid(t / temperature) for t in teacher]  # 0.9526, 0.3775
    q = [_sigmoid(s / temperature) for s in student]  # 0.5, 0.6792
    forward = sum(_bernoulli_kl(a, b) for a, b in zip(p, q)) / 2
    reverse = sum(_bernoulli_kl(b, a) for a, b in zip(p, q)) / 2
    expected = temperature**2 * forward
    assert expected == pytest.approx(1.3863, abs=1e-4)  # the hand computation itself, pinned
    as_map = lambda v: torch.tensor(v).view(1, 1, 1, -1)  # noqa: E731  (B, 1, R, C) logits
    got = float(binary_kd(as_map(student), as_map(teacher), temperature=temperature))
    assert got == pytest.approx(expected, rel=1e-5)
    # the alternatives this pins out are far from it
    for wrong in (forward, temperature**2 * reverse, reverse):
        assert abs(wrong - expected) > 0.5 and got != pytest.approx(wrong, rel=1e-2)
    # at T = 1 there is no factor: plain KL of the untempered probabilities
    p1, q1 = _sigmoid(teacher[0]), _sigmoid(student[0])
    got1 = float(binary_kd(as_map(student[:1]), as_map(teacher[:1]), temperature=1.0))
    assert got1 == pytest.approx(_bernoulli_kl(p1, q1), rel=1e-5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"feature_weight": -1.0}, "model.distill.feature_weight"),
        ({"logit_weight": float("nan")}, "model.distill.logit_weight"),
        ({"temperature": 0.0}, "model.distill.temperature"),
        ({"teacher_channels": 0}, "model.distill.teacher_channels"),
        ({"feature_weight": 0.0, "logit_weight": 0.0}, "nothing is distilled"),
    ],
)
def test_bad_distillation_settings_name_their_key(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DistillLoss(**kwargs)


def test_feature_distillation_without_teacher_features_says_how_to_go_on() -> None:
    loss = DistillLoss(feature_weight=1.0, logit_weight=0.0)
    seg = torch.zeros(1, 1, 2, 2)
    with pytest.raises(ValueError, match="model.distill.feature_weight=0"):
        loss({"seg": seg}, {"seg": seg}, None)
