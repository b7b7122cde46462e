"""LiDAR-teacher distillation: the LiDAR BEV teacher's lit module and the camera student's (docs/distillation.md).

* ``LidarTeacherModule`` (``experiment=lidar_teacher``) trains ``bev360.models.lidar.LidarBEVNet`` on the batch's
  LiDAR points with the camera models' loss, targets, metrics, checkpoints and run record: a ``BEVLitModule``
  whose network reads ``batch["points"]`` instead of the image.
* ``DistillModule`` (``experiment=distill model.teacher_ckpt=PATH``) trains a camera ``BEVNet`` on the labels
  (``BEVLoss``) plus what a frozen teacher predicts (``bev360.losses.DistillLoss``: its BEV features through a 1×1
  adapter, and its logits at a temperature).

The teacher is a file, so it is data: its checkpoint is read with ``torch.load(weights_only=True)``, its stored
config must be plain data naming registered targets only (``bev360.registry.check_stored_config``: no
interpolation, no newer bev360, values that fit), must be a ``LidarTeacherModule``'s,
and only its ``model.lidar_net`` node is built, its ``net.*`` weights loaded strictly. It is read when fitting
starts (``setup("fit")``), never to validate, test, predict or export, and it is held outside the module's
submodules: it is in no ``state_dict`` (so in no student checkpoint), no optimizer, no parameter count, and the
student's efficiency score, export and portable folder are the student's alone. The adapter is training-only too:
it is saved with the module (a resume continues it) but it is not part of ``net``, which is all that is counted,
exported and loaded by ``bev360.inference``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.lit_module import BEVLitModule
from bev360.losses import DistillLoss
from bev360.metrics import count_parameters
from bev360.models.heads import DenseHeads
from bev360.models.lidar import LidarBEVNet, build_lidar_net

#: The ``_target_`` a teacher checkpoint's stored ``model`` node must name.
TEACHER_TARGET = "bev360.distill.LidarTeacherModule"
#: Prefix of the network's weights in a lit module's ``state_dict``.
_NET_PREFIX = "net."


class LidarTeacherModule(BEVLitModule):
    """A ``BEVLitModule`` whose network is a ``LidarBEVNet`` fed with the batch's LiDAR points.

    Args:
        lidar_net: a ``LidarBEVNet`` partial (``model.lidar_net``), completed with the lattice and the grid.
        loss, optimizer, **kwargs: as ``BEVLitModule`` (``scheduler``, ``grid``, ``lattice_stride``, the compat
            switches, ...); it has no backbone, neck or sampler.
    """

    def __init__(
        self,
        lidar_net: Callable[..., nn.Module],
        loss: nn.Module,
        optimizer: Callable[..., torch.optim.Optimizer],
        **kwargs: Any,
    ) -> None:
        if not callable(lidar_net):
            raise TypeError(
                "model.lidar_net must be a `_partial_: true` LidarBEVNet node (a callable), got a value"
            )
        image_parts = sorted(k for k in ("backbone", "sampler", "neck") if kwargs.get(k) is not None)
        if image_parts:
            keys = ", ".join(f"model.{k}" for k in image_parts)
            raise ValueError(
                f"{keys} set, but the LiDAR teacher reads points, not an image, and takes no backbone, sampler or "
                "neck: use experiment=lidar_teacher (which drops those groups), or add backbone=null sampler=null "
                "neck=null to model=lidar_teacher"
            )
        # The image network's parts are not used: _build_net builds the LiDAR network from `lidar_net`.
        super().__init__(backbone=nn.Identity(), sampler=lidar_net, loss=loss, optimizer=optimizer, **kwargs)

    def _build_net(
        self,
        backbone: nn.Module,
        sampler: Callable[..., nn.Module],
        neck: Callable[..., nn.Module] | None,
        lattice: BEVGrid,
        camera: DualFisheyeCamera,
        grid: BEVGrid,
    ) -> nn.Module:
        net = sampler(grid=lattice, out_grid=grid)
        if not isinstance(net, LidarBEVNet):
            raise TypeError(f"model.lidar_net builds a {type(net).__name__}, not a LidarBEVNet")
        return net

    def forward(self, points: Any) -> dict[str, Tensor]:
        """A batch's LiDAR sweeps (list of (N_i, 9)) → dict(seg, center, offset, mask, features)."""
        return self.net(points)

    def _forward_batch(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        return self(_points(batch, "the LiDAR teacher"))


def _points(batch: Mapping[str, Any], who: str) -> Any:
    if "points" not in batch:
        raise KeyError(
            f"{who} needs the LiDAR sweeps, but the batch has no `points`: set data.load_lidar=true (and, on the "
            "synthetic set, data.synthetic.lidar=true to render them)"
        )
    return batch["points"]


def load_teacher(path: str | Path, grid: BEVGrid) -> tuple[LidarBEVNet, dict[str, Any]]:
    """The frozen teacher network of a ``LidarTeacherModule`` checkpoint, and what the run record says of it.

    Returns the network (evaluation mode, no gradients, on the CPU) and ``{"checkpoint", "params", "params_m",
    "iou_100"}`` (``iou_100``: the teacher run's headline IoU from its ``metrics.json``, when beside it).

    Raises:
        FileNotFoundError: no file at ``path``.
        bev360.registry.UnregisteredTargetError: the stored config names an unregistered ``_target_``.
        bev360.registry.StoredConfigError: the stored config holds an interpolation, was written by a newer
            bev360, or does not fit what is built (``StoredConfigTypeError``).
        ValueError: not a LiDAR teacher's checkpoint, or a teacher on another grid than the student's.
        RuntimeError: the file does not load, or its weights do not fit its config.
    """
    from hydra.utils import instantiate

    from bev360.runs import read_checkpoint, stored_run_config

    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(
            f"model.teacher_ckpt={path}: no such file; pass the last.ckpt (or best) of an experiment=lidar_teacher run"
        )
    checkpoint = read_checkpoint(path)
    stored = stored_run_config(
        checkpoint,
        path,
        what="teacher checkpoint",
        fix="pass model.teacher_ckpt= a checkpoint of `python -m bev360.train experiment=lidar_teacher`",
        build=("model", "grid"),
    )
    model_cfg = stored.get("model")
    target = model_cfg.get("_target_") if isinstance(model_cfg, dict) else None
    if target != TEACHER_TARGET:
        raise ValueError(
            f"model.teacher_ckpt={path} is a checkpoint of {target!r}, not of a LiDAR teacher ({TEACHER_TARGET}): "
            "train one with `python -m bev360.train experiment=lidar_teacher` and pass its checkpoint"
        )
    assert isinstance(model_cfg, dict)
    teacher_grid = instantiate(dict(stored["grid"]))
    if (teacher_grid.rows, teacher_grid.cols, teacher_grid.resolution) != (
        grid.rows,
        grid.cols,
        grid.resolution,
    ):
        raise ValueError(
            f"model.teacher_ckpt={path}: the teacher predicts on a {teacher_grid.rows}×{teacher_grid.cols} grid at "
            f"{teacher_grid.resolution} m, the student on {grid.rows}×{grid.cols} at {grid.resolution} m; train the "
            "teacher with the student's grid.rows, grid.cols and grid.resolution"
        )
    net = build_lidar_net(model_cfg, teacher_grid)
    state = checkpoint.get("state_dict")
    if not isinstance(state, dict):
        raise RuntimeError(f"teacher checkpoint {path} has no `state_dict`; it is not a Lightning checkpoint")
    weights = {k.removeprefix(_NET_PREFIX): v for k, v in state.items() if k.startswith(_NET_PREFIX)}
    try:
        net.load_state_dict(weights, strict=True)
    except RuntimeError as err:
        raise RuntimeError(
            f"teacher checkpoint {path}: its weights do not fit the network its config describes: {str(err)[:600]}"
        ) from err
    net.eval().requires_grad_(False)
    params = count_parameters(net)
    info: dict[str, Any] = {
        "checkpoint": str(path.resolve()),
        "params": params,
        "params_m": params / 1e6,
        "iou_100": _teacher_iou(path),
    }
    return net, info


def _teacher_iou(path: Path) -> float | None:
    from bev360.record import METRICS_FILE, RecordError, read_record

    run_dir = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    try:
        return read_record(run_dir / METRICS_FILE).iou_100
    except (RecordError, OSError):
        return None


class DistillModule(BEVLitModule):
    """A camera ``BEVLitModule`` that also learns from a frozen LiDAR teacher while it trains.

    Training loss: ``BEVLoss`` on the labels + ``DistillLoss`` (``loss_distill``) against the teacher's outputs for
    the same frames; validation and test score the student on its own (``BEVLoss`` only, no teacher). The student's
    BEV features are the input of its sampler's heads (the dense sampler's U-Net output), taken with a forward
    pre-hook while training, so the network itself is unchanged and deploys alone.

    Args:
        teacher_ckpt: checkpoint of an ``experiment=lidar_teacher`` run (``model.teacher_ckpt``), read when
            fitting starts.
        distill: the ``DistillLoss`` (``model.distill``: weights, temperature, the teacher's feature width).
        **kwargs: as ``BEVLitModule`` (backbone, sampler, loss, optimizer, ...).
    """

    def __init__(
        self, teacher_ckpt: str | None = None, distill: DistillLoss | None = None, **kwargs: Any
    ) -> None:
        if not teacher_ckpt:
            raise ValueError(
                "model.teacher_ckpt is not set: experiment=distill needs model.teacher_ckpt=PATH, the last.ckpt of a "
                "`python -m bev360.train experiment=lidar_teacher` run"
            )
        if not isinstance(distill, DistillLoss):
            raise TypeError(
                f"model.distill must be a bev360.losses.DistillLoss node, got {type(distill).__name__}; "
                "use experiment=distill, which sets it"
            )
        super().__init__(**kwargs)
        self.teacher_ckpt = str(teacher_ckpt)
        self.distill = distill
        heads = getattr(getattr(self.net, "sampler", None), "heads", None)
        self.feature_adapter: nn.Module | None = None
        if distill.feature_weight > 0:
            # The dense sampler's heads read its whole BEV map; the coarse/fine sampler's read sampled pillars only
            # while training (twice, or not at all on its gather path), which is no map to match the teacher's.
            if not isinstance(heads, DenseHeads):
                raise ValueError(
                    "model.distill.feature_weight > 0 needs the dense BEV map of sampler=dense; this sampler "
                    f"({type(getattr(self.net, 'sampler', None)).__name__}) trains on sampled pillars: set "
                    "model.distill.feature_weight=0 to distil the logits only, or use sampler=dense"
                )
            # Training-only: maps the student's BEV features to the teacher's width; not part of `net`.
            self.feature_adapter = nn.Conv2d(heads.in_channels, distill.teacher_channels, 1)
            heads.register_forward_pre_hook(self._capture_features)
        self._capturing = False
        self._student_features: Tensor | None = None
        # Outside the submodules on purpose (object.__setattr__): no state_dict, optimizer or parameter count.
        object.__setattr__(self, "_teacher", None)
        #: What the run record says of the teacher (``metrics.json`` ``teacher``), once it is loaded.
        self.teacher_info: dict[str, Any] | None = None

    @property
    def teacher(self) -> LidarBEVNet | None:
        """The frozen teacher, once fitting has started; None before (and in a module built only to evaluate)."""
        teacher: LidarBEVNet | None = self.__dict__.get("_teacher")
        return teacher

    @property
    def record_extra(self) -> dict[str, Any]:
        """Run-record fields beyond the schema's (``RunRecord.extra``): the teacher this student learnt from."""
        info = self.teacher_info or {"checkpoint": self.teacher_ckpt}
        return {"teacher": dict(info)}

    def setup(self, stage: str) -> None:
        """As ``BEVLitModule.setup``; fitting also reads the teacher (only then: evaluation needs none)."""
        super().setup(stage)
        if stage == "fit" and self.teacher is None:
            teacher, info = load_teacher(self.teacher_ckpt, self.grid)
            if self.feature_adapter is not None and teacher.feature_channels != self.distill.teacher_channels:
                raise ValueError(
                    f"model.distill.teacher_channels={self.distill.teacher_channels} but the teacher "
                    f"{self.teacher_ckpt} has {teacher.feature_channels}-channel BEV features: set "
                    f"model.distill.teacher_channels={teacher.feature_channels}"
                )
            object.__setattr__(self, "_teacher", teacher)
            self.teacher_info = info

    def _capture_features(self, module: nn.Module, args: tuple[Any, ...]) -> None:
        if self._capturing:
            self._student_features = args[0]

    def _teacher_outputs(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        teacher = self.teacher
        if teacher is None:
            raise RuntimeError(
                "the teacher is read when fitting starts (setup('fit')); train through Trainer.fit to distil"
            )
        points = _points(batch, "distillation from the LiDAR teacher")
        if next(teacher.parameters()).device != self.device:
            teacher.to(self.device)
        teacher.eval()  # whatever Lightning does to the student's mode, the teacher's batch norms stay frozen
        with torch.no_grad():
            return teacher(points)

    def _training_losses(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """BEVLoss on the labels plus ``loss_distill`` against the frozen teacher; logs the distillation terms."""
        self._check_batch(batch)
        self._capturing, self._student_features = self.feature_adapter is not None, None
        try:
            out = self._forward_batch(batch)
        finally:
            self._capturing = False
        losses = self.loss(out, batch)
        adapted = None
        if self.feature_adapter is not None:
            features = self._student_features
            self._student_features = None
            if features is None:
                raise RuntimeError(
                    "no student BEV features were captured: the sampler's training pass did not call its heads "
                    "on the BEV map; set model.distill.feature_weight=0 to distil the logits only"
                )
            adapted = self.feature_adapter(features)
        kd = self.distill(out, self._teacher_outputs(batch), adapted)
        bs = batch["image"].shape[0]
        for key in ("loss_kd_feature", "loss_kd_logit"):
            self.log(f"train/{key}", kd[key], batch_size=bs)
        supervised = losses["loss"]
        self.log("train/loss_supervised", supervised.detach(), batch_size=bs)
        return {
            **losses,
            **kd,
            "loss_supervised": supervised.detach(),
            "loss": supervised + kd["loss_distill"],
        }
