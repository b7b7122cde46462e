"""DenseSampler: projection table, exactness of the 4D lift, shapes, flips; dense and sparse heads."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.models.heads import DenseHeads, SparseHeads
from bev360.models.necks import UpsampleConcatNeck
from bev360.models.samplers.dense import DenseSampler, _flip_bev

SMALL = BEVGrid(rows=40, cols=40, resolution=2.5)


def test_sampling_grid_matches_worked_example() -> None:
    # docs/reference.md#projection-worked-examples: the pillar 10 m ahead lands on feature column ≈ 120 of the
    # 80 × 160 stride-8 map, rows 32.3 (highest point) to 50.4 (lowest).
    grid = BEVGrid()
    sampler = DenseSampler(8, grid, DualFisheyeCamera())
    table = sampler.sampling_grid.view(grid.num_heights, grid.rows, grid.cols, 2)
    row, col = 79, 99
    assert grid.cell_center(row, col) == (10.25, 0.25)
    uv = table[:, row, col]
    px = ((uv[:, 0] + 1) * 160 - 1) / 2
    py = ((uv[:, 1] + 1) * 80 - 1) / 2
    assert torch.all((px - 120).abs() < 1.5)
    assert py[0].item() == pytest.approx(32.3, abs=0.05)
    assert py[-1].item() == pytest.approx(50.4, abs=0.05)
    assert torch.all(py[1:] > py[:-1])  # heights go downwards through the image


def test_sampling_grid_stays_inside_image_for_reference_lattice() -> None:
    # docs/reference.md#projection: |x| ≤ 0.942 and y in [−0.843, 0.860], so zeros padding never bites.
    table = DenseSampler(8, BEVGrid(), DualFisheyeCamera()).sampling_grid
    assert table[..., 0].abs().max() < 0.943
    assert -0.844 < table[..., 1].min() and table[..., 1].max() < 0.861


def _reference_lift(feats: torch.Tensor, grid: BEVGrid, camera: DualFisheyeCamera) -> torch.Tensor:
    """The reference's path: 5D grid_sample into (B, C, Z, Y, X), permute to (B, C, Y, Z, X), fold heights."""
    uv = camera.project(grid.lattice(torch.float64)).to(torch.float32)  # (Z=R, X=C, Y, 2)
    xyz = torch.cat((uv, torch.zeros_like(uv[..., :1])), dim=-1).permute(0, 2, 1, 3)  # (Z, Y, X, 3)
    b, c = feats.shape[:2]
    vol = F.grid_sample(
        feats.unsqueeze(2),
        xyz.expand(b, *xyz.shape),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )  # (B, C, Z, Y, X)
    return vol.permute(0, 1, 3, 2, 4).reshape(b, c * grid.num_heights, grid.rows, grid.cols)


@pytest.mark.parametrize("grid", [SMALL, BEVGrid(rows=12, cols=10, resolution=5.0, heights=(-2.0, 0.5, 3.0))])
def test_lift_equals_reference_5d_volume(grid: BEVGrid) -> None:
    torch.manual_seed(0)
    camera = DualFisheyeCamera()
    sampler = DenseSampler(6, grid, camera)
    feats = torch.randn(2, 6, 8, 16)
    ours = sampler.lift(feats)
    ref = _reference_lift(feats, grid, camera)
    assert ours.shape == (2, 6 * grid.num_heights, grid.rows, grid.cols)
    # Same bilinear weights and taps; only the kernel's float rounding may differ.
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-6)


def test_table_is_cached_non_persistent_and_follows_the_module() -> None:
    sampler = DenseSampler(4, SMALL, DualFisheyeCamera())
    assert "sampling_grid" not in sampler.state_dict()
    assert sampler.sampling_grid.shape == (SMALL.num_heights * SMALL.rows, SMALL.cols, 2)
    assert sampler.to(torch.float64).sampling_grid.dtype == torch.float64
    if torch.cuda.is_available():
        assert sampler.cuda().sampling_grid.is_cuda


