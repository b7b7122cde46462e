"""BEVNet and build_net: assembly from partials, default necks, parameter counts, flips, gradients, Hydra."""

from __future__ import annotations

import functools

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from bev360.config import compose_config
from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.models import AGPNeck, Backbone, BEVNet, DenseSampler, UpsampleConcatNeck, build_net
from bev360.models.backbones import BACKBONES

SMALL = BEVGrid(rows=40, cols=40, resolution=2.5)


def _small_net(name: str = "resnet18", **kwargs) -> BEVNet:
    return BEVNet(Backbone(name), functools.partial(DenseSampler), grid=SMALL, **kwargs)


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_dense_output_shapes_with_every_backbone(name: str) -> None:
    torch.manual_seed(0)
    net = _small_net(name).eval()
    size = (32, 64) if name in ("resnet101", "efficientnet_b4") else (64, 128)
    with torch.no_grad():
        out = net(torch.rand(1, 3, *size))
    assert isinstance(net.neck, UpsampleConcatNeck)
    assert out["seg"].shape == (1, 1, 40, 40)
    assert out["center"].shape == (1, 1, 40, 40)
    assert out["offset"].shape == (1, 2, 40, 40)
    assert out["mask"].shape == (1, 1, 40, 40) and out["mask"].all()


def test_gradients_reach_the_backbone_through_the_sampler() -> None:
    torch.manual_seed(0)
    net = _small_net().train()
    out = net(torch.rand(2, 3, 32, 64))
    (out["seg"].mean() + out["center"].mean() + out["offset"].abs().mean()).backward()
    grad = net.backbone.body.conv1.weight.grad
    assert grad is not None and grad.abs().sum() > 0


def test_paper_parameter_count_within_one_percent() -> None:
    net = BEVNet(Backbone("resnet101"), functools.partial(DenseSampler), grid=BEVGrid())
    parts = net.param_breakdown()
    total = sum(p.numel() for p in net.parameters())
    assert sum(parts.values()) == total
    # docs/reference.md#dense-parameter-counts per part; the reference's dead `feat` head is left out.
    assert parts == {"backbone": 27_535_424, "neck": 9_502_848, "sampler": 4_846_468}
    from bev360.losses import BEVLoss

    paper_counted = total + sum(p.numel() for p in BEVLoss().parameters())
    assert abs(paper_counted - 42_048_711) / 42_048_711 < 0.01


def test_neck_partial_and_ready_modules() -> None:
    bb = Backbone("resnet18")
    net = BEVNet(bb, functools.partial(DenseSampler), neck=functools.partial(AGPNeck), grid=SMALL)
    assert isinstance(net.neck, AGPNeck) and net.neck.in_channels == bb.channels
    sampler = DenseSampler(128, SMALL, DualFisheyeCamera())
    net2 = BEVNet(Backbone("resnet18"), sampler, neck=AGPNeck((128, 256)), grid=SMALL)
    assert net2.sampler is sampler
    assert net2(torch.rand(1, 3, 32, 64))["seg"].shape == (1, 1, 40, 40)


def test_sampler_without_default_neck_needs_explicit_neck() -> None:
    with pytest.raises(TypeError, match="default_neck"):
        BEVNet(Backbone("resnet18"), lambda **kw: nn.Identity(), grid=SMALL)


def test_channels_last_gives_the_same_outputs() -> None:
    torch.manual_seed(0)
    net = _small_net().eval()
    x = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        ref = net(x)
        net = net.to(memory_format=torch.channels_last)
        out = net(x.contiguous(memory_format=torch.channels_last))
    for key in ("seg", "center", "offset"):
        torch.testing.assert_close(out[key], ref[key], rtol=1e-4, atol=1e-4)


class _PoolBackbone(nn.Module):
    """Flip-equivariant stand-in backbone that records its input."""

    channels = (3, 3)

    def forward(self, x):
        self.seen = x
        return [F.avg_pool2d(x, 8), F.avg_pool2d(x, 16)]


class _PointNeck(nn.Module):
    out_channels = 3

    def __init__(self, in_channels):
        super().__init__()

    def forward(self, feats):
        return feats[0] * 2.0


