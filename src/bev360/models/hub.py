"""Portable weights: a BEVNet as a folder of ``model.safetensors``, ``config.json`` and a model card ``README.md``.

The folder is the Hugging Face Hub layout, so the same three files load from a local path or a Hub repository
(``huggingface_hub.snapshot_download``) and push with ``HfApi.upload_folder``. The format
(docs/portable-weights.md):

* ``model.safetensors`` — the network's ``state_dict`` (parameters and persistent buffers), written by
  ``safetensors.torch.save_model``; tensors only, nothing in it runs when it is read.
* ``config.json`` — the architecture, enough to rebuild the network without the training config: the
  ``backbone``, ``sampler`` and ``neck`` nodes as the ``conf/`` groups write them (``_target_`` + arguments), the
  sampler lattice (``lattice_stride``, ``lattice_heights``), the output ``grid`` and the ``camera`` (each a
  ``_target_`` node), the input ``image_size`` (H, W), ``bev360_format`` (:data:`FORMAT_VERSION`), and what wrote
  it: ``bev360_version`` (the bev360 release) and ``bev360_record_schema`` (the run-record schema version). Reading
  it is reading data (:func:`bev360.registry.check_stored_config`): before anything is built, a folder written by
  a newer bev360, an interpolation ``${...}`` in any value, an unregistered ``_target_`` or a value that does not
  fit its target is refused, naming the file and the key.
* ``README.md`` — the model card (``huggingface_hub.ModelCard`` from ``templates/model_card.md.j2``): the
  architecture, the parameter count, the training data, IoU_100/50/20 and the efficiency score of the run, and the
  command that trained it.

The backbone's ``pretrained`` option is written as null: the weights come from ``model.safetensors``, so loading
never downloads backbone weights.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from bev360.errors import UserError
from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.registry import check_stored_config, written_by

if TYPE_CHECKING:
    from bev360.models.net import BEVNet

#: Version of the folder format; a folder written by a newer bev360 is refused with the version it needs.
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CARD_FILE = "README.md"
#: The parts of a ``model`` config node that define the architecture (the rest is training: loss, optimizer, ...).
ARCH_KEYS = ("backbone", "sampler", "neck", "lattice_stride", "lattice_heights")
#: Hub tags of every card.
TAGS = ("bev360", "bird's-eye-view", "semantic-segmentation", "fisheye", "360-camera", "pytorch")
_TEMPLATE = Path(__file__).with_name("templates") / "model_card.md.j2"


class PretrainedFormatError(UserError, ValueError):
    """A pretrained folder or its ``config.json`` is not one bev360 can rebuild a network from."""


@dataclass
class ModelCardInfo:
    """What the model card says beyond the architecture: the run's metrics, its data and the command that made it.

    Args:
        metrics: the run's scores by name (``iou_100``, ``iou_50``, ``iou_20``, ``eff_score``; fractions in [0, 1]
            for the IoUs), as ``bev360.record.RunRecord`` holds them; None or missing names print as "not recorded".
        stage: which split the metrics were measured on (``test`` or ``val``).
        training_data: a line on the data the network was trained on (e.g. the data root and frame count).
        command: the command line that trained the network.
        source: the checkpoint the weights came from.
        extra: more ``name: value`` lines for the card's training table.
        synthetic_data: True when the network was trained on bev360's synthetic set only: the weights then carry
            the project's licence (MIT). Otherwise (real Dur360BEV frames, or unknown) the card says ``other``: the
            dataset's licence is not confirmed (docs/reference.md#dataset-licence), so the weights' terms are not either.
    """

    metrics: Mapping[str, float | None] | None = None
    stage: str | None = None
    training_data: str | None = None
    synthetic_data: bool = False
    command: str | None = None
    source: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- config.json
def grid_config(grid: BEVGrid) -> dict[str, Any]:
    """A ``BEVGrid`` as the ``_target_`` node that rebuilds it."""
    return {
        "_target_": "bev360.geometry.BEVGrid",
        "rows": int(grid.rows),
        "cols": int(grid.cols),
        "resolution": float(grid.resolution),
        "heights": [float(h) for h in grid.heights],
    }


def camera_config(camera: DualFisheyeCamera) -> dict[str, Any]:
    """A ``DualFisheyeCamera`` as the ``_target_`` node that rebuilds it (polynomials, centres, extrinsics)."""

    def matrix(t: torch.Tensor | None) -> Any:
        return None if t is None else t.detach().cpu().double().tolist()

    return {
        "_target_": "bev360.geometry.DualFisheyeCamera",
        "fov_deg": camera.fov_deg,
        "poly_front": list(camera.poly_front),
        "poly_rear": list(camera.poly_rear),
        "center_front": list(camera.center_front),
        "center_rear": list(camera.center_rear),
        "rotation": matrix(camera.rotation),
        "translation": matrix(camera.translation),
        "image_size": list(camera.image_size),
        "max_angle_deg": math.degrees(camera.max_angle),
    }


def part_configs(model_cfg: Any) -> dict[str, Any]:
    """The architecture parts of a ``model`` config node as plain values, the backbone's ``pretrained`` nulled."""
    from omegaconf import OmegaConf

    parts: dict[str, Any] = {}
    for key in ARCH_KEYS:
        value = model_cfg.get(key) if hasattr(model_cfg, "get") else getattr(model_cfg, key, None)
        if OmegaConf.is_config(value):
            value = OmegaConf.to_container(value, resolve=True)
        parts[key] = _plain(value)
    backbone = parts.get("backbone")
    if isinstance(backbone, dict) and "pretrained" in backbone:
        backbone["pretrained"] = None
    return parts