@pytest.mark.parametrize("grid", [SMALL, BEVGrid(rows=25, cols=30, resolution=2.0)])
def test_forward_shapes_and_value_ranges(grid: BEVGrid) -> None:
    torch.manual_seed(0)
    sampler = DenseSampler(16, grid, DualFisheyeCamera())
    out = sampler(torch.randn(2, 16, 8, 16))
    r, c = grid.rows, grid.cols
    assert out["seg"].shape == (2, 1, r, c)
    assert out["center"].shape == (2, 1, r, c)
    assert out["offset"].shape == (2, 2, r, c)
    assert out["mask"].dtype == torch.bool and out["mask"].shape == (2, 1, r, c) and out["mask"].all()
    assert out["center"].min() >= 0 and out["center"].max() <= 1
    assert set(out) == {"seg", "center", "offset", "mask"}


def test_reference_sampler_parameter_count_without_feat_head() -> None:
    # docs/reference.md#dense-parameter-counts: compressor 1,179,648 + decoder 3,223,936 + seg/offset/centre
    # heads 442,884.
    sampler = DenseSampler(128, BEVGrid(rows=8, cols=8, resolution=12.5), DualFisheyeCamera())
    assert sum(p.numel() for p in sampler.compressor.parameters()) == 1_179_648
    assert sum(p.numel() for p in sampler.decoder.parameters()) == 3_223_936
    assert sum(p.numel() for p in sampler.heads.parameters()) == 442_884


def test_default_neck_and_bad_features() -> None:
    assert isinstance(DenseSampler.default_neck((40, 112)), UpsampleConcatNeck)
    sampler = DenseSampler(16, SMALL, DualFisheyeCamera())
    with pytest.raises(ValueError, match="16-channel"):
        sampler(torch.randn(1, 8, 8, 16))
    with pytest.raises(TypeError, match="compat"):  # named switches only, no mode string
        DenseSampler(16, SMALL, DualFisheyeCamera(), compat="paper")


def test_bf16_autocast_forward_on_cpu() -> None:
    torch.manual_seed(0)
    sampler = DenseSampler(16, SMALL, DualFisheyeCamera()).eval()
    feats = torch.randn(1, 16, 8, 16)
    with torch.no_grad():
        ref = sampler(feats)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = sampler(feats)
    assert torch.isfinite(out["seg"].float()).all()
    # Same function at lower precision: close to fp32, not equal.
    assert (out["seg"].float() - ref["seg"]).abs().mean() < 0.1 * ref["seg"].abs().mean() + 1e-3


def test_flip_is_an_involution_per_sample() -> None:
    x = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(2, 3, 4, 5)
    cols, rows = torch.tensor([True, False]), torch.tensor([True, True])
    y = _flip_bev(x, cols, rows)
    torch.testing.assert_close(y[0], x[0].flip(-1).flip(-2))
    torch.testing.assert_close(y[1], x[1].flip(-2))
    torch.testing.assert_close(_flip_bev(y, cols, rows), x)


