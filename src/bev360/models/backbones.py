"""Image backbones: timm feature extractors truncated after the stride-16 stage.

Facts: docs/reference.md (#dense-image-encoder-and-neck: ResNet-101 to layer3; #efficientnet-backbone:
EfficientNet-b4 stem + blocks 0–21; #input-normalisation; #parameter-counts).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, cast

import timm
import torch
from timm.layers import DropPath
from timm.models import FeatureInfo
from torch import Tensor, nn

#: Per-channel statistics of the Dur360BEV images used by the dense reference
#: (docs/reference.md#input-normalisation).
DUR360BEV_MEAN = (0.2941, 0.3056, 0.3148)
DUR360BEV_STD = (0.3561, 0.3668, 0.3749)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Stochastic-depth rate of the reference EfficientNet, linear in the kept block index
#: (docs/reference.md#efficientnet-backbone).
EFFICIENTNET_DROP_PATH = 0.2
#: BatchNorm of the reference EfficientNet library (PyTorch momentum convention),
#: docs/reference.md#quirk-efficientnet-batchnorm-settings.
EFFICIENTNET_REFERENCE_BN = {"bn_momentum": 0.01, "bn_eps": 1e-3}

#: "reference" stands for the reference's choice per family (docs/reference.md#quirk-no-imagenet-normalisation).
NORMALIZATIONS = ("imagenet", "dur360bev", "center", "none", "reference")
Normalize = Literal["imagenet", "dur360bev", "center", "none", "reference"]


@dataclass(frozen=True)
class _Spec:
    family: str  # "resnet" or "efficientnet"
    channels: tuple[int, int]


#: Supported names → family and (stride-8, stride-16) channel widths.
BACKBONES: dict[str, _Spec] = {
    "resnet101": _Spec("resnet", (512, 1024)),
    "resnet18": _Spec("resnet", (128, 256)),
    "efficientnet_b4": _Spec("efficientnet", (56, 160)),
    "efficientnet_b0": _Spec("efficientnet", (40, 112)),
}


def resolve_normalize(name: str, normalize: str | None) -> str:
    """Resolve ``normalize="reference"`` to the reference's choice: dur360bev for ResNets, center for EfficientNets."""
    normalize = "none" if normalize is None else normalize
    if normalize not in NORMALIZATIONS:
        raise ValueError(f"Backbone normalize={normalize!r} is unknown; use one of {NORMALIZATIONS}")
    if normalize != "reference":
        return normalize
    return "dur360bev" if BACKBONES[name].family == "resnet" else "center"