def arch_config(net: BEVNet) -> dict[str, Any]:
    """The ``config.json`` content of ``net``; needs the part configs ``build_net`` records."""
    parts = getattr(net, "part_configs", None)
    if parts is None:
        raise PretrainedFormatError(
            "this BEVNet was assembled from ready modules, so its architecture config is unknown; build it with "
            "bev360.models.build_net(model_cfg, grid, camera), BEVNet.from_pretrained(...) or "
            "bev360.inference.load_model(checkpoint) to save it"
        )
    image_size = getattr(net, "image_size", None)
    return {
        "bev360_format": FORMAT_VERSION,
        **written_by(),
        "architecture": "BEVNet",
        **parts,
        "grid": grid_config(net.out_grid),
        "camera": camera_config(net.camera),
        "image_size": None if image_size is None else [int(image_size[0]), int(image_size[1])],
    }


def read_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a ``config.json`` as data: JSON object, known format, the keys a rebuild needs, then
    :func:`bev360.registry.check_stored_config` (no interpolation, no newer bev360, registered targets, typed values).
    """
    path = Path(path)
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise FileNotFoundError(
            f"{path} not found: a bev360 pretrained folder holds {CONFIG_FILE}, {WEIGHTS_FILE} and {CARD_FILE} "
            "(written by BEVNet.save_pretrained or `python -m bev360.export format=hf`)"
        ) from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PretrainedFormatError(f"{path} is not readable JSON ({err}); re-export the model") from err
    except RecursionError as err:  # nesting deeper than the parser's stack
        raise PretrainedFormatError(f"{path} nests its JSON too deep to read; re-export the model") from err
    except ValueError as err:  # e.g. an integer past Python's digit limit
        raise PretrainedFormatError(
            f"{path} is not readable JSON ({str(err)[:200]}); re-export the model"
        ) from err
    if not isinstance(config, dict):
        raise PretrainedFormatError(
            f"{path} holds a JSON {type(config).__name__}, not the object bev360 writes"
        )
    version = config.get("bev360_format")
    if not isinstance(version, int) or isinstance(version, bool):
        raise PretrainedFormatError(
            f"{path}: `bev360_format` is {version!r}; this is not a bev360 model config"
        )
    if version > FORMAT_VERSION:
        raise PretrainedFormatError(
            f"{path}: bev360_format {version} is newer than this bev360 reads ({FORMAT_VERSION}); upgrade bev360"
        )
    for key in ("backbone", "sampler", "grid", "camera"):
        if not isinstance(config.get(key), dict):
            raise PretrainedFormatError(f"{path}: `{key}` must be a config object, got {config.get(key)!r}")
    image_size = config.get("image_size")
    if image_size is not None and (
        not isinstance(image_size, list)
        or len(image_size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in image_size)
    ):
        raise PretrainedFormatError(
            f"{path}: `image_size` must be [H, W] positive integers, got {image_size!r}"
        )
    return check_stored_config(config, file=str(path))


def build_from_config(config: Mapping[str, Any]) -> BEVNet:
    """The (randomly initialised) network a checked ``config.json`` describes."""
    from hydra.utils import instantiate

    from bev360.models.net import build_net

    grid = instantiate(dict(config["grid"]))
    camera = instantiate(dict(config["camera"]))
    net = build_net({k: config.get(k) for k in ARCH_KEYS}, grid, camera)
    image_size = config.get("image_size")
    net.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
    return net


# ---------------------------------------------------------------------------------------------- save / load
def save_pretrained(
    net: BEVNet,
    save_directory: str | os.PathLike[str],
    *,
    card: ModelCardInfo | None = None,
    push_to_hub: bool = False,
    repo_id: str | None = None,
    token: str | None = None,
    private: bool | None = None,
) -> Path:
    """Write ``model.safetensors``, ``config.json`` and ``README.md`` into ``save_directory``; optionally push it.

    ``push_to_hub`` uploads the folder to the Hub repository ``repo_id`` (created if missing) with ``token``, or
    the token ``huggingface_hub`` finds itself (``HF_TOKEN`` in the environment, or an ``hf auth login``).
    Files are written to temporary names and renamed, so a folder never holds a half-written file.
    """
    from safetensors.torch import save_file

    config = arch_config(net)
    folder = Path(save_directory)
    folder.mkdir(parents=True, exist_ok=True)
    weights_tmp = folder / f".{WEIGHTS_FILE}.tmp"
    # Own, contiguous CPU copies: safetensors refuses non-contiguous (channels_last) and storage-sharing tensors.
    state = {k: v.detach().cpu().contiguous().clone() for k, v in net.state_dict().items()}
    save_file(state, str(weights_tmp), metadata={"format": "pt", "bev360_format": str(FORMAT_VERSION)})
    os.replace(weights_tmp, folder / WEIGHTS_FILE)
    _write_text(folder / CONFIG_FILE, json.dumps(config, indent=2) + "\n")
    _write_text(folder / CARD_FILE, model_card(net, config, card))
    if push_to_hub:
        if not repo_id:
            raise ValueError("push_to_hub needs repo_id='user/name' (hub.repo_id=... on the command line)")
        from huggingface_hub import HfApi

        api = HfApi(token=token)
        api.create_repo(repo_id, exist_ok=True, private=private)
        api.upload_folder(repo_id=repo_id, folder_path=str(folder), commit_message="Upload bev360 BEVNet")
    return folder


def from_pretrained(
    path_or_repo_id: str | os.PathLike[str],
    *,
    revision: str | None = None,
    token: str | None = None,
    map_location: str | torch.device = "cpu",
    local_files_only: bool = False,
) -> BEVNet:
    """A deployed network (eval mode, random flips off) from a pretrained folder or a Hub repository id."""
    from safetensors.torch import load_file

    folder = resolve_folder(
        path_or_repo_id, revision=revision, token=token, local_files_only=local_files_only
    )
    config = read_config(folder / CONFIG_FILE)
    net = build_from_config(config)
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"{weights} not found: the pretrained folder {folder} lacks its weights")
    try:
        state = load_file(str(weights), device=str(map_location))
    except Exception as err:  # safetensors raises its own error types for a damaged header or short file
        raise PretrainedFormatError(
            f"{weights} is not a readable safetensors file ({err}); re-export it"
        ) from err
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise PretrainedFormatError(
            f"{weights} does not fit the network {folder / CONFIG_FILE} describes: {str(err)[:600]}"
        ) from err
    return net.to(map_location).deploy()


def resolve_folder(
    path_or_repo_id: str | os.PathLike[str],
    *,
    revision: str | None = None,
    token: str | None = None,
    local_files_only: bool = False,
) -> Path:
    """A local folder as is; otherwise a Hub repository id, downloaded (config, weights, card only) to the cache."""
    path = Path(path_or_repo_id).expanduser()
    if path.is_dir():
        return path
    text = str(path_or_repo_id)
    if path.exists() or text.startswith((".", "/", "~")) or text.count("/") != 1:
        raise FileNotFoundError(
            f"{text} is neither a pretrained folder (with {CONFIG_FILE} and {WEIGHTS_FILE}) nor a Hub repository id "
            "like 'user/name'"
        )
    from huggingface_hub import snapshot_download

    return Path(
        snapshot_download(
            repo_id=text,
            revision=revision,
            token=token,
            allow_patterns=[CONFIG_FILE, WEIGHTS_FILE, CARD_FILE],
            local_files_only=local_files_only,
        )
    )


# ---------------------------------------------------------------------------------------------- model card
def model_card(net: BEVNet, config: Mapping[str, Any], card: ModelCardInfo | None = None) -> str:
    """The model card text (YAML metadata + Markdown) rendered by ``huggingface_hub.ModelCard``."""
    from huggingface_hub import ModelCard, ModelCardData

    card = card or ModelCardInfo()
    metrics = dict(card.metrics or {})
    parts = net.param_breakdown()
    params = sum(parts.values())
    data = ModelCardData(
        library_name="bev360",
        license="mit" if card.synthetic_data else "other",
        license_name=None if card.synthetic_data else "dur360bev-unconfirmed",
        tags=list(TAGS),
        pipeline_tag="image-segmentation",
    )
    names = {
        "iou_100": "IoU_100 (100 m square)",
        "iou_50": "IoU_50 (50 m square)",
        "iou_20": "IoU_20 (20 m square)",
    }
    rows = [(label, _fmt(metrics.get(key))) for key, label in names.items()]
    rows.append(("efficiency score (IoU_100 per million parameters)", _fmt(metrics.get("eff_score"), 3)))
    backbone = config.get("backbone") or {}
    sampler = config.get("sampler") or {}
    neck = config.get("neck") or {}
    grid = config["grid"]
    text = ModelCard.from_template(
        data,
        template_path=str(_TEMPLATE),
        backbone=backbone.get("name", "?"),
        sampler=str(sampler.get("_target_", "?")).rsplit(".", 1)[-1],
        neck=str(neck.get("_target_", "default")).rsplit(".", 1)[-1] if neck else "the sampler's default",
        params=params,
        params_m=f"{params / 1e6:.3f}",
        parts=[(name, f"{count / 1e6:.3f}") for name, count in parts.items()],
        grid=f"{grid['rows']} × {grid['cols']} cells at {grid['resolution']} m (±{grid['rows'] * grid['resolution'] / 2:g} m)",
        image_size="×".join(str(v) for v in config["image_size"]) if config.get("image_size") else "640×1280",
        lattice_stride=config.get("lattice_stride") or 1,
        metric_rows=rows,
        stage=card.stage or "(not recorded)",
        training_data=card.training_data or "not recorded",
        licence=(
            "MIT, as bev360: trained on its synthetic set only"
            if card.synthetic_data
            else "not confirmed: trained on data outside bev360 (the Dur360BEV dataset's licence is not confirmed); "
            "check the training data's terms before redistributing these weights"
        ),
        command=card.command or "not recorded",
        source=card.source or "not recorded",
        extra=list(card.extra.items()),
    )
    return str(text)


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "not recorded"
    return f"{float(value):.{digits}f}"


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
