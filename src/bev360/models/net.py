"""BEVNet: backbone → neck → sampler, assembled from modules or Hydra partials."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.models.hub import part_configs

if TYPE_CHECKING:
    from bev360.models.hub import ModelCardInfo


class BEVNet(nn.Module):
    """Image (B, 3, H, W) in [0, 1] → dict(seg, center, offset, mask) on the BEV grid.

    Args:
        backbone: a module with ``channels = (C8, C16)`` returning [f8, f16] (or a Hydra config of one).
        sampler: callable completed with ``in_channels=, grid=, camera=`` (a Hydra ``_partial_`` node), or a
            ready module.
        neck: callable completed with ``in_channels=backbone.channels``, a ready module, or None for the
            sampler class's ``default_neck``.
        grid, camera: BEV lattice and camera (defaults: the reference 200 × 200 grid and 203° camera).
        rand_flip: the reference's random horizontal image flip, undone on the neck output
            (docs/reference.md#random-flips); None → follow the sampler's ``bev_flips`` switch (the dense
            sampler's, docs/reference.md#quirk-flips-active-at-eval). Active in train and eval, as the reference.
    """

    backbone: nn.Module
    neck: nn.Module
    sampler: nn.Module
    #: The architecture parts of the config it was built from (``build_net``); None for a net of ready modules.
    part_configs: dict[str, Any] | None
    #: Input (H, W) the network was trained at, when known (``config.json``, the checkpoint's ``data.image_size``).
    image_size: tuple[int, int] | None

    def __init__(
        self,
        backbone: nn.Module | Mapping,
        sampler: Callable[..., nn.Module] | nn.Module,
        neck: Callable[..., nn.Module] | nn.Module | None = None,
        grid: BEVGrid | None = None,
        camera: DualFisheyeCamera | None = None,
        rand_flip: bool | None = None,
        out_grid: BEVGrid | None = None,
    ) -> None:
        super().__init__()
        self.grid = grid if grid is not None else BEVGrid()
        self.out_grid = out_grid if out_grid is not None else self.grid
        self.upsample = _upsample_factor(self.grid, self.out_grid)
        self.camera = camera if camera is not None else DualFisheyeCamera()
        backbone_module: nn.Module = backbone if isinstance(backbone, nn.Module) else _instantiate(backbone)
        if not hasattr(backbone_module, "channels"):
            raise TypeError(
                f"BEVNet backbone {type(backbone_module).__name__} needs a `channels` (C8, C16) attribute"
            )
        self.backbone = backbone_module
        # A plain attribute, not a submodule or buffer (which is all nn.Module.__getattr__'s typing knows).
        channels = tuple(cast(Sequence[int], backbone_module.channels))
        neck_module: nn.Module
        if neck is None:
            neck_module = _sampler_class(sampler).default_neck(channels)
        elif isinstance(neck, nn.Module):
            neck_module = neck
        else:
            neck_module = neck(in_channels=channels)
        self.neck = neck_module
        if not hasattr(neck_module, "out_channels"):
            raise TypeError(f"BEVNet neck {type(neck_module).__name__} needs an `out_channels` attribute")
        sampler_module = (
            sampler
            if isinstance(sampler, nn.Module)
            else sampler(in_channels=neck_module.out_channels, grid=self.grid, camera=self.camera)
        )
        self.sampler = sampler_module
        self.rand_flip = (
            bool(getattr(sampler_module, "bev_flips", False)) if rand_flip is None else bool(rand_flip)
        )
        self.part_configs = None
        self.image_size = None

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        """(B, 3, H, W) in [0, 1], H and W divisible by 16 → dict(seg, center, offset, mask), each (B, ·, R, C)."""
        flip = None
        if self.rand_flip:
            # Per-sample coin; the feature map is flipped back right after the neck, so geometry is unchanged.
            flip = (torch.rand(image.shape[0], device=image.device) < 0.5).view(-1, 1, 1, 1)
            image = torch.where(flip, image.flip(-1), image)
        feats = self.neck(self.backbone(image))  # (B, 128, H/8, W/8)
        if flip is not None:
            feats = torch.where(flip, feats.flip(-1), feats)
        out = self.sampler(feats)  # on self.grid
        return out if self.upsample == 1 else upsample_outputs(out, self.upsample)

    def deploy(self) -> BEVNet:
        """Evaluation mode with the random flips off (``rand_flip``, the sampler's ``bev_flips``): a deterministic
        function of the image, as inference and export need. Returns ``self``."""
        self.eval()
        self.rand_flip = False
        if hasattr(self.sampler, "bev_flips"):
            setattr(self.sampler, "bev_flips", False)  # noqa: B010  (a plain attribute, not a submodule)
        return self

    @property
    def arch_config(self) -> dict[str, Any]:
        """The ``config.json`` of this network (``bev360.models.hub``); needs a net built by ``build_net``."""
        from bev360.models.hub import arch_config

        return arch_config(self)

    def save_pretrained(
        self,
        save_directory: str | Path,
        *,
        card: ModelCardInfo | None = None,
        push_to_hub: bool = False,
        repo_id: str | None = None,
        token: str | None = None,
        private: bool | None = None,
    ) -> Path:
        """Write ``model.safetensors``, ``config.json`` and the model card ``README.md`` (``bev360.models.hub``)."""
        from bev360.models.hub import save_pretrained

        return save_pretrained(
            self,
            save_directory,
            card=card,
            push_to_hub=push_to_hub,
            repo_id=repo_id,
            token=token,
            private=private,
        )

    @classmethod
    def from_pretrained(
        cls,
        path_or_repo_id: str | Path,
        *,
        revision: str | None = None,
        token: str | None = None,
        map_location: str | torch.device = "cpu",
        local_files_only: bool = False,
    ) -> BEVNet:
        """An eval-ready network from a pretrained folder or Hub repository id (``save_pretrained``'s layout).

        ``net(image)`` with ``image`` (B, 3, H, W) in [0, 1] at ``net.image_size`` returns a dict whose ``seg``
        holds the vehicle logits (B, 1, R, C). ``config.json`` is data: every ``_target_`` in it is checked
        against ``bev360.registry`` before anything is built.
        """
        from bev360.models.hub import from_pretrained

        return from_pretrained(
            path_or_repo_id,
            revision=revision,
            token=token,
            map_location=map_location,
            local_files_only=local_files_only,
        )

    def param_breakdown(self) -> dict[str, int]:
        """Parameter count per part: backbone, neck, sampler (decoder and heads included)."""
        return {
            name: sum(p.numel() for p in part.parameters())
            for name, part in (("backbone", self.backbone), ("neck", self.neck), ("sampler", self.sampler))
        }


def _upsample_factor(lattice: BEVGrid, out_grid: BEVGrid) -> int:
    """Integer factor from the sampler's lattice to the output grid; both must cover the same square."""
    if lattice.extent_m != out_grid.extent_m:
        raise ValueError(
            f"the model lattice covers ±{lattice.extent_m} m but the output grid ±{out_grid.extent_m} m: "
            "model.lattice must span the same area as grid (rows × resolution)"
        )
    factor = lattice.resolution / out_grid.resolution
    if abs(factor - round(factor)) > 1e-9 or round(factor) < 1:
        raise ValueError(
            f"model.lattice resolution {lattice.resolution} m must be a whole multiple of grid.resolution "
            f"{out_grid.resolution} m"
        )
    return int(round(factor))


def upsample_outputs(out: dict[str, Tensor], factor: int) -> dict[str, Tensor]:
    """Outputs on a coarse lattice → the ``factor``× finer output grid (offsets are in cells, so they scale)."""

    def up(x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=factor, mode="bilinear", align_corners=False)

    return {
        "seg": up(out["seg"]),
        "center": up(out["center"]),
        "offset": up(out["offset"]) * factor,
        "mask": F.interpolate(out["mask"].float(), scale_factor=factor, mode="nearest") > 0.5,
    }


def build_net(
    model_cfg: Any, grid: BEVGrid | Mapping | None, camera: DualFisheyeCamera | Mapping | None
) -> BEVNet:
    """Build a BEVNet from the Hydra ``model`` node (``backbone``, ``sampler`` partial, optional ``neck``).

    ``model.lattice_stride`` / ``model.lattice_heights`` give the sampler's lattice (``grid`` coarsened), whose
    outputs are upsampled to ``grid``, as in training.
    """
    for key in ("backbone", "sampler"):
        if _get(model_cfg, key) is None:
            raise KeyError(f"model config lacks `model.{key}`; pick one with `{key}=...` on the command line")
    out_grid: BEVGrid | None = (
        _instantiate(grid) if grid is not None and not isinstance(grid, BEVGrid) else grid
    )
    cam: DualFisheyeCamera | None = (
        _instantiate(camera) if camera is not None and not isinstance(camera, DualFisheyeCamera) else camera
    )
    out_grid = out_grid if out_grid is not None else BEVGrid()
    stride = _get(model_cfg, "lattice_stride")
    lattice = out_grid.coarsened(1 if stride is None else stride, _get(model_cfg, "lattice_heights"))
    neck_cfg = _get(model_cfg, "neck")
    net = BEVNet(
        backbone=_instantiate(_get(model_cfg, "backbone")),
        sampler=_instantiate(_get(model_cfg, "sampler")),
        neck=None if neck_cfg is None else _instantiate(neck_cfg),
        grid=lattice,
        camera=cam,
        out_grid=out_grid,
    )
    net.part_configs = part_configs(model_cfg)
    return net


def _get(cfg: Any, key: str) -> Any:
    return cfg.get(key) if hasattr(cfg, "get") else getattr(cfg, key, None)


def _instantiate(cfg: Any) -> Any:
    from hydra.utils import instantiate

    return instantiate(cfg)


def _sampler_class(sampler: Any) -> Any:
    """The class behind a sampler partial (``functools.partial.func``) or the callable itself."""
    cls = sampler.func if isinstance(sampler, functools.partial) else sampler
    if not hasattr(cls, "default_neck"):
        raise TypeError(
            f"sampler {cls!r} has no `default_neck`; pass neck= explicitly (e.g. `neck=agp` on the command line)"
        )
    return cls
