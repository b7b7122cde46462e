"""Sparse ops against their dense emulation (docs/reference.md#dense-emulation-of-sparse-ops) on random
masks.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from bev360.models.sparse import (
    DEBUG_CHECKS_ENV,
    SparseBatchNorm,
    SparseInverseConv2d,
    SparseLayout,
    SparseMap,
    SparseMaxPool2d,
    SubMConv2d,
    debug_checks_enabled,
    sparse_add,
    submanifold_conv2d,
)

MODES = ("gather", "dense")


def random_map(
    b: int, h: int, w: int, c: int, density: float, seed: int = 0
) -> tuple[SparseMap, torch.Tensor]:
    """A random sparse map (float64) and its zero-filled dense grid."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(b, 1, h, w, generator=g) < density
    mask[0, 0, 0, 0] = True  # never empty
    layout = SparseLayout.from_mask(mask)
    feats = torch.randn(layout.num_sites, c, generator=g, dtype=torch.float64)
    x = SparseMap(feats, layout)
    return x, x.dense()


# ---------------------------------------------------------------------- dense emulations
# (docs/reference.md#dense-emulation-of-sparse-ops)
def emulate_subm(x: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor, bias=None) -> torch.Tensor:
    k = weight.shape[-1]
    return F.conv2d(x * mask, weight, bias, padding=k // 2) * mask


def emulate_pool(x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    filled = torch.where(mask, x, torch.full_like(x, float("-inf")))
    out_mask = F.max_pool2d(mask.double(), 3, 2, 1) > 0
    out = F.max_pool2d(filled, 3, 2, 1)
    return torch.where(out_mask, out, torch.zeros_like(out)), out_mask


def emulate_inverse(x: torch.Tensor, weight: torch.Tensor, target_mask: torch.Tensor) -> torch.Tensor:
    hf, wf = target_mask.shape[-2:]
    hc, wc = x.shape[-2:]
    op = (hf - (2 * hc - 1), wf - (2 * wc - 1))
    return F.conv_transpose2d(x, weight, stride=2, padding=1, output_padding=op) * target_mask


# ---------------------------------------------------------------------- layout
def test_layout_from_mask_roundtrip_and_index_map():
    mask = torch.rand(2, 1, 7, 9) < 0.3
    layout = SparseLayout.from_mask(mask)
    assert torch.equal(layout.mask(), mask)
    assert layout.num_sites == int(mask.sum())
    b, r, c = layout.indices.unbind(1)
    assert torch.equal(layout.index_map[b, r, c], torch.arange(layout.num_sites))
    assert layout.occupancy == pytest.approx(float(mask.float().mean()))


def test_neighbors_match_brute_force():
    mask = torch.rand(2, 6, 5) < 0.5
    layout = SparseLayout.from_mask(mask)
    nbr = layout.neighbors(3)
    n = layout.num_sites
    for i, (b, r, c) in enumerate(layout.indices.tolist()):
        k = 0
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                inside = 0 <= rr < 6 and 0 <= cc < 5
                want = int(layout.index_map[b, rr, cc]) if inside and mask[b, rr, cc] else n
                assert int(nbr[i, k]) == want
                k += 1


def test_layout_rejects_duplicates_and_out_of_range_under_debug_checks(monkeypatch):
    monkeypatch.setenv(DEBUG_CHECKS_ENV, "1")
    assert debug_checks_enabled()
    with pytest.raises(ValueError, match="duplicate"):
        SparseLayout(torch.tensor([[0, 1, 1], [0, 1, 1]]), 1, (4, 4))
    with pytest.raises(ValueError, match="outside"):
        SparseLayout(torch.tensor([[0, 4, 1]]), 1, (4, 4))
    with pytest.raises(ValueError, match="outside"):
        SparseLayout(torch.tensor([[0, -1, 1]]), 1, (4, 4))


def test_layout_checks_that_read_the_device_are_off_by_default(monkeypatch):
    monkeypatch.delenv(DEBUG_CHECKS_ENV, raising=False)
    assert not debug_checks_enabled()
    monkeypatch.setenv(DEBUG_CHECKS_ENV, "0")
    assert not debug_checks_enabled()
    # Duplicates pass unnoticed without the flag (the check would read the device)...
    SparseLayout(torch.tensor([[0, 1, 1], [0, 1, 1]]), 1, (4, 4))
    # ...but the checks that need only shapes always run.
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        SparseLayout(torch.zeros(3, 2, dtype=torch.long), 1, (4, 4))
    with pytest.raises(ValueError, match="duplicates"):
        SparseLayout(torch.zeros(17, 3, dtype=torch.long), 1, (4, 4))


@pytest.mark.parametrize("shape", [(7, 9), (8, 8), (1, 5)])
def test_full_layout_equals_layout_of_an_all_true_mask_and_pools_alike(shape):
    want = SparseLayout.from_mask(torch.ones(3, *shape, dtype=torch.bool))
    got = SparseLayout.full(3, shape)
    assert got.is_full and want.is_full
    assert torch.equal(got.indices, want.indices) and torch.equal(got.index_map, want.index_map)
    for _ in range(3):  # the shortcut in pooled() gives the nonzero-built layout at every level
        ref = SparseLayout.from_mask(F.max_pool2d(torch.ones(3, 1, *want.shape), 3, 2, 1) > 0)
        got, want = got.pooled(3, 2, 1), want.pooled(3, 2, 1)
        assert torch.equal(want.indices, ref.indices)
        assert got.is_full and got.shape == ref.shape
        assert torch.equal(got.indices, ref.indices) and torch.equal(got.index_map, ref.index_map)
    partial = SparseLayout.from_mask(torch.rand(2, 1, 6, 6) < 0.5)
    assert not partial.is_full


def test_sparse_map_dense_roundtrip():
    x, dense = random_map(2, 9, 11, 5, 0.3)
    assert torch.equal(SparseMap.from_dense(dense, x.layout).features, x.features)
    assert torch.equal(dense * ~x.layout.mask(), torch.zeros_like(dense))
    with pytest.raises(ValueError, match="features must be"):
        SparseMap(torch.zeros(x.layout.num_sites + 1, 5), x.layout)


# ---------------------------------------------------------------------- submanifold conv
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("density", [0.07, 0.5, 1.0])
@pytest.mark.parametrize("k", [3, 7])
def test_submanifold_conv_matches_emulation(mode, density, k):
    x, dense = random_map(2, 13, 17, 6, density, seed=k)
    conv = SubMConv2d(6, 4, k, bias=True, mode=mode).double()
    y = conv(x)
    assert y.layout is x.layout
    want = emulate_subm(dense, x.layout.mask(), conv.weight, conv.bias)
    torch.testing.assert_close(y.dense(), want)


def test_submanifold_conv_gradients_agree_between_modes():
    x, _ = random_map(1, 10, 12, 4, 0.2, seed=3)
    w = torch.randn(5, 4, 3, 3, dtype=torch.float64)
    grads = []
    for mode in MODES:
        f = x.features.clone().requires_grad_(True)
        wm = w.clone().requires_grad_(True)
        y = submanifold_conv2d(SparseMap(f, x.layout), wm, mode=mode)
        (y.features**2).sum().backward()
        grads.append((f.grad, wm.grad))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])


