"""A trained model loaded as data, for predict, export and notebooks: ``load_model(checkpoint or folder)``.

Both sources are files, so both are data (docs/portable-weights.md):

* a training checkpoint (``.ckpt`` from ``bev360.train``) is read with ``torch.load(weights_only=True)``; its stored
  run config (``bev360_config``) is checked as data (:func:`bev360.registry.check_stored_config`) before anything
  is built, and only its architecture parts (``model.backbone``/``sampler``/``neck``/``lattice_*``, ``grid``, ``camera``,
  ``data.image_size``) are used: the network is rebuilt through ``build_net`` and the ``net.*`` weights are loaded
  into it strictly. The loss, optimizer, trainer and callbacks of the training config are never built.
* a pretrained folder (``config.json`` + ``model.safetensors``, ``BEVNet.save_pretrained``) goes through
  ``BEVNet.from_pretrained``, which checks ``config.json`` the same way.

The network comes back deployed (``BEVNet.deploy``: evaluation mode, random flips off) on ``map_location``.
"""

from __future__ import annotations

import os
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.geometry.camera import REFERENCE_IMAGE_SIZE
from bev360.models.hub import CONFIG_FILE, ModelCardInfo, part_configs
from bev360.models.net import BEVNet, build_net
from bev360.record import METRICS_FILE, RecordError, RunRecord, read_record
from bev360.runs import read_checkpoint, stored_run_config

#: Prefix of the network's weights in the lit module's ``state_dict``.
NET_PREFIX = "net."


@dataclass
class LoadedModel:
    """A deployed network and what is known about the run that trained it.

    Attributes:
        net: the network, evaluation mode, float32, random flips off.
        image_size: (H, W) of the upright frame the network takes (the training ``data.image_size``; the full
            640 × 1280 frame when training used it unresized).
        source: the checkpoint file or pretrained folder it came from.
        run_config: the stored training config (plain dict, every ``_target_`` registered), or None.
        record: the run record (``metrics.json``) of the run that wrote the checkpoint, when it lies in the run
            directory (``<run>/checkpoints/x.ckpt`` → ``<run>/metrics.json``), else None.
        train_command: ``python -m bev360.train <overrides>`` from ``<run>/.hydra/overrides.yaml``, if found.
    """

    net: BEVNet
    image_size: tuple[int, int]
    source: str
    run_config: dict[str, Any] | None = None
    record: RunRecord | None = None
    train_command: str | None = None

    @property
    def grid(self) -> BEVGrid:
        """The output grid of ``net`` (targets' and metrics' grid)."""
        return self.net.out_grid

    @property
    def camera(self) -> DualFisheyeCamera:
        """The camera model the network's sampler projects through."""
        return self.net.camera

    def card_info(self) -> ModelCardInfo:
        """What a model card says about this model's training run (metrics, data, command, source)."""
        record = self.record
        metrics: dict[str, float | None] | None = None
        stage = None
        if record is not None:
            metrics = {k: getattr(record, k, None) for k in ("iou_100", "iou_50", "iou_20", "eff_score")}
            stage = record.stage
        data = (self.run_config or {}).get("data") or {}
        training_data = None
        if data:
            root = data.get("root")
            kind = "synthetic Dur360BEV set" if data.get("synthetic") else "Dur360BEV layout"
            training_data = f"{kind} at {root}" if root else kind
            if record is not None and record.steps:
                training_data += f", {record.steps} optimizer steps"
        return ModelCardInfo(
            metrics=metrics,
            stage=stage,
            training_data=training_data,
            synthetic_data=bool(data.get("synthetic")),
            command=self.train_command,
            source=self.source,
        )


def load_model(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> LoadedModel:
    """Load a bev360 training checkpoint or pretrained folder as data; the network comes back deployed.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        bev360.registry.UnregisteredTargetError: the stored config names a ``_target_`` outside the registry
            (nothing was built or imported).
        bev360.registry.StoredConfigError: the stored config holds an interpolation or a value that is no config
            data, was written by a newer bev360, or (``StoredConfigTypeError``) does not fit what is built.
        RuntimeError: the file does not load as a checkpoint, or its weights do not fit its config.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        net = BEVNet.from_pretrained(path, map_location=map_location)
        size = net.image_size or REFERENCE_IMAGE_SIZE
        return LoadedModel(net=net, image_size=(int(size[0]), int(size[1])), source=str(path))
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: pass a bev360 training checkpoint (.ckpt) or a pretrained folder ({CONFIG_FILE} + "
            "model.safetensors)"
        )
    checkpoint = read_checkpoint(path)
    # Plain data (no interpolation left to resolve when built), registered targets, values that fit what is built.
    stored = stored_run_config(checkpoint, path, build=("model", "grid", "camera"))
    for key in ("model", "grid", "camera"):
        if not isinstance(stored.get(key), dict):
            raise RuntimeError(
                f"checkpoint {path}: its stored config lacks `{key}`; it was not written by bev360.train"
            )
    from hydra.utils import instantiate

    model_cfg = stored["model"]
    net = build_net(
        {**part_configs(model_cfg)}, instantiate(dict(stored["grid"])), instantiate(dict(stored["camera"]))
    )
    state = checkpoint.get("state_dict")
    if not isinstance(state, dict):
        raise RuntimeError(
            f"checkpoint {path} has no `state_dict`; it is not a Lightning training checkpoint"
        )
    weights = {k.removeprefix(NET_PREFIX): v for k, v in state.items() if k.startswith(NET_PREFIX)}
    try:
        net.load_state_dict(weights, strict=True)
    except RuntimeError as err:
        raise RuntimeError(
            f"checkpoint {path}: its weights do not fit the network its config describes: {str(err)[:600]}"
        ) from err
    image_size = _image_size(stored)
    net.image_size = image_size
    net = net.to(map_location).deploy()
    run_dir = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    return LoadedModel(
        net=net,
        image_size=image_size,
        source=str(path),
        run_config=stored,
        record=_run_record(run_dir),
        train_command=_train_command(run_dir),
    )


def _image_size(stored: dict[str, Any]) -> tuple[int, int]:
    size = (stored.get("data") or {}).get("image_size")
    if size is None:
        size = REFERENCE_IMAGE_SIZE
    if not isinstance(size, list | tuple) or len(size) != 2:
        raise RuntimeError(f"the checkpoint's data.image_size is {size!r}, not [H, W]")
    return int(size[0]), int(size[1])


def _run_record(run_dir: Path) -> RunRecord | None:
    path = run_dir / METRICS_FILE
    if not path.is_file():
        return None
    try:
        return read_record(path)
    except RecordError:
        return None


def _train_command(run_dir: Path) -> str | None:
    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return None
    from omegaconf import ListConfig, OmegaConf

    try:
        overrides = OmegaConf.load(path)
    except Exception:  # a damaged file only loses the command line of the card
        return None
    if not isinstance(overrides, ListConfig) or not all(isinstance(o, str) for o in overrides):
        return None
    return " ".join(["python -m bev360.train", *(shlex.quote(str(o)) for o in overrides)])
