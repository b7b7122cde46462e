"""CoarseFineSampler: shapes, gradients, equality with a dense re-implementation, selection rules, caching."""

from __future__ import annotations

import collections
import contextlib
import copy
import math
from collections.abc import Iterator

import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.models.necks import AGPNeck
from bev360.models.samplers.coarse_fine import CoarseFineSampler, SparseUNet
from bev360.models.sparse import DEBUG_CHECKS_ENV, SparseBatchNorm, SparseLayout, SparseMap

GRID = BEVGrid(rows=40, cols=40, resolution=2.5)
CAMERA = DualFisheyeCamera()
SMALL = dict(n_coarse=100, n_anchor=4, n_fine=100, fine_window=9)
#: The three switches conf/compat/paper.yaml sets for this sampler (docs/reference.md#reference-quirks).
PAPER = dict(shared_coarse_permutation=True, fine_order="raster", embedding_coords="raw_metres")
FEAT_HW = (16, 32)


def make_sampler(**kw) -> CoarseFineSampler:
    torch.manual_seed(0)
    args = {**SMALL, **kw}
    return CoarseFineSampler(128, GRID, CAMERA, **args)


def randomize_bn(module: torch.nn.Module, seed: int = 0) -> None:
    """Give every BN non-trivial affine parameters and running statistics."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, SparseBatchNorm):
                m.weight.copy_(1.0 + 0.2 * torch.randn(m.num_features, generator=g))
                m.bias.copy_(0.2 * torch.randn(m.num_features, generator=g))
                m.running_mean.copy_(0.1 * torch.randn(m.num_features, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=g))


# ---------------------------------------------------------------------- dense reference
# (docs/reference.md#dense-emulation-of-sparse-ops)
def _bn(x, m, bn, training):
    if training:
        n = m.sum() if m is not None else x.numel() / x.shape[1]
        mm = m if m is not None else torch.ones_like(x[:, :1])
        mean = (x * mm).sum((0, 2, 3)) / n
        var = (((x - mean[None, :, None, None]) * mm) ** 2).sum((0, 2, 3)) / n
    else:
        mean, var = bn.running_mean, bn.running_var
    y = (x - mean[None, :, None, None]) / torch.sqrt(var + bn.eps)[None, :, None, None]
    y = y * bn.weight[None, :, None, None] + bn.bias[None, :, None, None]
    return y if m is None else y * m


def _conv(x, m, conv):
    k = conv.weight.shape[-1]
    y = F.conv2d(x if m is None else x * m, conv.weight, None, padding=k // 2)
    return y if m is None else y * m


def _block(x, m, blk, training):
    y = F.relu(_bn(_conv(x, m, blk.conv1), m, blk.bn1, training))
    y = _bn(_conv(y, m, blk.conv2), m, blk.bn2, training)
    if blk.residual:
        y = y + x
    return F.relu(y)


def _pool(x, m):
    if m is None:
        return F.max_pool2d(x, 3, 2, 1), None
    out_m = F.max_pool2d(m.to(x.dtype), 3, 2, 1) > 0
    y = F.max_pool2d(torch.where(m, x, torch.full_like(x, float("-inf"))), 3, 2, 1)
    return torch.where(out_m, y, torch.zeros_like(y)), out_m


def _up(x, stage, like, m, training):
    op = (like.shape[-2] - (2 * x.shape[-2] - 1), like.shape[-1] - (2 * x.shape[-1] - 1))
    y = F.conv_transpose2d(x, stage.conv.weight, stride=2, padding=1, output_padding=op)
    return _bn(y if m is None else y * m, m, stage.bn, training)


def unet_reference(unet: SparseUNet, x, m, training: bool):
    """Plain dense U-Net (m=None) or its masked-dense emulation with the U-Net's weights, built from F.* ops."""
    a = F.relu(_bn(_conv(x, m, unet.first["conv"]), m, unet.first["bn"], training))
    for blk in unet.layer_1:
        a = _block(a, m, blk, training)
    p1, m1 = _pool(a, m)
    b = p1
    for blk in unet.layer_2:
        b = _block(b, m1, blk, training)
    p2, m2 = _pool(b, m1)
    c = p2
    for blk in unet.layer_3:
        c = _block(c, m2, blk, training)
    p3, _ = _pool(c, m2)
    u = _up(p3, unet.up_3, p2, m2, training) + p2
    u = _up(u, unet.up_2, p1, m1, training) + p1
    u = _up(u, unet.up_1, x, m, training) + x
    return u if m is None else u * m