def test_bev_flips_are_random_at_eval_and_undone_before_heads(monkeypatch) -> None:
    # docs/reference.md#quirk-flips-active-at-eval
    torch.manual_seed(0)
    camera = DualFisheyeCamera()
    tiny = BEVGrid(rows=16, cols=16, resolution=6.25)
    clean = DenseSampler(8, tiny, camera).eval()
    paper = DenseSampler(8, tiny, camera, bev_flips=True).eval()
    paper.load_state_dict(clean.state_dict())
    assert paper.bev_flips and not clean.bev_flips
    feats = torch.randn(4, 8, 8, 16)
    with torch.no_grad():
        torch.testing.assert_close(clean(feats)["seg"], clean(feats)["seg"])
        # Active in eval, as the reference: 4 samples × 2 coins almost surely differ between two calls.
        runs = [paper(feats)["seg"] for _ in range(3)]
        assert any(not torch.equal(runs[0], r) for r in runs[1:])

        # No flip drawn → identical to clean.
        none = torch.zeros(4, dtype=torch.bool)
        monkeypatch.setattr(DenseSampler, "_draw_flips", staticmethod(lambda b, d: (none, none)))
        torch.testing.assert_close(paper(feats)["seg"], clean(feats)["seg"])

        # Both flips on every sample → decoder sees the flipped volume; its output is flipped back.
        every = torch.ones(4, dtype=torch.bool)
        monkeypatch.setattr(DenseSampler, "_draw_flips", staticmethod(lambda b, d: (every, every)))
        vol = clean.lift(feats).flip(-1).flip(-2)
        expected = clean.heads(clean.decoder(clean.compressor(vol)).flip(-1).flip(-2))["seg"]
        torch.testing.assert_close(paper(feats)["seg"], expected)


# ------------------------------------------------------------------------------------------------- heads
def test_dense_heads_shapes_and_no_feat_head() -> None:
    heads = DenseHeads(32)
    out = heads(torch.randn(2, 32, 6, 7))
    assert set(out) == {"seg", "center", "offset"}
    assert out["offset"].shape == (2, 2, 6, 7)
    assert 0 <= out["center"].min() and out["center"].max() <= 1
    # hidden width follows the input width (the reference: 128 → 128) unless set
    assert heads.heads["seg"][0].out_channels == 32
    assert DenseHeads(32, 48).heads["offset"][0].out_channels == 48
    assert DenseHeads().heads["center"][0].weight.shape == (128, 128, 3, 3)


def _sites_reference(head, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The reference's formulation: conv on the zero-filled grid, gather active sites, InstanceNorm1d on (N, C)."""
    m = mask.float()
    y = F.conv2d(x * m, head.conv.weight, padding=1)
    b, r, c = torch.nonzero(mask[:, 0], as_tuple=True)
    sites = y[b, :, r, c]  # (N, C)
    sites = torch.relu(
        torch.nn.InstanceNorm1d(sites.shape[1])(sites)
    )  # unbatched (C=N, L=128): per-site norm
    dense = torch.zeros_like(y)
    dense[b, :, r, c] = sites
    return F.conv2d(dense, head.proj.weight, head.proj.bias) * m


@pytest.mark.filterwarnings("ignore:input's size at dim=0 does not match num_features")
def test_sparse_heads_equal_per_site_layer_norm_formulation() -> None:
    torch.manual_seed(0)
    heads = SparseHeads(16, 24)
    x = torch.randn(2, 16, 9, 11)
    mask = torch.rand(2, 1, 9, 11) < 0.3
    out = heads(x, mask)
    seg_ref = _sites_reference(heads.heads["seg"], x, mask)
    torch.testing.assert_close(out["seg"], seg_ref, rtol=1e-4, atol=1e-5)
    ctr_ref = torch.sigmoid(_sites_reference(heads.heads["center"], x, mask)) * mask
    torch.testing.assert_close(out["center"], ctr_ref, rtol=1e-4, atol=1e-5)
    assert out["offset"].shape == (2, 2, 9, 11)


def test_sparse_heads_are_submanifold() -> None:
    torch.manual_seed(0)
    heads = SparseHeads(8, 8)
    x = torch.randn(1, 8, 7, 7)
    mask = torch.rand(1, 1, 7, 7) < 0.5
    out = heads(x, mask)
    for key in ("seg", "center", "offset"):
        assert torch.all(out[key][(~mask).expand_as(out[key])] == 0)
    # Features at inactive sites must not leak into active outputs.
    noisy = x + 100.0 * torch.randn_like(x) * (~mask)
    torch.testing.assert_close(heads(noisy, mask)["seg"], out["seg"])
    with pytest.raises(ValueError, match="mask"):
        heads(x, mask[:, :, :5])