class _RecordingSampler(nn.Module):
    def __init__(self, in_channels, grid, camera, bev_flips=False):
        super().__init__()
        self.bev_flips = bev_flips

    @classmethod
    def default_neck(cls, in_channels):
        return _PointNeck(in_channels)

    def forward(self, feats):
        self.seen = feats
        return {"seg": feats}


def test_image_flip_is_per_sample_and_undone_after_the_neck() -> None:
    torch.manual_seed(0)
    image = torch.rand(8, 3, 32, 64)
    plain = BEVNet(_PoolBackbone(), functools.partial(_RecordingSampler), grid=SMALL)
    flipping = BEVNet(_PoolBackbone(), functools.partial(_RecordingSampler, bev_flips=True), grid=SMALL)
    assert not plain.rand_flip and flipping.rand_flip  # follows the sampler's switch
    plain(image)
    flipping.eval()(image)  # active in eval too, as the reference
    seen = flipping.backbone.seen
    flipped = [not torch.equal(seen[i], image[i]) for i in range(8)]
    assert any(flipped) and not all(flipped)
    for i in range(8):
        assert torch.equal(seen[i], image[i].flip(-1) if flipped[i] else image[i])
    torch.testing.assert_close(flipping.sampler.seen, plain.sampler.seen)


def test_dense_bev_flips_turn_on_the_image_flip() -> None:
    # docs/reference.md#quirk-flips-active-at-eval
    flips = functools.partial(DenseSampler, bev_flips=True)
    net = BEVNet(Backbone("resnet18"), flips, grid=SMALL)
    assert net.rand_flip and net.sampler.bev_flips
    assert not _small_net().rand_flip and not _small_net().sampler.bev_flips
    overridden = BEVNet(Backbone("resnet18"), flips, grid=SMALL, rand_flip=False)
    assert not overridden.rand_flip and overridden.sampler.bev_flips


def _compose(overrides):
    return compose_config("train", overrides)


@pytest.mark.parametrize(("extra", "neck_cls"), [([], UpsampleConcatNeck), (["neck=agp"], AGPNeck)])
def test_build_net_from_composed_config(extra, neck_cls) -> None:
    from hydra.utils import instantiate

    cfg = _compose(
        ["backbone=resnet18", "sampler=dense", "grid.rows=40", "grid.cols=40", "grid.resolution=2.5"] + extra
    )
    net = build_net(cfg.model, instantiate(cfg.grid), instantiate(cfg.camera))
    assert isinstance(net, BEVNet) and isinstance(net.neck, neck_cls)
    assert isinstance(net.sampler, DenseSampler) and net.sampler.bev_flips is cfg.compat.bev_flips is False
    with torch.no_grad():
        out = net.eval()(torch.rand(1, 3, 32, 64))
    assert out["seg"].shape == (1, 1, 40, 40)


def test_build_net_accepts_grid_and_camera_configs() -> None:
    cfg = _compose(
        ["backbone=resnet18", "grid.rows=40", "grid.cols=40", "grid.resolution=2.5", "compat=paper"]
    )
    net = build_net(cfg.model, cfg.grid, cfg.camera)
    assert net.grid == SMALL
    assert net.rand_flip and net.backbone.normalize == "dur360bev"
    with pytest.raises(KeyError, match="model.sampler"):
        build_net({"backbone": cfg.model.backbone}, None, None)


def test_build_net_samples_on_model_lattice_and_outputs_on_grid() -> None:
    from hydra.utils import instantiate

    cfg = _compose(["experiment=quickstart"])
    net = build_net(cfg.model, instantiate(cfg.grid), instantiate(cfg.camera))
    assert (net.grid.rows, net.grid.resolution) == (100, 1.0)  # the quickstart's sampler lattice
    assert (net.out_grid.rows, net.out_grid.resolution) == (200, 0.5) and net.upsample == 2
    assert net.sampler.grid == net.grid
    with torch.no_grad():
        out = net.eval()(torch.rand(1, 3, 64, 128))
    assert out["seg"].shape == (1, 1, 200, 200)