def test_gather_conv_flops_scale_with_active_sites():
    """The gather path does 2·N·k²·C_in·C_out FLOPs: 6.25 % occupancy costs 6.25 % of a full grid."""
    conv = SubMConv2d(16, 8, 3, mode="gather")
    flops = {}
    for density in (0.0625, 1.0):
        mask = torch.zeros(1, 1, 32, 32, dtype=torch.bool)
        mask.view(-1)[torch.randperm(1024)[: int(1024 * density)]] = True
        layout = SparseLayout.from_mask(mask)
        x = SparseMap(torch.randn(layout.num_sites, 16), layout)
        with FlopCounterMode(display=False) as counter:
            conv(x)
        flops[density] = counter.get_total_flops()
        assert flops[density] == 2 * layout.num_sites * 9 * 16 * 8
    assert flops[0.0625] * 16 == flops[1.0]


def test_auto_mode_switches_on_occupancy():
    conv = SubMConv2d(4, 4, 3, mode="auto", dense_threshold=0.5)
    for density, want_mm in ((0.1, True), (1.0, False)):
        x, _ = random_map(1, 16, 16, 4, density)
        x = x.with_features(x.features.float())
        with FlopCounterMode(display=False) as counter:
            conv(x)
        ops = {str(k) for k in counter.get_flop_counts()["Global"]}
        assert any("mm" in o for o in ops) is want_mm
        assert any("convolution" in o for o in ops) is not want_mm