def fourier_reference(coords: torch.Tensor, num_freqs: int = 8) -> torch.Tensor:
    b = [0.0] + [2.0**k for k in range(num_freqs - 1)]
    parts = []
    for i in range(3):
        p = coords[..., i : i + 1].double()
        ang = torch.cat([2 * math.pi * bk * p for bk in b], dim=-1)
        parts += [torch.cos(ang), torch.sin(ang)]
    return torch.cat(parts, dim=-1)


def sampler_dense_reference(s: CoarseFineSampler, feats: torch.Tensor, coords: torch.Tensor) -> dict:
    """All-pillar forward of ``s`` in eval mode, written densely: grid_sample of the projected lattice,
    Fourier MLP, height MLP, dense U-Net, heads on a full mask."""
    b, c = feats.shape[:2]
    r, cc, h = GRID.rows, GRID.cols, GRID.num_heights
    uv = CAMERA.project(GRID.lattice(torch.float64)).float()  # (R, C, H, 2)
    pts = F.grid_sample(feats, uv.reshape(1, -1, 1, 2).expand(b, -1, -1, -1), align_corners=False)
    pts = pts.reshape(b, c, r, cc, h)  # (B, C, R, C, H)
    emb = s.embedding.mlp(fourier_reference(coords).float())  # (R, C, H, 128)
    x = pts + emb.permute(3, 0, 1, 2)[None]
    x = x.permute(0, 2, 3, 1, 4).reshape(b, r, cc, c * h)  # channel-major then height
    x = s.height_mlp(x).permute(0, 3, 1, 2)
    u = unet_reference(s.unet, x, None, training=False)
    return s.heads(u, torch.ones(b, 1, r, cc, dtype=torch.bool))


# ---------------------------------------------------------------------- shapes, gradients, params
@pytest.mark.parametrize("switches", [{}, PAPER], ids=["clean", "paper"])
def test_output_shapes_train_and_eval(switches):
    s = make_sampler(**switches)
    feats = torch.randn(2, 128, *FEAT_HW)
    out = s(feats)
    assert out["seg"].shape == (2, 1, 40, 40) and out["center"].shape == (2, 1, 40, 40)
    assert out["offset"].shape == (2, 2, 40, 40) and out["mask"].shape == (2, 1, 40, 40)
    assert out["mask"].dtype == torch.bool
    # Training samples between max(n_coarse, n_fine) and their sum per sample; unsampled cells are exactly 0.
    per_sample = out["mask"].flatten(1).sum(1)
    assert bool(((per_sample >= 100) & (per_sample <= 200)).all())
    for k in ("seg", "center", "offset"):
        assert torch.equal(out[k] * ~out["mask"], torch.zeros_like(out[k]))
    assert bool(((out["center"] >= 0) & (out["center"] <= 1)).all())
    s.eval()
    with torch.no_grad():
        out = s(feats)
    assert bool(out["mask"].all()) and out["seg"].shape == (2, 1, 40, 40)
    assert bool(((out["center"] > 0) & (out["center"] < 1)).all())