class Backbone(nn.Module):
    """timm feature extractor returning [stride-8, stride-16] maps of a (B, 3, H, W) image in [0, 1].

    Args:
        name: one of ``BACKBONES`` (resnet101, efficientnet_b4, resnet18, efficientnet_b0).
        pretrained: None (random init), a local state-dict file, or "hub" (timm download; opt-in).
        normalize: "imagenet" | "dur360bev" | "center" (x − 0.5) | "none" | "reference" (the reference's choice
            for the family, see ``resolve_normalize``; docs/reference.md#quirk-no-imagenet-normalisation).
        reference_batchnorm: EfficientNet BatchNorm momentum 0.01, eps 1e-3 as the reference library; False keeps
            timm's 0.1 / 1e-5, which its hub weights were trained with (#quirk-efficientnet-batchnorm-settings).
            No effect on ResNets.
        drop_path_rate: EfficientNet stochastic depth, block i of the n kept blocks gets rate·i/n (as the
            reference, 0.2·i/22 for b4); ignored for ResNets, which the reference trains without it.
    """

    strides = (8, 16)
    mean: Tensor
    std: Tensor

    def __init__(
        self,
        name: str,
        pretrained: str | None = None,
        normalize: Normalize = "imagenet",
        reference_batchnorm: bool = False,
        drop_path_rate: float = EFFICIENTNET_DROP_PATH,
    ) -> None:
        super().__init__()
        if name not in BACKBONES:
            raise ValueError(f"Backbone name={name!r} is unknown; use one of {sorted(BACKBONES)}")
        spec = BACKBONES[name]
        self.name = name
        self.family = spec.family
        self.normalize = resolve_normalize(name, normalize)
        self.reference_batchnorm = bool(reference_batchnorm)
        hub = pretrained == "hub"
        kwargs: dict = {"features_only": True, "out_indices": (2, 3), "pretrained": hub}
        if spec.family == "efficientnet" and self.reference_batchnorm:
            kwargs.update(EFFICIENTNET_REFERENCE_BN)
        body = timm.create_model(name, **kwargs)
        if spec.family == "efficientnet":
            self._truncate_efficientnet(body, drop_path_rate)
        self.body = body
        self.channels: tuple[int, int] = tuple(_feature_info(body).channels())
        if self.channels != spec.channels:
            raise RuntimeError(f"timm {name} gave channels {self.channels}, expected {spec.channels}")
        mean, std = _stats(self.normalize)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        if pretrained is not None and not hub:
            self.load_weights(pretrained)

    def _truncate_efficientnet(self, body: nn.Module, drop_path_rate: float) -> None:
        # timm builds all 7 stages and runs them; keep stem + stages 0–4 (the stride-16 stage is the last needed).
        feature_info = _feature_info(body)
        last = int(feature_info.module_name()[-1].split(".")[1])
        blocks = body.blocks
        assert isinstance(blocks, nn.Sequential)  # timm's EfficientNetFeatures: a Sequential of stages
        body.blocks = blocks = blocks[: last + 1]
        self._block_ends = [int(m.split(".")[1]) for m in feature_info.module_name()]
        for attr in ("conv_head", "bn2", "global_pool", "classifier"):
            if hasattr(body, attr):
                delattr(body, attr)
        kept = [blk for stage in blocks for blk in cast(nn.Sequential, stage)]
        for i, blk in enumerate(kept):
            if not hasattr(blk, "drop_path"):
                raise RuntimeError(
                    f"timm block {type(blk).__name__} has no drop_path; unsupported timm version"
                )
            rate = drop_path_rate * i / len(kept)
            blk.drop_path = DropPath(rate) if rate > 0 else nn.Identity()

    def load_weights(self, path: str | Path) -> None:
        """Load a local state dict (timm/torchvision key names; extra keys such as later stages are ignored)."""
        path = Path(path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"Backbone weights file {path} does not exist; pass an existing state-dict file, "
                "pretrained=null for random init, or pretrained=hub to download timm's weights"
            )
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, Mapping):
            for key in ("state_dict", "model"):
                if key in state and isinstance(state[key], Mapping):
                    state = state[key]
        if not isinstance(state, Mapping):
            raise ValueError(f"Backbone weights file {path} holds a {type(state).__name__}, not a state dict")
        state = {_strip_prefix(k): v for k, v in state.items()}
        wanted = self.body.state_dict()
        missing = sorted(k for k in wanted if k not in state)
        if missing:
            raise KeyError(
                f"Backbone weights file {path} lacks {len(missing)} keys of the truncated {self.name} "
                f"(first: {missing[:5]}); save the state dict of a timm/torchvision {self.name}"
            )
        bad = [k for k in wanted if tuple(state[k].shape) != tuple(wanted[k].shape)]
        if bad:
            raise ValueError(
                f"Backbone weights file {path}: shape mismatch for {bad[:5]} "
                f"(e.g. {bad[0]}: file {tuple(state[bad[0]].shape)} vs model {tuple(wanted[bad[0]].shape)})"
            )
        self.body.load_state_dict({k: state[k] for k in wanted}, strict=True)

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, 3, H, W) image in [0, 1] → [f8 (B, C8, H/8, W/8), f16 (B, C16, H/16, W/16)]."""
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"Backbone expects (B, 3, H, W) images, got {tuple(x.shape)}")
        if x.shape[-2] % 16 or x.shape[-1] % 16:
            raise ValueError(f"Backbone input H, W must be divisible by 16, got {tuple(x.shape[-2:])}")
        x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        if self.family == "resnet":
            return list(self.body(x))
        # timm's EfficientNetFeatures (nn.Module.__getattr__ types its submodules as Tensor | Module).
        body = self.body
        x = cast(nn.Module, body.bn1)(cast(nn.Module, body.conv_stem)(x))
        feats = []
        for i, stage in enumerate(cast(nn.Sequential, body.blocks)):
            x = stage(x)
            if i in self._block_ends:
                feats.append(x)
        return feats


def _feature_info(body: nn.Module) -> FeatureInfo:
    """The ``feature_info`` of a timm ``features_only`` model."""
    info = body.feature_info
    assert isinstance(info, FeatureInfo)
    return info


def _stats(normalize: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    if normalize == "imagenet":
        return IMAGENET_MEAN, IMAGENET_STD
    if normalize == "dur360bev":
        return DUR360BEV_MEAN, DUR360BEV_STD
    if normalize == "center":
        return (0.5, 0.5, 0.5), (1.0, 1.0, 1.0)
    return (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)


def _strip_prefix(key: str) -> str:
    for prefix in ("module.", "body.", "backbone."):
        if key.startswith(prefix):
            key = key[len(prefix) :]
    return key
