"""The SyncBatchNorm conversion `trainer=ddp` configures keeps every network's outputs, sparse and timm layers too."""

from __future__ import annotations

import copy
from typing import Any

import lightning as L
import pytest
import torch
from hydra.utils import instantiate
from timm.layers import BatchNormAct2d
from timm.layers.norm_act import SyncBatchNormAct
from torch import nn

from bev360.config import compose_config
from bev360.models.backbones import Backbone
from bev360.models.net import build_net
from bev360.models.sparse import SparseBatchNorm
from bev360.models.sync_batchnorm import TimmSyncBatchNorm, sync_capable_device

GRID = ["grid.rows=40", "grid.cols=40", "grid.resolution=2.5"]
SMALL_CF = ["model.sampler.n_coarse=200", "model.sampler.n_anchor=8", "model.sampler.n_fine=200"]
IMAGE = (64, 128)


def ddp_plugin(overrides: tuple[str, ...] = ()) -> TimmSyncBatchNorm:
    """The LayerSync plugin exactly as `trainer=ddp` builds it (its `plugins` node)."""
    cfg = compose_config("train", ["trainer=ddp", *overrides])
    (plugin,) = [instantiate(node) for node in cfg.trainer.plugins]
    assert isinstance(plugin, TimmSyncBatchNorm)
    return plugin


def net_from_config(overrides: list[str]) -> nn.Module:
    """The network a train config builds, on a 40 × 40 grid (small pillar budgets for coarse/fine)."""
    cfg = compose_config("train", [*overrides, *GRID])
    if "CoarseFineSampler" in cfg.model.sampler._target_:
        cfg = compose_config("train", [*overrides, *GRID, *SMALL_CF])
    return build_net(cfg.model, cfg.grid, cfg.camera)


def randomize_norms(model: nn.Module, seed: int = 0) -> None:
    """Non-trivial affine parameters and running statistics in every BatchNorm (fresh ones are identities)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                m.weight.copy_(1.0 + 0.2 * torch.randn(n, generator=g))
                m.bias.copy_(0.2 * torch.randn(n, generator=g))
                m.running_mean.copy_(0.1 * torch.randn(n, generator=g))
                m.running_var.copy_(0.5 + torch.rand(n, generator=g))


def classes(model: nn.Module) -> dict[str, type]:
    return {name: type(m) for name, m in model.named_modules()}


def outputs(model: nn.Module, x: torch.Tensor) -> dict[str, torch.Tensor] | list[torch.Tensor]:
    model.eval()
    with torch.no_grad():
        return model(x)


def assert_same_outputs(a: Any, b: Any) -> None:
    items = a.items() if isinstance(a, dict) else enumerate(a)
    for k, v in items:
        assert torch.equal(v, b[k]), k


def check_conversion_keeps_eval_outputs(
    model: nn.Module, x: torch.Tensor, plugin: TimmSyncBatchNorm | None = None
) -> tuple[dict[str, torch.Tensor] | list[torch.Tensor], nn.Module]:
    """Convert a deep copy with the ddp plugin; eval outputs must be identical and no norm-act layer stripped."""
    randomize_norms(model)
    before = outputs(model, x)
    n_bn = sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())
    n_act = sum(isinstance(m, BatchNormAct2d) for m in model.modules())
    converted = (plugin or ddp_plugin()).apply(copy.deepcopy(model))
    syncs = [m for m in converted.modules() if isinstance(m, nn.SyncBatchNorm)]
    assert n_bn > 0 and len(syncs) == n_bn  # every BatchNorm converted...
    assert (
        sum(isinstance(m, SyncBatchNormAct) for m in syncs) == n_act
    )  # ...norm-act layers keeping their act
    assert sum(p.numel() for p in converted.parameters()) == sum(p.numel() for p in model.parameters())
    assert converted.state_dict().keys() == model.state_dict().keys()
    assert_same_outputs(before, outputs(converted, x))
    return before, converted


# ---------------------------------------------------------------------- the configured plugin
def test_trainer_ddp_hands_the_conversion_to_our_plugin() -> None:
    cfg = compose_config("train", ["trainer=ddp", "trainer.accelerator=cpu", "trainer.strategy=ddp_spawn"])
    assert cfg.trainer.sync_batchnorm is True
    trainer = instantiate(cfg.trainer, logger=False, enable_progress_bar=False)
    layer_sync = trainer.strategy._layer_sync
    assert isinstance(layer_sync, TimmSyncBatchNorm) and layer_sync.enabled
    # trainer.sync_batchnorm=false still switches synchronisation off: the plugin becomes a no-op.
    off = ddp_plugin(("trainer.sync_batchnorm=false",))
    assert not off.enabled
    net = nn.Sequential(nn.BatchNorm2d(3))
    assert type(off.apply(net)[0]) is nn.BatchNorm2d


def test_torch_conversion_would_break_both_kinds_of_layer() -> None:
    """Why the plugin exists: torch's conversion swaps SparseBatchNorm's child only, but strips timm's activations."""
    net = nn.Sequential(SparseBatchNorm(4), BatchNormAct2d(4, act_layer=nn.SiLU))
    converted = nn.SyncBatchNorm.convert_sync_batchnorm(copy.deepcopy(net))
    assert type(converted[0]) is SparseBatchNorm and type(converted[0].norm) is nn.SyncBatchNorm
    assert type(converted[1]) is nn.SyncBatchNorm  # plain: its act child is never called
    x = torch.randn(2, 4, 3, 3)
    net.eval(), converted.eval()
    assert not torch.equal(net[1](x), converted[1](x))
    ours = ddp_plugin().apply(copy.deepcopy(net))
    assert type(ours[0].norm) is nn.SyncBatchNorm and type(ours[1]) is SyncBatchNormAct
    ours.eval()
    assert torch.equal(net[1](x), ours[1](x))


