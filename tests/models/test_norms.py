"""InstanceNorm2d: nn.InstanceNorm2d's numbers, with a channels_last CPU input kept channels_last."""

from __future__ import annotations

import copy

import pytest
import torch
from hydra.utils import instantiate
from torch import nn

from bev360.config import compose_config
from bev360.models.heads import DenseHeads
from bev360.models.necks import AGPNeck, UpsampleConcatNeck
from bev360.models.norms import InstanceNorm2d
from bev360.models.samplers.dense import BEVUNet

CL = torch.channels_last


@pytest.mark.parametrize("affine", [False, True])
def test_matches_torch_instance_norm_in_both_layouts(affine: bool) -> None:
    torch.manual_seed(0)
    ours, ref = InstanceNorm2d(6, affine=affine), nn.InstanceNorm2d(6, affine=affine)
    ours.channels_last_fast_path = True
    if affine:
        with torch.no_grad():
            ours.weight.copy_(torch.rand(6) + 0.5)
            ours.bias.copy_(torch.randn(6))
        ref.load_state_dict(ours.state_dict())
    assert ours.state_dict().keys() == ref.state_dict().keys()
    x = torch.randn(3, 6, 7, 9) * 4 + 2
    y = ours(x)
    assert y.is_contiguous() and torch.equal(y, ref(x))  # NCHW: the very same op
    y_cl = ours(x.contiguous(memory_format=CL))
    assert y_cl.is_contiguous(memory_format=CL) and not y_cl.is_contiguous()
    assert not ref(x.contiguous(memory_format=CL)).is_contiguous(memory_format=CL)  # what it fixes
    torch.testing.assert_close(y_cl, ref(x), rtol=1e-5, atol=1e-5)


def _plain(module: nn.Module) -> nn.Module:
    """A copy of ``module`` with torch's InstanceNorm2d in place of ours."""
    module = copy.deepcopy(module)
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, InstanceNorm2d):
                setattr(parent, name, nn.InstanceNorm2d(child.num_features, child.eps))
    return module


@pytest.mark.parametrize(
    ("module", "inputs"),
    [
        (AGPNeck((40, 112)), ([torch.randn(1, 40, 8, 16), torch.randn(1, 112, 4, 8)],)),
        (
            UpsampleConcatNeck((40, 112), mid_channels=32),
            ([torch.randn(1, 40, 8, 16), torch.randn(1, 112, 4, 8)],),
        ),
        (DenseHeads(16), (torch.randn(1, 16, 12, 12),)),
        (BEVUNet(16), (torch.randn(1, 16, 16, 16),)),
    ],
    ids=["agp", "upsample_concat", "dense_heads", "bev_unet"],
)
def test_dense_modules_keep_channels_last_through_every_norm(module: nn.Module, inputs: tuple) -> None:
    torch.manual_seed(0)
    module = module.to(memory_format=CL).eval()
    cl = [[t.contiguous(memory_format=CL) for t in x] if isinstance(x, list) else x.contiguous(memory_format=CL)
          for x in inputs]  # fmt: skip
    layouts: list[bool] = []
    for m in module.modules():
        if isinstance(m, InstanceNorm2d):
            m.channels_last_fast_path = True
            m.register_forward_hook(lambda _m, _i, out: layouts.append(out.is_contiguous(memory_format=CL)))
    with torch.no_grad():
        got = module(*cl)
        want = _plain(module)(*inputs)
    assert layouts and all(layouts)
    got, want = (got, want) if isinstance(got, dict) else ({"y": got}, {"y": want})
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-4)


def test_the_fast_path_is_off_by_default_so_the_plain_kernel_runs_bit_for_bit() -> None:
    torch.manual_seed(0)
    ours, ref = InstanceNorm2d(6, affine=True), nn.InstanceNorm2d(6, affine=True)
    ref.load_state_dict(ours.state_dict())
    x = (torch.randn(2, 6, 7, 9) * 3 + 1).contiguous(memory_format=CL)
    assert torch.equal(ours(x), ref(x))


@pytest.mark.parametrize("fast", [False, True])
def test_the_lit_module_sets_the_fast_path_on_every_norm_from_its_flag(fast: bool) -> None:
    cfg = compose_config("train", ["experiment=quickstart", f"model.fast_instance_norm={str(fast).lower()}"])
    module = instantiate(cfg.model)
    norms = [m for m in module.net.modules() if isinstance(m, InstanceNorm2d)]
    assert norms and all(m.channels_last_fast_path is fast for m in norms)
    assert module.hparams["fast_instance_norm"] is fast