def test_gradients_reach_features_and_all_parts_in_training():
    s = make_sampler()
    feats = torch.randn(2, 128, *FEAT_HW, requires_grad=True)
    out = s(feats)
    (out["seg"].sum() + out["center"].sum() + out["offset"].abs().sum()).backward()
    assert feats.grad is not None and bool(torch.isfinite(feats.grad).all()) and feats.grad.abs().sum() > 0
    for name in (
        "embedding.mlp.0.weight",
        "height_mlp.0.weight",
        "unet.first.conv.weight",
        "unet.up_1.conv.weight",
    ):
        p = dict(s.named_parameters())[name]
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for name, p in s.heads.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_parameter_count_matches_reference_minus_dead_branch():
    s = CoarseFineSampler(128, BEVGrid(), CAMERA)
    dead = 41_728  # never-used 1×1+BN downsample branches of layer_2 / layer_3, left out
    # (docs/reference.md#coarse-fine-parameter-counts, #quirk-dead-downsample-branch)
    want = {"embedding": 111_232, "height_mlp": 180_736, "unet": 3_617_792 - dead, "heads": 442_884}
    assert s.param_breakdown() == want
    assert sum(p.numel() for p in s.parameters()) == sum(want.values())
    unet = s.unet
    stages = {"first": 401_536, "layer_1": 147_968, "layer_2": 525_568 - 8_448, "layer_3": 2_099_712 - 33_280}
    stages.update({"up_3": 295_168, "up_2": 73_856, "up_1": 73_984})
    for name, n in stages.items():
        assert sum(p.numel() for p in getattr(unet, name).parameters()) == n, name
    assert sum(p.numel() for p in CoarseFineSampler(128, BEVGrid(), CAMERA, embed=False).parameters()) == (
        sum(want.values()) - 111_232
    )


def test_default_neck_is_agp_to_128():
    neck = CoarseFineSampler.default_neck((56, 160))
    assert isinstance(neck, AGPNeck) and neck.out_channels == 128
    assert sum(p.numel() for p in neck.parameters()) == 412_800


def test_geometry_buffers_are_not_checkpointed():
    s = make_sampler()
    keys = set(s.state_dict())
    assert "lattice_uv" not in keys and "embed_coords" not in keys
    assert {"lattice_uv", "embed_coords"} <= {n for n, _ in s.named_buffers()}


# ---------------------------------------------------------------------- sparse U-Net vs dense
@pytest.mark.parametrize("training", [True, False])
def test_sparse_unet_at_full_occupancy_equals_plain_dense_unet(training):
    torch.manual_seed(1)
    unet = SparseUNet(16, 8, fine_mode="gather", coarse_mode="gather").double()
    randomize_bn(unet)
    unet.train(training)
    x = torch.randn(2, 16, 20, 24, dtype=torch.float64)
    layout = SparseLayout.from_mask(torch.ones(2, 20, 24, dtype=torch.bool))
    y = unet(SparseMap.from_dense(x, layout)).dense()
    torch.testing.assert_close(y, unet_reference(unet, x, None, training))


@pytest.mark.parametrize("fine_mode", ["gather", "dense", "auto"])
def test_sparse_unet_on_random_mask_equals_masked_dense_emulation(fine_mode):
    torch.manual_seed(2)
    unet = SparseUNet(16, 8, fine_mode=fine_mode).double()
    randomize_bn(unet)
    mask = torch.rand(2, 1, 40, 40) < 0.0625
    x = torch.randn(2, 16, 40, 40, dtype=torch.float64) * mask
    y = unet(SparseMap.from_dense(x, SparseLayout.from_mask(mask))).dense()
    torch.testing.assert_close(y, unet_reference(unet, x, mask, training=True))


@pytest.mark.parametrize("conv_mode", ["gather", "auto"])
def test_eval_path_equals_dense_reimplementation(conv_mode):
    s = make_sampler(conv_mode=conv_mode)
    randomize_bn(s)
    s.eval()
    feats = torch.randn(2, 128, *FEAT_HW)
    with torch.no_grad():
        out = s(feats)
        ref = sampler_dense_reference(s, feats, GRID.normalized_coords(torch.float64))
    for k in ("seg", "center", "offset"):
        torch.testing.assert_close(out[k], ref[k], rtol=1e-4, atol=1e-4)