def test_bad_mode_is_rejected():
    with pytest.raises(ValueError, match="mode must be one of"):
        SubMConv2d(4, 4, 3, mode="fast")
    with pytest.raises(ValueError, match="odd"):
        SubMConv2d(4, 4, 2)


# ---------------------------------------------------------------------- batch norm
def test_batch_norm_uses_active_sites_only():
    x, dense = random_map(2, 12, 12, 3, 0.2, seed=5)
    x = x.with_features(x.features * 3.0 + 1.0)
    dense = x.dense()
    bn = SparseBatchNorm(3, momentum=0.1).double()
    with torch.no_grad():
        bn.weight.copy_(torch.tensor([1.0, 2.0, 0.5]))
        bn.bias.copy_(torch.tensor([0.0, -1.0, 0.3]))
    y = bn(x)
    m = x.layout.mask().double()
    n = m.sum()
    mean = (dense * m).sum((0, 2, 3)) / n
    var = (((dense - mean[None, :, None, None]) * m) ** 2).sum((0, 2, 3)) / n
    want = (dense - mean[None, :, None, None]) / torch.sqrt(var + bn.eps)[None, :, None, None]
    want = (want * bn.weight[None, :, None, None] + bn.bias[None, :, None, None]) * m
    torch.testing.assert_close(y.dense(), want)
    # Running statistics follow BatchNorm1d's rule with the unbiased variance of the active sites.
    torch.testing.assert_close(bn.running_mean, 0.1 * mean)
    torch.testing.assert_close(bn.running_var, 0.9 + 0.1 * var * n / (n - 1))
    # A plain BatchNorm2d over the zero-filled grid would see different statistics.
    assert not torch.allclose(y.dense(), F.batch_norm(dense, None, None, training=True) * m)


def test_batch_norm_wraps_a_batchnorm1d_that_sync_conversion_swaps():
    bn = SparseBatchNorm(3)
    assert not isinstance(bn, torch.nn.modules.batchnorm._BatchNorm)
    assert isinstance(bn.norm, torch.nn.BatchNorm1d) and sum(p.numel() for p in bn.parameters()) == 6
    assert set(bn.state_dict()) == {f"norm.{k}" for k in SparseBatchNorm._STATE_NAMES}
    converted = torch.nn.SyncBatchNorm.convert_sync_batchnorm(torch.nn.Sequential(bn))[0]
    assert type(converted) is SparseBatchNorm and isinstance(converted.norm, torch.nn.SyncBatchNorm)
    x, _ = random_map(1, 6, 6, 3, 0.5)
    x = x.with_features(x.features.float())
    converted.eval()
    assert isinstance(converted(x), SparseMap)