# ---------------------------------------------------------------------- eval outputs before / after
@pytest.mark.parametrize("name", ["resnet18", "efficientnet_b0"])
def test_conversion_keeps_small_backbone_outputs(name: str) -> None:
    torch.manual_seed(0)
    check_conversion_keeps_eval_outputs(Backbone(name), torch.rand(2, 3, *IMAGE))


@pytest.mark.parametrize("experiment", ["paper_dense_rn101", "paper_coarse_fine_enb4"])
def test_conversion_keeps_paper_network_outputs(experiment: str) -> None:
    torch.manual_seed(0)
    net = net_from_config([f"experiment={experiment}"])
    plugin = ddp_plugin()
    image = torch.rand(1, 3, *IMAGE)
    before, converted = check_conversion_keeps_eval_outputs(net, image, plugin)
    if experiment == "paper_coarse_fine_enb4":
        sparse = [m for m in converted.modules() if isinstance(m, SparseBatchNorm)]
        assert sparse and all(type(m.norm) is nn.SyncBatchNorm for m in sparse)
    # revert (what Lightning calls when fitting ends) restores every class, with the same tensors and outputs.
    tensors = {n: t.data_ptr() for n, t in converted.state_dict(keep_vars=True).items()}
    reverted = plugin.revert(converted)
    assert classes(reverted) == classes(net)
    assert {n: t.data_ptr() for n, t in reverted.state_dict(keep_vars=True).items()} == tensors
    assert_same_outputs(before, outputs(reverted, image))


def test_converted_coarse_fine_model_trains_like_the_original_without_a_process_group() -> None:
    # SyncBatchNorm in training falls back to plain batch norm when no process group is initialised (with one, it
    # would refuse CPU tensors: why the plugin does not convert on a CPU trainer).
    assert not torch.distributed.is_initialized()
    torch.manual_seed(0)
    # The coarse/fine sampler on the small EfficientNet: sparse BNs and timm norm-act layers, at a fraction of b4's
    # cost (the paper pair's conversion is checked in eval above).
    net = net_from_config(["sampler=coarse_fine", "backbone=efficientnet_b0"])
    assert any(isinstance(m, BatchNormAct2d) for m in net.modules())
    converted = ddp_plugin().apply(copy.deepcopy(net))
    image = torch.rand(2, 3, *IMAGE)
    results = []
    for model in (net, converted):
        model.train()
        torch.manual_seed(1)  # same pillars and drop paths in both
        out = model(image)
        (out["seg"].sum() + out["offset"].abs().sum()).backward()
        results.append((out, model))
    (out_a, a), (out_b, b) = results
    assert_same_outputs({k: v.detach() for k, v in out_a.items()}, {k: v.detach() for k, v in out_b.items()})
    stats_a = dict(a.named_buffers())
    for name, buf in b.named_buffers():
        assert torch.equal(buf, stats_a[name]), name  # running statistics updated alike
    grads_a = {n: p.grad for n, p in a.named_parameters()}
    grads_b = {n: p.grad for n, p in b.named_parameters()}
    assert {n for n, g in grads_a.items() if g is None} == {n for n, g in grads_b.items() if g is None}
    # CPU backward accumulates in a thread-dependent order (two runs of one model differ in the last bits), so the
    # gradients are compared as one vector, to rounding.
    ga = torch.cat([g.flatten() for g in grads_a.values() if g is not None])
    gb = torch.cat([grads_b[n].flatten() for n, g in grads_a.items() if g is not None])
    assert float((ga - gb).norm()) <= 1e-5 * float(ga.norm())


# ---------------------------------------------------------------------- CPU trainers, revert fallbacks
class _Tiny(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.bn = nn.BatchNorm2d(3)


def test_plugin_leaves_a_model_on_a_cpu_trainer_unconverted_with_a_warning() -> None:
    assert not sync_capable_device(torch.device("cpu")) and sync_capable_device(torch.device("cuda", 0))
    module = _Tiny()
    module.trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False)
    with pytest.warns(UserWarning, match="cannot synchronise cpu"):
        out = ddp_plugin().apply(module)
    assert out is module and type(module.bn) is nn.BatchNorm2d


def test_revert_of_layers_it_did_not_convert_keeps_their_behaviour() -> None:
    net = nn.Sequential(nn.BatchNorm1d(4), BatchNormAct2d(4, act_layer=nn.SiLU))
    randomize_norms(net)
    converted = ddp_plugin().apply(copy.deepcopy(net))
    reverted = TimmSyncBatchNorm().revert(converted)  # another instance: no record of the classes
    assert not any(isinstance(m, nn.SyncBatchNorm) for m in reverted.modules())
    assert type(reverted[1]) is BatchNormAct2d and isinstance(reverted[1].act, nn.SiLU)
    net.eval(), reverted.eval()
    x = torch.randn(2, 4)
    assert torch.equal(net[0](x), reverted[0](x))
    y = torch.randn(2, 4, 3, 3)
    assert torch.equal(net[1](y), reverted[1](y))