def test_raw_metre_embedding_uses_z_down_and_aliases():
    s = make_sampler(embedding_coords="raw_metres")
    lat = GRID.lattice(torch.float64)
    raw = torch.stack((lat[..., 0], lat[..., 1], -lat[..., 2]), dim=-1)
    torch.testing.assert_close(s.embed_coords, raw.reshape(-1, GRID.num_heights, 3).float())
    torch.testing.assert_close(
        s.embedding.encode(s.embed_coords), fourier_reference(s.embed_coords), atol=1e-9, rtol=0
    )
    # Reference grid (0.5 m cells): x gives 2 distinct codes, z gives 4
    # (docs/reference.md#quirk-raw-metre-embedding).
    big = CoarseFineSampler(128, BEVGrid(), CAMERA, **PAPER, embed=True)
    enc = big.embedding.encode(big.embed_coords[:, :, :1]).round(decimals=5)
    assert len(torch.unique(enc[..., :16].reshape(-1, 16), dim=0)) == 2
    zenc = big.embedding.encode(big.embed_coords[:1, :, 2:3].expand(-1, -1, 3)).round(decimals=5)
    assert len(torch.unique(zenc[..., :16].reshape(-1, 16), dim=0)) == 4
    s.eval()
    feats = torch.randn(1, 128, *FEAT_HW)
    with torch.no_grad():
        out = s(feats)
        ref = sampler_dense_reference(s, feats, raw)
    torch.testing.assert_close(out["seg"], ref["seg"], rtol=1e-4, atol=1e-4)


def test_sparse_heads_path_equals_masked_dense_heads():
    s = make_sampler(conv_mode="gather")
    mask = torch.rand(2, 1, 40, 40) < 0.1
    layout = SparseLayout.from_mask(mask)
    y = SparseMap(torch.randn(layout.num_sites, 128), layout)
    got = s._heads(y)
    want = s.heads(y.dense(), mask)
    for k in ("seg", "center", "offset"):
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-5)