def test_batch_norm_loads_checkpoints_of_the_former_flat_layout():
    old = torch.nn.BatchNorm1d(4)  # the keys SparseBatchNorm had as a BatchNorm1d subclass
    with torch.no_grad():
        old.weight.copy_(torch.arange(4.0))
        old.running_var.fill_(3.0)
    old.num_batches_tracked.fill_(7)
    bn = SparseBatchNorm(4)
    bn.load_state_dict(old.state_dict())
    torch.testing.assert_close(bn.weight, old.weight)
    torch.testing.assert_close(bn.running_var, old.running_var)
    assert int(bn.num_batches_tracked) == 7
    # Nested, as inside the U-Net: the prefix is honoured.
    parent = torch.nn.ModuleDict({"bn": SparseBatchNorm(4)})
    parent.load_state_dict({f"bn.{k}": v for k, v in old.state_dict().items()})
    torch.testing.assert_close(parent["bn"].weight, old.weight)


# ---------------------------------------------------------------------- max-pool
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shape", [(16, 16), (13, 11)])
@pytest.mark.parametrize("density", [0.05, 0.4, 1.0])
def test_max_pool_matches_emulation(mode, shape, density):
    x, dense = random_map(2, *shape, 4, density, seed=1)
    x = x.with_features(x.features - 5.0)  # all negative: a zero-filled pool would be wrong
    y = SparseMaxPool2d(3, 2, 1, mode=mode)(x)
    want, want_mask = emulate_pool(x.dense(), x.layout.mask())
    assert torch.equal(y.layout.mask(), want_mask)
    torch.testing.assert_close(y.dense(), want)


# ---------------------------------------------------------------------- inverse conv
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shape", [(16, 16), (13, 11)])
@pytest.mark.parametrize("density", [0.05, 0.4, 1.0])
def test_inverse_conv_matches_emulation(mode, shape, density):
    fine, _ = random_map(2, *shape, 3, density, seed=2)
    coarse_layout = fine.layout.pooled(3, 2, 1)
    g = torch.Generator().manual_seed(7)
    coarse = SparseMap(
        torch.randn(coarse_layout.num_sites, 6, generator=g, dtype=torch.float64), coarse_layout
    )
    conv = SparseInverseConv2d(6, 3, mode=mode).double()
    y = conv(coarse, fine.layout)
    assert y.layout is fine.layout
    want = emulate_inverse(coarse.dense(), conv.weight, fine.layout.mask())
    torch.testing.assert_close(y.dense(), want)


def test_inverse_conv_rejects_incompatible_sizes_in_dense_mode():
    fine, _ = random_map(1, 16, 16, 3, 1.0)
    coarse = SparseMap(torch.randn(4, 3), SparseLayout.from_mask(torch.ones(1, 2, 2, dtype=torch.bool)))
    conv = SparseInverseConv2d(3, 3, mode="dense")
    with pytest.raises(ValueError, match="cannot map"):
        conv(coarse, fine.layout)


def test_sparse_add_requires_same_sites(monkeypatch):
    a, _ = random_map(1, 8, 8, 2, 0.3, seed=0)
    b, _ = random_map(1, 8, 8, 2, 0.3, seed=1)
    assert a.layout.num_sites != b.layout.num_sites  # caught from the shapes alone
    torch.testing.assert_close(sparse_add(a, a).features, 2 * a.features)
    with pytest.raises(ValueError, match="same active sites"):
        sparse_add(a, b)
    # Same number of sites elsewhere: only the debug check reads the site lists.
    mask = a.layout.mask().flip(-1)
    c = SparseMap(torch.randn(a.layout.num_sites, 2, dtype=torch.float64), SparseLayout.from_mask(mask))
    copy = SparseMap(a.features, SparseLayout(a.layout.indices.clone(), 1, (8, 8)))
    monkeypatch.setenv(DEBUG_CHECKS_ENV, "1")
    with pytest.raises(ValueError, match="same active sites"):
        sparse_add(a, c)
    torch.testing.assert_close(sparse_add(a, copy).features, 2 * a.features)