def _first_param_with_grad(module: nn.Module) -> torch.Tensor:
    first = next(p for p in module.parameters() if p.requires_grad)
    return first.grad


@pytest.mark.parametrize("name", sorted(BACKBONES))
@pytest.mark.parametrize("sampler_name", ["dense", "coarse_fine"])
def test_every_sampler_backbone_combination_trains_and_evaluates(name: str, sampler_name: str) -> None:
    """Shapes in train and eval, gradients into the backbone's first layer, and a bf16 autocast forward."""
    from bev360.models import CoarseFineSampler

    torch.manual_seed(0)
    if sampler_name == "dense":
        sampler = functools.partial(DenseSampler)
    else:  # 1,600 cells: scale the pillar budgets down with the grid
        sampler = functools.partial(CoarseFineSampler, n_coarse=200, n_anchor=8, n_fine=200)
    net = BEVNet(Backbone(name), sampler, grid=SMALL)
    size = (32, 64) if name in ("resnet101", "efficientnet_b4") else (64, 128)
    image = torch.rand(2, 3, *size)

    out = net.train()(image)
    assert out["seg"].shape == (2, 1, 40, 40) and out["offset"].shape == (2, 2, 40, 40)
    if sampler_name == "coarse_fine":
        sampled = out["mask"].sum(dim=(1, 2, 3))
        assert (sampled >= 200).all() and (sampled <= 400).all()  # coarse ∪ fine pillars only
    loss = (out["seg"] * out["mask"]).mean() + out["center"].mean() + out["offset"].abs().mean()
    loss.backward()
    grad = _first_param_with_grad(net.backbone)
    assert grad is not None and grad.abs().sum() > 0

    net.eval()
    with torch.no_grad():
        out = net(image)
        assert out["mask"].all() and out["center"].shape == (2, 1, 40, 40)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = net(image)
    assert torch.isfinite(low["seg"].float()).all()
    assert low["seg"].shape == (2, 1, 40, 40)


def test_coarse_lattice_outputs_are_upsampled_to_the_output_grid() -> None:
    """A 20 × 20 lattice at 5 m predicts on the 40 × 40 grid at 2.5 m; offsets (in cells) scale with it."""
    from bev360.models.net import upsample_outputs

    torch.manual_seed(0)
    coarse = BEVGrid(rows=20, cols=20, resolution=5.0, heights=(-0.875, 0.375, 1.625))
    net = BEVNet(Backbone("resnet18"), functools.partial(DenseSampler), grid=coarse, out_grid=SMALL).eval()
    assert net.upsample == 2
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 128))
    assert out["seg"].shape == (1, 1, 40, 40) and out["offset"].shape == (1, 2, 40, 40)
    assert out["mask"].dtype == torch.bool and out["mask"].all()

    low = {
        "seg": torch.tensor([[[[-1.0, 3.0], [3.0, -1.0]]]]),
        "center": torch.full((1, 1, 2, 2), 0.5),
        "offset": torch.ones(1, 2, 2, 2),
        "mask": torch.tensor([[[[True, False], [False, True]]]]),
    }
    up = upsample_outputs(low, 2)
    assert up["offset"].allclose(torch.full((1, 2, 4, 4), 2.0))  # one coarse cell = two fine cells
    assert up["center"].allclose(torch.full((1, 1, 4, 4), 0.5))
    assert up["mask"][0, 0].tolist() == [[True, True, False, False]] * 2 + [[False, False, True, True]] * 2
    assert (up["seg"][0, 0, :2, :2] < up["seg"][0, 0, :2, 2:]).all()  # bilinear, follows the coarse logits


@pytest.mark.parametrize(
    ("lattice", "message"),
    [
        (BEVGrid(rows=20, cols=20, resolution=2.5), "same area"),
        (BEVGrid(rows=30, cols=30, resolution=100 / 30), "whole multiple"),
    ],
)
def test_lattice_that_does_not_tile_the_output_grid_is_refused(lattice, message) -> None:
    with pytest.raises(ValueError, match=message):
        BEVNet(Backbone("resnet18"), functools.partial(DenseSampler), grid=lattice, out_grid=SMALL)