def test_training_gather_and_dense_modes_agree():
    s_g = make_sampler(conv_mode="gather")
    s_d = make_sampler(conv_mode="dense")
    s_d.load_state_dict(s_g.state_dict())
    feats = torch.randn(2, 128, *FEAT_HW)
    outs = []
    for s in (s_g, s_d):
        torch.manual_seed(5)
        outs.append(s(feats))
    assert torch.equal(outs[0]["mask"], outs[1]["mask"])
    for k in ("seg", "center", "offset"):
        torch.testing.assert_close(outs[0][k], outs[1][k], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(s_g.unet.first["bn"].running_var, s_d.unet.first["bn"].running_var)


def test_training_output_averages_coarse_and_fine_passes():
    s = make_sampler()
    feats = torch.randn(2, 128, *FEAT_HW)
    torch.manual_seed(11)
    out = s(feats)
    torch.manual_seed(11)
    idx_c = s.coarse_indices(2, feats.device)
    co, mc = s._pass(feats, idx_c)
    with torch.no_grad():
        idx_f = s.select_fine(torch.sigmoid(co["seg"]) * mc)
    fo, mf = s._pass(feats, idx_f)
    assert torch.equal(out["mask"], mc | mf)
    both, only_c = mc & mf, mc & ~mf
    assert both.any() and only_c.any()
    for k in ("seg", "center", "offset"):
        bk, ok = both.expand_as(out[k]), only_c.expand_as(out[k])
        torch.testing.assert_close(out[k][bk], ((co[k] + fo[k]) / 2)[bk])
        torch.testing.assert_close(out[k][ok], co[k][ok])


# ---------------------------------------------------------------------- point sampling
@pytest.mark.parametrize("camera", [CAMERA, DualFisheyeCamera(fov_deg=215.0)])
def test_sampled_points_are_the_camera_projected_lattice(camera):
    s = CoarseFineSampler(128, GRID, camera, embed=False, **SMALL)
    uv = camera.project(GRID.lattice(torch.float64)).reshape(-1, GRID.num_heights, 2).float()
    assert torch.equal(s.lattice_uv, uv)
    h, w = FEAT_HW
    feats = torch.zeros(1, 128, h, w)
    feats[0, 0] = torch.arange(w, dtype=torch.float32)[None, :]  # bilinear of a ramp is exact inside the map
    feats[0, 1] = torch.arange(h, dtype=torch.float32)[:, None]
    idx = s.coarse_indices(1, feats.device)
    pts = s.sample_points(feats, idx)  # (1, N, H, 128)
    sel = uv[idx[0]]
    torch.testing.assert_close(pts[0, ..., 0], ((sel[..., 0] + 1) * w - 1) / 2, atol=1e-4, rtol=0)
    torch.testing.assert_close(pts[0, ..., 1], ((sel[..., 1] + 1) * h - 1) / 2, atol=1e-4, rtol=0)


def _record_grid_sample(monkeypatch) -> list[tuple[torch.dtype, torch.Tensor]]:
    """Patch F.grid_sample to record (input dtype, sampling grid) of every call."""
    calls: list[tuple[torch.dtype, torch.Tensor]] = []
    original = F.grid_sample

    def recording(input, grid, *args, **kwargs):
        calls.append((input.dtype, grid.detach().clone()))
        return original(input, grid, *args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "grid_sample", recording)
    return calls


def test_sampling_positions_stay_float32_under_bf16_autocast(monkeypatch):
    s = make_sampler()
    feats = torch.randn(2, 128, *FEAT_HW).bfloat16()  # what a neck yields under bf16 autocast
    idx = s.coarse_indices(2, feats.device)
    calls = _record_grid_sample(monkeypatch)
    want = [s.sample_points(feats.float(), i) for i in (idx, None)]  # fp32 reference, no autocast
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = [s.sample_points(feats, i) for i in (idx, None)]
    assert len(calls) == 4
    for (ref_dtype, ref_grid), (dtype, grid) in zip(calls[:2], calls[2:]):
        assert ref_dtype == dtype == torch.float32 and grid.dtype == torch.float32
        assert torch.equal(grid, ref_grid)  # the very fp32 positions, not bf16-rounded ones
    # bf16 would have moved them: the test could fail.
    assert not torch.equal(calls[2][1].bfloat16().float(), calls[2][1])
    for g, w in zip(got, want):
        assert g.dtype == torch.bfloat16
        assert torch.equal(g, w.bfloat16())
    # A whole training forward under autocast samples in fp32 as well.
    calls.clear()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        s(feats)
    assert len(calls) == 2 and all(d == torch.float32 and g.dtype == torch.float32 for d, g in calls)


# ---------------------------------------------------------------------- host syncs
#: aten ops that read device data on the host (item/bool/int/float all end in _local_scalar_dense) or build a
#: tensor from host data (lift_fresh: torch.tensor(list), a host→device copy on CUDA).
_SYNC_OPS = {
    "aten._local_scalar_dense.default": "scalar read",
    "aten.equal.default": "torch.equal",
    "aten.nonzero.default": "nonzero",
    "aten.masked_select.default": "masked_select",
    "aten.lift_fresh.default": "host data",
}


class _HostReads(TorchDispatchMode):
    """Counts device→host reads by kind, at the dispatcher (sees every op, whatever Python spelled it)."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func)
        if name in _SYNC_OPS:
            self.counts[_SYNC_OPS[name]] += 1
        elif "unique" in name or (
            name.startswith("aten.repeat_interleave") and "output_size" not in (kwargs or {})
        ):
            self.counts[name] += 1
        elif name.startswith("aten.index.Tensor") and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1] if i is not None
        ):
            self.counts["bool mask index"] += 1
        return func(*args, **(kwargs or {}))


@contextlib.contextmanager
def count_host_reads(monkeypatch) -> Iterator[collections.Counter[str]]:
    """Count host reads inside the block; tolist/cpu/numpy are patched too (on CPU they bypass the dispatcher)."""
    mode = _HostReads()
    with monkeypatch.context() as m:
        for accessor in ("tolist", "cpu", "numpy"):
            original = getattr(torch.Tensor, accessor)

            def counted(self, *args, _name=accessor, _original=original, **kwargs):
                mode.counts[_name] += 1
                return _original(self, *args, **kwargs)

            m.setattr(torch.Tensor, accessor, counted)
        with mode:
            yield mode.counts


def test_host_read_counter_sees_every_kind_of_read(monkeypatch):
    t = torch.arange(6.0)
    with count_host_reads(monkeypatch) as counts:
        bool(t[0] > 1), int(t[1]), float(t[2]), t[3].item(), t.tolist(), t.cpu(), t.numpy()
        torch.equal(t, t), t.nonzero(), t[t > 2], torch.tensor([1.0])
    assert counts == {
        "scalar read": 4, "tolist": 1, "cpu": 1, "numpy": 1, "torch.equal": 1, "nonzero": 1,
        "bool mask index": 1, "host data": 1,
    }  # fmt: skip


@pytest.mark.parametrize(("switches", "conv_mode"), [({}, "auto"), (PAPER, "gather"), ({}, "dense")])
def test_training_forward_reads_the_device_only_for_pooled_layouts(monkeypatch, switches, conv_mode):
    monkeypatch.delenv(DEBUG_CHECKS_ENV, raising=False)
    s = make_sampler(**switches, conv_mode=conv_mode)
    feats = torch.randn(2, 128, *FEAT_HW)
    with count_host_reads(monkeypatch) as counts:
        s(feats)
    # Three data-dependent pooled layouts per pass (coarse and fine): their site counts must come to the host.
    assert counts == {"nonzero": 6}
    s_coarse = make_sampler(**switches, conv_mode=conv_mode, n_fine=0)
    with count_host_reads(monkeypatch) as counts:
        s_coarse(feats)
    assert counts == {"nonzero": 3}


def test_eval_forward_reads_nothing_from_the_device(monkeypatch):
    monkeypatch.delenv(DEBUG_CHECKS_ENV, raising=False)
    s = make_sampler()
    s.eval()
    feats = torch.randn(2, 128, *FEAT_HW)
    with torch.no_grad():
        for autocast in (False, True, False):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                for _ in range(2):  # table built, then served from the cache
                    with count_host_reads(monkeypatch) as counts:
                        s(feats)
                    assert counts == {}
    assert s._embedding_cache is not None


def test_debug_checks_flag_turns_the_data_checks_back_on(monkeypatch):
    s = make_sampler()
    feats = torch.randn(2, 128, *FEAT_HW)
    monkeypatch.setenv(DEBUG_CHECKS_ENV, "1")
    with count_host_reads(monkeypatch) as counts:
        s(feats)
    assert counts["nonzero"] == 6 and counts["scalar read"] > 0


# ---------------------------------------------------------------------- selection
def test_coarse_selection_per_sample_unless_shared():
    # docs/reference.md#quirk-shared-coarse-permutation
    for switches, shared in (({}, False), ({"shared_coarse_permutation": True}, True), (PAPER, True)):
        s = make_sampler(**switches)
        idx = s.coarse_indices(3, torch.device("cpu"))
        assert idx.shape == (3, 100)
        for row in idx:
            assert len(torch.unique(row)) == 100 and int(row.min()) >= 0 and int(row.max()) < 1600
        assert torch.equal(idx[0], idx[1]) is shared


def _window(r: int, c: int, k: int = 9) -> set[int]:
    return {
        (r + dr) * 40 + (c + dc) for dr in range(-(k // 2), k // 2 + 1) for dc in range(-(k // 2), k // 2 + 1)
    }


def test_fine_selection_covers_planted_high_score_windows():
    s = make_sampler(n_coarse=400, n_anchor=3, n_fine=300)
    centres = [(8, 8), (20, 30), (31, 10)]
    score = torch.rand(2, 1, 40, 40) * 0.2
    for r, c in centres:
        score[:, 0, r, c] = 0.95
    sel = s.select_fine(score)
    assert sel.shape == (2, 300)
    for b in range(2):
        chosen = set(sel[b].tolist())
        assert len(chosen) == 300
        for r, c in centres:
            assert _window(r, c) <= chosen


def test_fine_selection_truncates_by_score_by_default():
    s = make_sampler(n_coarse=400, n_anchor=3, n_fine=150)
    score = torch.zeros(1, 1, 40, 40)
    score[0, 0, 30, 30], score[0, 0, 10, 10], score[0, 0, 20, 25] = 0.9, 0.8, 0.7
    chosen = set(s.select_fine(score)[0].tolist())
    assert _window(30, 30) <= chosen
    assert len(chosen & _window(10, 10)) == 150 - 81
    assert not chosen & _window(20, 25)


def _paper_fine_reference(
    score: torch.Tensor, n_anchor: int, n_fine: int, k: int
) -> list[tuple[list[int], int]]:
    """Slow reference rule (docs/reference.md#fine-sampling): per sample, in lattice order, top anchors, 9×9
    box conv, first n_fine in raster order.
    """
    b, _, rows, cols = score.shape
    out = []
    for i in range(b):
        lat = score[i, 0].flip(0).flip(1).reshape(-1)  # lattice index order: rear→front, right→left
        anchors = torch.zeros_like(lat, dtype=torch.float64)
        anchors[lat.topk(n_anchor).indices] = 1.0
        box = torch.ones(1, 1, k, k, dtype=torch.float64)
        active = F.conv2d(anchors.view(1, 1, rows, cols), box, padding=k // 2).reshape(-1) > 0
        raster = active.nonzero().flatten().tolist()
        kept = raster[:n_fine]
        out.append(([rows * cols - 1 - j for j in kept], len(raster)))
    return out


@pytest.mark.parametrize("n_fine", [60, 600])
def test_raster_fine_selection_matches_raster_loop(n_fine):
    # docs/reference.md#quirk-fine-truncation-in-raster-order
    s = make_sampler(fine_order="raster", n_coarse=400, n_anchor=8, n_fine=n_fine)
    g = torch.Generator().manual_seed(3)
    score = torch.rand(3, 1, 40, 40, generator=g) * (torch.rand(3, 1, 40, 40, generator=g) < 0.25)
    sel = s.select_fine(score)
    for b, (kept, n_active) in enumerate(_paper_fine_reference(score, 8, n_fine, 9)):
        chosen = sel[b].tolist()
        assert len(set(chosen)) == n_fine
        if n_active >= n_fine:
            assert set(chosen) == set(kept)
        else:
            assert set(kept) <= set(chosen)
    assert any(n >= 60 for _, n in _paper_fine_reference(score, 8, 60, 9))
    assert all(n < 600 for _, n in _paper_fine_reference(score, 8, 600, 9))


# ---------------------------------------------------------------------- embedding cache
def test_dense_embedding_cache_is_reused_and_never_stale():
    s = make_sampler()
    s.eval()
    with torch.no_grad():
        t1 = s._dense_embedding()
        assert s._dense_embedding() is t1
    # An optimizer step taken in eval mode, by a fused AdamW that does not bump version counters.
    opt = torch.optim.AdamW(s.parameters(), lr=1e-2, fused=True)
    feats = torch.randn(1, 128, *FEAT_HW)
    s(feats)["seg"].sum().backward()
    opt.step()
    with torch.no_grad():
        t2 = s._dense_embedding()
        torch.testing.assert_close(t2, s.embedding(s.embed_coords))
        assert not torch.allclose(t2, t1)
        # In-place writes bump the version counter, rebinding .data moves the storage, load_state_dict copies in.
        bias = s.embedding.mlp[4].bias
        bias.add_(1.0)
        torch.testing.assert_close(s._dense_embedding(), s.embedding(s.embed_coords))
        bias.data = bias.data + 1.0
        torch.testing.assert_close(s._dense_embedding(), s.embedding(s.embed_coords))
        state = {k: v + 0.5 for k, v in s.embedding.state_dict().items()}
        s.embedding.load_state_dict(state)
        torch.testing.assert_close(s._dense_embedding(), s.embedding(s.embed_coords))
        # A write through .data has its own version counter, which the key cannot see: eval() drops the cache.
        bias.data.add_(1.0)
    s.eval()
    with torch.no_grad():
        torch.testing.assert_close(s._dense_embedding(), s.embedding(s.embed_coords))
    # A table built under inference_mode serves later no_grad calls, and train() drops it.
    with torch.inference_mode():
        t3 = s._dense_embedding()
    with torch.no_grad():
        assert s._dense_embedding() is t3
        s(feats)
    # A bf16 table built under autocast is not served to a float32 call; a dtype move drops the table.
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert s._dense_embedding().dtype == torch.bfloat16
        assert s._dense_embedding().dtype == torch.float32
        s.double()
        assert s._embedding_cache is None
        assert s._dense_embedding().dtype == torch.float64
    s.train()
    assert s._embedding_cache is None


def test_eval_with_grad_enabled_trains_the_embedding():
    s = make_sampler()
    s.eval()
    s(torch.randn(1, 128, *FEAT_HW))["seg"].sum().backward()
    assert s.embedding.mlp[0].weight.grad.abs().sum() > 0


# ---------------------------------------------------------------------- bad input
def test_bad_arguments_and_inputs_raise_clear_errors():
    with pytest.raises(TypeError, match="compat"):  # named switches only, no mode string
        make_sampler(compat="paper")
    with pytest.raises(ValueError, match="fine_order"):
        make_sampler(fine_order="lattice")
    with pytest.raises(ValueError, match="embedding_coords"):
        make_sampler(embedding_coords="metres")
    with pytest.raises(ValueError, match="n_anchor"):
        make_sampler(n_coarse=10, n_anchor=20)
    with pytest.raises(ValueError, match="n_coarse"):
        make_sampler(n_coarse=5000)
    with pytest.raises(ValueError, match="fine_window"):
        make_sampler(fine_window=8)
    with pytest.raises(ValueError, match="conv_mode"):
        make_sampler(conv_mode="fast")
    with pytest.raises(ValueError, match=r"\(B, 128, h, w\)"):
        make_sampler()(torch.randn(1, 64, *FEAT_HW))


def test_fine_pass_can_be_disabled():
    s = make_sampler(n_fine=0)
    out = s(torch.randn(2, 128, *FEAT_HW))
    assert torch.equal(out["mask"].flatten(1).sum(1), torch.tensor([100, 100]))


def test_deepcopy_keeps_working():
    s = make_sampler()
    s.eval()
    with torch.no_grad():
        s(torch.randn(1, 128, *FEAT_HW))
    c = copy.deepcopy(s)
    with torch.no_grad():
        torch.testing.assert_close(c._dense_embedding(), s._dense_embedding())


def test_export_traces_the_embedding_and_leaves_the_cache_alone():
    """torch.export under no_grad: the embedding table is computed in the graph, the eager cache is not touched."""
    s = make_sampler()
    randomize_bn(s)
    s.eval()
    feats = torch.randn(1, 128, *FEAT_HW)
    with torch.no_grad():
        expected = s(feats)
        cached = s._embedding_cache
        assert cached is not None
        program = torch.export.export(s, (feats,))
    assert s._embedding_cache is not None and s._embedding_cache[2] is cached[2]
    with torch.no_grad():
        got = program.module()(feats)
        for key in ("seg", "center", "offset"):
            torch.testing.assert_close(got[key], expected[key])
        # The table is an op of the program, not a constant frozen from the cache: the program shares the
        # parameters, so an in-place write to one shows in its output exactly as in an uncached forward.
        s.embedding.mlp[4].bias.add_(1.0)
        got = program.module()(feats)
    changed = s(feats)  # grad enabled: the table is recomputed, no cache
    assert not torch.allclose(changed["seg"], expected["seg"])
    for key in ("seg", "center", "offset"):
        torch.testing.assert_close(got[key], changed[key])
