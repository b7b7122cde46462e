"""Coarse/fine (PointBeV-style) BEV sampler: sampled pillars → embedding + height MLP → sparse U-Net → sparse heads.

Facts: docs/reference.md (#coarse-fine-model: architecture; #coarse-fine-loss-masking: losses;
#coarse-fine-parameter-counts; #reference-quirks: quirks).

Training runs two passes through the same layers: N_coarse random pillars, then N_fine pillars around the
N_anchor best coarse scores; the two outputs are averaged where both sampled. Evaluation runs one pass over all
pillars. Every op is pure PyTorch (``bev360.models.sparse``); cost at the two finest U-Net levels scales with the
number of sampled pillars.

Three switches keep reference behaviour that moves published numbers (``conf/compat/paper.yaml`` turns all on):
``shared_coarse_permutation`` draws one coarse permutation for the whole batch (#quirk-shared-coarse-permutation),
``fine_order="raster"`` truncates the fine pillars in raster order of the lattice index, not by score
(#quirk-fine-truncation-in-raster-order), and ``embedding_coords="raw_metres"`` feeds the Fourier embedding raw
metres (x forward, y left, z **down**, the reference's frame, #lifting-lattice), which alias to a handful of codes
(#quirk-raw-metre-embedding). The clean defaults draw one permutation per sample, keep the best-scoring fine
pillars, and embed grid coordinates normalised to [−1, 1] (``BEVGrid.normalized_coords``).

Host syncs: a training forward reads the device only for the ``nonzero`` of each data-dependent pooled layout
(3 per pass); an evaluation forward, whose layouts are all full grids, never does. The consistency checks that read
the device run only under ``BEV360_DEBUG_CHECKS`` (``bev360.models.sparse``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.optim.optimizer import register_optimizer_step_post_hook

from bev360.geometry import BEVGrid, DualFisheyeCamera
from bev360.models.heads import SparseHeads, _SparseHead
from bev360.models.sparse import (
    CONV_MODES,
    DENSE_THRESHOLD,
    SparseBatchNorm,
    SparseInverseConv2d,
    SparseLayout,
    SparseMap,
    SparseMaxPool2d,
    SubMConv2d,
    sparse_add,
    sparse_relu,
    submanifold_conv2d,
)

FINE_ORDERS = ("score", "raster")
EMBEDDING_COORDS = ("normalized", "raw_metres")
OUTPUT_KEYS = ("seg", "center", "offset")

#: Optimizer steps taken in this process by any ``torch.optim.Optimizer``; part of the cached-embedding key.
_optimizer_steps = 0


def _count_optimizer_step(optimizer: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
    global _optimizer_steps
    _optimizer_steps += 1


# Fused optimizers write parameters without bumping their version counters, so the cached evaluation embedding
# cannot rely on those alone; a global post-step hook (host-side, no sync) marks every step instead.
register_optimizer_step_post_hook(_count_optimizer_step)


def fourier_frequencies(num_freqs: int) -> list[float]:
    """Frequencies b_k = 2^(k−1) in integer arithmetic: {0, 1, 2, 4, …} (b_0 = 0 as the reference,
    docs/reference.md#coordinate-embedding-and-height-mlp).
    """
    return [float(2 ** (k - 1)) if k > 0 else 0.0 for k in range(num_freqs)]


class FourierEmbedding(nn.Module):
    """γ(p) = [cos 2πb_k p, sin 2πb_k p] per coordinate → MLP 6F → 256 → 256 → out (GELU), added per 3D point."""

    freq_table: Tensor

    def __init__(self, out_channels: int = 128, num_freqs: int = 8, hidden_channels: int = 256) -> None:
        super().__init__()
        if num_freqs < 1:
            raise ValueError(f"FourierEmbedding needs num_freqs >= 1, got {num_freqs}")
        self.freqs = fourier_frequencies(num_freqs)
        # A buffer, so the frequencies move with the module: building them per call from a list would copy from
        # the host (a stream sync on CUDA) in every forward. Powers of two stay exact in any float dtype.
        self.register_buffer("freq_table", torch.tensor(self.freqs, dtype=torch.float64), persistent=False)
        self.in_features = 3 * 2 * num_freqs
        self.mlp = nn.Sequential(
            nn.Linear(self.in_features, hidden_channels),
            nn.GELU(),
            nn.Linear(hidden_channels, hidden_channels),
            nn.GELU(),
            nn.Linear(hidden_channels, out_channels),
        )

    def encode(self, coords: Tensor) -> Tensor:
        """(..., 3) coordinates → (..., 6F) Fourier features, ordered [cos_0..cos_F−1, sin_0..sin_F−1] per axis."""
        b = self.freq_table.to(device=coords.device, dtype=torch.float64)
        # Phases reduced modulo one period in float64: b·p reaches 64·50 = 3200 cycles for raw metres, where
        # float32 would lose ~1e-3 rad; the exact aliasing
        # (docs/reference.md#quirk-raw-metre-embedding) then holds to rounding.
        cycles = coords.to(torch.float64)[..., None] * b
        phase = 2.0 * math.pi * (cycles - torch.floor(cycles))
        enc = torch.cat((torch.cos(phase), torch.sin(phase)), dim=-1)  # (..., 3, 2F)
        return enc.flatten(-2)

    def forward(self, coords: Tensor) -> Tensor:
        """(..., 3) coordinates → (..., out_channels)."""
        first = self.mlp[0]
        assert isinstance(first, nn.Linear)
        w = first.weight
        return self.mlp(self.encode(coords).to(w.dtype))


class SparseBasicBlock(nn.Module):
    """Two SubM 3×3 convs with BN (ReLU after the first), then the residual add when widths match, then ReLU.

    A block that changes width has no residual, as the reference
    (docs/reference.md#quirk-dead-downsample-branch); its 1×1+BN "downsample" branch, computed there but never
    added, is left out here.
    """

    def __init__(self, in_channels: int, out_channels: int, mode: str, dense_threshold: float) -> None:
        super().__init__()
        self.conv1 = SubMConv2d(in_channels, out_channels, 3, mode=mode, dense_threshold=dense_threshold)
        self.bn1 = SparseBatchNorm(out_channels)
        self.conv2 = SubMConv2d(out_channels, out_channels, 3, mode=mode, dense_threshold=dense_threshold)
        self.bn2 = SparseBatchNorm(out_channels)
        self.residual = in_channels == out_channels

    def forward(self, x: SparseMap) -> SparseMap:
        """(N, C_in) on layout L → (N, C_out) on L."""
        y = sparse_relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.residual:
            y = sparse_add(y, x)
        return sparse_relu(y)


class _UpStage(nn.Module):
    """Inverse conv onto the pre-pool layout + BN (the skip is added by the caller, no activation after)."""

    def __init__(self, in_channels: int, out_channels: int, mode: str, dense_threshold: float) -> None:
        super().__init__()
        self.conv = SparseInverseConv2d(
            in_channels, out_channels, 3, 2, 1, mode=mode, dense_threshold=dense_threshold
        )
        self.bn = SparseBatchNorm(out_channels)

    def forward(self, x: SparseMap, target: SparseLayout) -> SparseMap:
        """Coarse features → features on ``target``."""
        return self.bn(self.conv(x, target))


class SparseUNet(nn.Module):
    """The sparse U-Net of docs/reference.md#sparse-u-net (mid_c = 64): 7×7 stem, 3 levels of blocks and
    max-pools, 3 inverse convs + skips.

    ``fine_mode`` sets how the two finest levels (the input grid and its first pooling) compute ("auto": gather
    below ``dense_threshold`` occupancy, masked-dense above); the coarser levels are nearly full after two
    poolings and use the masked-dense ops (``coarse_mode``).
    """

    def __init__(
        self,
        in_channels: int = 128,
        mid_channels: int = 64,
        fine_mode: str = "auto",
        coarse_mode: str = "dense",
        dense_threshold: float = DENSE_THRESHOLD,
    ) -> None:
        super().__init__()
        c1, c2, c3 = mid_channels, 2 * mid_channels, 4 * mid_channels
        fm, cm, t = fine_mode, coarse_mode, dense_threshold
        self.first = nn.ModuleDict(
            {"conv": SubMConv2d(in_channels, c1, 7, mode=fm, dense_threshold=t), "bn": SparseBatchNorm(c1)}
        )
        self.layer_1 = nn.Sequential(SparseBasicBlock(c1, c1, fm, t), SparseBasicBlock(c1, c1, fm, t))
        self.down_1 = SparseMaxPool2d(3, 2, 1, mode=fm, dense_threshold=t)
        self.layer_2 = nn.Sequential(SparseBasicBlock(c1, c2, fm, t), SparseBasicBlock(c2, c2, fm, t))
        self.down_2 = SparseMaxPool2d(3, 2, 1, mode=fm, dense_threshold=t)
        self.layer_3 = nn.Sequential(SparseBasicBlock(c2, c3, cm, t), SparseBasicBlock(c3, c3, cm, t))
        self.down_3 = SparseMaxPool2d(3, 2, 1, mode=cm, dense_threshold=t)
        self.up_3 = _UpStage(c3, c2, cm, t)
        self.up_2 = _UpStage(c2, c1, fm, t)
        self.up_1 = _UpStage(c1, in_channels, fm, t)
        self.out_channels = in_channels

    def forward(self, x: SparseMap) -> SparseMap:
        """(N, C) pillar features on layout L → (N, C) on L."""
        a = sparse_relu(self.first["bn"](self.first["conv"](x)))
        a = self.layer_1(a)
        skip_2 = self.down_1(a)  # (N₁, 64) at ½ resolution
        b = self.layer_2(skip_2)
        skip_3 = self.down_2(b)  # (N₂, 128) at ¼
        c = self.layer_3(skip_3)
        d = self.down_3(c)  # (N₃, 256) at ⅛
        u = sparse_add(self.up_3(d, skip_3.layout), skip_3)
        u = sparse_add(self.up_2(u, skip_2.layout), skip_2)
        return sparse_add(self.up_1(u, x.layout), x)  # skip 1 = the U-Net input


class CoarseFineSampler(nn.Module):
    """PointBeV-style sampler: ``forward(feats (B, C, h, w)) -> dict(seg, center, offset, mask)`` on the BEV grid.

    Args:
        in_channels: channels of the stride-8 feature map (the neck's output, 128).
        grid, camera: the BEV lattice and the camera projecting it into the feature map.
        shared_coarse_permutation: one coarse permutation shared by the batch, as the reference; False draws one
            per sample (see the module docstring).
        fine_order: how active fine pillars are truncated: "score" (the window's best anchor score) or "raster"
            (lattice raster order, as the reference).
        embedding_coords: what the Fourier embedding sees: "normalized" ([−1, 1] per axis) or "raw_metres" (as the
            reference).
        n_coarse, n_anchor, n_fine: pillars per sample of the coarse pass, anchors, pillars of the fine pass
            (0 disables the fine pass).
        fine_window: side of the square window dilating each anchor (odd).
        embed, embed_freqs: add the Fourier coordinate embedding with that many frequencies per axis.
        mid_channels: width of the U-Net's first level (64).
        bev_channels: width of the pillar features, U-Net input/output and heads (128 as the reference); the
            dense sampler's parameter of the same name sets the same width there.
        conv_mode, dense_threshold: how the finest U-Net levels and the heads compute ("auto", "gather", "dense").
    """

    lattice_uv: Tensor
    embed_coords: Tensor

    def __init__(
        self,
        in_channels: int,
        grid: BEVGrid,
        camera: DualFisheyeCamera,
        shared_coarse_permutation: bool = False,
        fine_order: Literal["score", "raster"] = "score",
        embedding_coords: Literal["normalized", "raw_metres"] = "normalized",
        n_coarse: int = 2500,
        n_anchor: int = 100,
        n_fine: int = 2500,
        fine_window: int = 9,
        embed: bool = True,
        embed_freqs: int = 8,
        mid_channels: int = 64,
        bev_channels: int = 128,
        conv_mode: str = "auto",
        dense_threshold: float = DENSE_THRESHOLD,
    ) -> None:
        super().__init__()
        num_cells = grid.rows * grid.cols
        if fine_order not in FINE_ORDERS:
            raise ValueError(f"CoarseFineSampler fine_order must be one of {FINE_ORDERS}, got {fine_order!r}")
        if embedding_coords not in EMBEDDING_COORDS:
            raise ValueError(
                f"CoarseFineSampler embedding_coords must be one of {EMBEDDING_COORDS}, got {embedding_coords!r}"
            )
        if conv_mode not in CONV_MODES:
            raise ValueError(f"CoarseFineSampler conv_mode must be one of {CONV_MODES}, got {conv_mode!r}")
        if not 1 <= n_coarse <= num_cells:
            raise ValueError(
                f"n_coarse={n_coarse} must lie in [1, {num_cells}] for a {grid.rows}×{grid.cols} grid"
            )
        if not 0 <= n_fine <= num_cells:
            raise ValueError(
                f"n_fine={n_fine} must lie in [0, {num_cells}] for a {grid.rows}×{grid.cols} grid"
            )
        if n_fine > 0 and not 1 <= n_anchor <= n_coarse:
            raise ValueError(
                f"n_anchor={n_anchor} must lie in [1, n_coarse={n_coarse}]: anchors are coarse pillars"
            )
        if fine_window < 1 or fine_window % 2 == 0:
            raise ValueError(f"fine_window must be a positive odd size, got {fine_window}")
        self.in_channels = int(in_channels)
        self.grid, self.camera = grid, camera
        self.shared_coarse_permutation = bool(shared_coarse_permutation)
        self.fine_order, self.embedding_coords = fine_order, embedding_coords
        self.n_coarse, self.n_anchor, self.n_fine, self.fine_window = n_coarse, n_anchor, n_fine, fine_window
        self.conv_mode, self.dense_threshold = conv_mode, dense_threshold
        n_h = grid.num_heights

        # Lattice projected once; non-persistent so checkpoints stay geometry-free and .to(device) moves it.
        lattice = grid.lattice(torch.float64)  # (R, C, H, 3) LiDAR frame, z up
        uv = camera.project(lattice).reshape(num_cells, n_h, 2)
        self.register_buffer("lattice_uv", uv.to(torch.float32), persistent=False)
        if embedding_coords == "raw_metres":
            # The reference's frame for the embedding: x forward, y left, z down (raw metres,
            # docs/reference.md#quirk-raw-metre-embedding).
            coords = torch.stack((lattice[..., 0], lattice[..., 1], -lattice[..., 2]), dim=-1)
        else:
            coords = grid.normalized_coords(torch.float64)
        self.register_buffer(
            "embed_coords", coords.reshape(num_cells, n_h, 3).to(torch.float32), persistent=False
        )

        self.embedding = FourierEmbedding(self.in_channels, embed_freqs) if embed else None
        self.height_mlp = nn.Sequential(
            nn.Linear(self.in_channels * n_h, bev_channels),
            nn.ReLU(inplace=True),
            nn.Linear(bev_channels, bev_channels),
            nn.ReLU(inplace=True),
            nn.Linear(bev_channels, bev_channels),
            nn.ReLU(inplace=True),
            nn.Linear(bev_channels, bev_channels),
        )
        self.unet = SparseUNet(
            bev_channels, mid_channels, fine_mode=conv_mode, dense_threshold=dense_threshold
        )
        self.heads = SparseHeads(bev_channels, bev_channels)
        # (key, tensors the key names, table) of the last evaluation embedding, see _dense_embedding.
        self._embedding_cache: tuple[tuple, tuple[Tensor, ...], Tensor] | None = None

    @classmethod
    def default_neck(cls, in_channels: tuple[int, int]) -> nn.Module:
        """The neck this sampler is paired with in the reference: AGP to 128 channels
        (docs/reference.md#agp-neck).
        """
        from bev360.models.necks import AGPNeck

        return AGPNeck(in_channels, out_channels=128)

    # ------------------------------------------------------------------ module plumbing
    def train(self, mode: bool = True) -> CoarseFineSampler:
        """Switch mode and drop the cached evaluation embedding (also ``eval()``, e.g. after a ``.data`` write)."""
        self._embedding_cache = None
        return super().train(mode)

    def _apply(self, fn: Callable[[Tensor], Tensor], *args: Any, **kwargs: Any) -> CoarseFineSampler:
        self._embedding_cache = None  # a device/dtype move invalidates the cached table
        return super()._apply(fn, *args, **kwargs)

    def param_breakdown(self) -> dict[str, int]:
        """Parameter count per part (embedding, height MLP, U-Net, heads)."""
        parts = {
            "embedding": self.embedding,
            "height_mlp": self.height_mlp,
            "unet": self.unet,
            "heads": self.heads,
        }
        return {k: sum(p.numel() for p in m.parameters()) if m is not None else 0 for k, m in parts.items()}

    # ------------------------------------------------------------------ selection
    @property
    def num_cells(self) -> int:
        return self.grid.rows * self.grid.cols

    def coarse_indices(self, batch_size: int, device: torch.device) -> Tensor:
        """(B, n_coarse) flat BEV indices (row·cols + col) of random distinct pillars."""
        if self.shared_coarse_permutation:
            # The reference draws one permutation per forward, shared by every sample
            # (docs/reference.md#quirk-shared-coarse-permutation).
            perm = torch.randperm(self.num_cells, device=device)[: self.n_coarse]
            return perm.expand(batch_size, -1)
        return torch.rand(batch_size, self.num_cells, device=device).topk(self.n_coarse, dim=1).indices

    def select_fine(self, score: Tensor) -> Tensor:
        """(B, 1, R, C) coarse scores (0 where unsampled) → (B, n_fine) flat indices of the fine pillars.

        The top ``n_anchor`` scores per sample are dilated by a ``fine_window`` square (max-pool). Active pillars
        (inside a window) come first, then uniformly random inactive ones fill up to ``n_fine``. Among active ones,
        ``fine_order="score"`` ranks by the window's best anchor score (the max-pooled score), so truncation keeps
        the best neighbourhoods; "raster" ranks by raster order of the reference lattice index
        (docs/reference.md#fine-sampling, #quirk-fine-truncation-in-raster-order). One batched topk over a
        sort key; active keys lie in (1, 2], random keys in [0, 1).
        """
        b, _, rows, cols = score.shape
        flat = score.detach().to(torch.float32).reshape(b, rows * cols)
        top = flat.topk(self.n_anchor, dim=1).indices
        raster_order = self.fine_order == "raster"
        if raster_order:
            # The reference seeds a window at every top-k anchor, scored or not; only activity matters here.
            anchors = torch.zeros_like(flat).scatter_(1, top, 1.0)
        else:
            # Anchors only where a pillar was scored: an unsampled cell (score 0) never seeds a window.
            anchors = torch.zeros_like(flat).scatter_(1, top, flat.gather(1, top))
        k = self.fine_window
        dilated = F.max_pool2d(anchors.view(b, 1, rows, cols), k, 1, k // 2).reshape(b, rows * cols)
        active = dilated > 0
        if raster_order:
            # Lattice raster index of BEV cell (row, col): the lattice runs rear→front and right→left
            # (docs/reference.md#feature-pulling),
            # i.e. the reverse of the BEV flat order.
            raster = (rows * cols - 1) - torch.arange(rows * cols, device=flat.device, dtype=torch.float32)
            rank = 2.0 - raster / (rows * cols)
        else:
            rank = 1.0 + dilated
        key = torch.where(active, rank, torch.rand_like(flat))
        return key.topk(self.n_fine, dim=1).indices

    # ------------------------------------------------------------------ one pass
    def _layout(self, idx: Tensor) -> SparseLayout:
        b, n = idx.shape
        bi = torch.arange(b, device=idx.device)[:, None].expand(b, n)
        sites = torch.stack((bi, idx // self.grid.cols, idx % self.grid.cols), dim=-1).reshape(b * n, 3)
        return SparseLayout(sites, b, self.grid.shape)

    def _embedding_key(self) -> tuple:
        """Host-side fingerprint of everything the dense embedding table depends on; reads no device data."""
        assert self.embedding is not None
        tensors = [*self.embedding.parameters(), self.embed_coords]
        device = tensors[0].device.type
        autocast = (torch.is_autocast_enabled(device), torch.get_autocast_dtype(device))
        # Per tensor: identity and storage address (a replaced parameter or a rebound .data), the version counter
        # (in-place writes: load_state_dict's copy_, non-fused optimizers, no_grad updates), device and dtype.
        # Fused optimizers bump no version counter, hence the process-wide optimizer step count.
        return (
            _optimizer_steps,
            autocast,
            tuple((id(t), t.data_ptr(), t._version, t.device, t.dtype, t.shape) for t in tensors),
        )

    def _dense_embedding(self) -> Tensor:
        """(R·C, H, C) embedding of every lattice point; cached in evaluation while its inputs stay unchanged.

        The cache key (``_embedding_key``) sees optimizer steps, in-place writes, replaced tensors, device, dtype
        and autocast changes, without a device→host read. An in-place write through ``.data`` (which has its own
        version counter) is invisible to it: call ``eval()`` after one, as ``train()``/``eval()`` drop the cache.

        Under ``torch.export`` / ``torch.onnx.export`` / ``torch.compile`` tracing
        (``torch.compiler.is_compiling()``) the table is computed in the graph and the cache is neither read nor
        written: the key reads storage addresses and version counters, which traced (fake) tensors do not have,
        and a cached table would be baked into the exported program as a constant.
        """
        assert self.embedding is not None
        if self.training or torch.is_grad_enabled() or torch.compiler.is_compiling():
            return self.embedding(self.embed_coords)
        key = self._embedding_key()
        cache = self._embedding_cache
        if cache is not None and cache[0] == key:
            return cache[2]
        table = self.embedding(self.embed_coords)
        # The key holds id()s and addresses: keeping detached aliases of the tensors alive in the cache entry means
        # neither can be reused by another tensor while the entry stands.
        aliases = tuple(t.detach() for t in [*self.embedding.parameters(), self.embed_coords])
        self._embedding_cache = (key, aliases, table)
        return table

    def sample_points(self, feats: Tensor, idx: Tensor | None) -> Tensor:
        """(B, C, h, w) features, (B, N) flat pillar indices (None = all) → (B, N, H, C) bilinear samples.

        Only the selected pillars' lattice points are sampled (grid (B, N·H, 1, 2)), so the cost scales with N.
        """
        b, c = feats.shape[:2]
        n_h = self.grid.num_heights
        if idx is None:
            n = self.num_cells
            uv = self.lattice_uv.reshape(1, n * n_h, 1, 2).expand(b, -1, -1, -1)
        else:
            n = idx.shape[1]
            uv = self.lattice_uv[idx].reshape(b, n * n_h, 1, 2)
        # Sample in fp32 (or wider) even under autocast, as DenseSampler.lift: bf16 coordinates would be off by up to
        # 0.16 feature cells and collapse distinct positions, and autocast would run grid_sample itself in bf16.
        work = torch.promote_types(feats.dtype, torch.float32)
        with torch.autocast(device_type=feats.device.type, enabled=False):
            pts = F.grid_sample(
                feats.to(work), uv.to(work), mode="bilinear", padding_mode="zeros", align_corners=False
            )
        return pts.reshape(b, c, n, n_h).permute(0, 2, 3, 1).to(feats.dtype)

    def pillar_features(self, feats: Tensor, idx: Tensor | None) -> Tensor:
        """(B, C, h, w) features, (B, N) flat pillar indices (None = all) → (B, N, bev_channels) pillar vectors."""
        pts = self.sample_points(feats, idx)  # (B, N, H, C)
        b, n, n_h, c = pts.shape
        if self.embedding is not None:
            emb = self._dense_embedding() if idx is None else self.embedding(self.embed_coords[idx])
            pts = pts + emb.to(pts.dtype)
        # Channel-major then height, as the reference's (C·H) rearrangement
        # (docs/reference.md#coordinate-embedding-and-height-mlp).
        return self.height_mlp(pts.transpose(2, 3).reshape(b, n, c * n_h))

    def _heads(self, y: SparseMap) -> dict[str, Tensor]:
        """SparseHeads on the U-Net output; below the density threshold its weights run on the site list."""
        layout = y.layout
        mode = self.conv_mode
        if mode == "auto":
            mode = "dense" if layout.occupancy >= self.dense_threshold else "gather"
        if mode == "dense":
            return self.heads(y.dense(), layout.mask())
        # Same computation as SparseHeads.forward (SubM 3×3, per-site LayerNorm, ReLU, 1×1), on active sites only;
        # tests/models/samplers/test_coarse_fine.py checks the two agree.
        out = {}
        for name, head in self.heads.heads.items():
            assert isinstance(head, _SparseHead)
            hidden = submanifold_conv2d(y, head.conv.weight, None, mode="gather")
            h = F.relu(F.layer_norm(hidden.features, (hidden.channels,), eps=head.eps))
            h = F.linear(h, head.proj.weight.flatten(1), head.proj.bias)
            if name == "center":
                h = torch.sigmoid(h)  # densified afterwards, so unsampled cells stay 0 as in SparseHeads
            out[name] = SparseMap(h, layout).dense()
        return out

    def _pass(self, feats: Tensor, idx: Tensor | None) -> tuple[dict[str, Tensor], Tensor]:
        b = feats.shape[0]
        pillars = self.pillar_features(feats, idx)  # (B, N, 128)
        # All pillars: a full layout, whose pooled levels are full too, so no level needs a nonzero (host sync).
        layout = SparseLayout.full(b, self.grid.shape, feats.device) if idx is None else self._layout(idx)
        y = self.unet(SparseMap(pillars.reshape(-1, pillars.shape[-1]), layout))
        return self._heads(y), layout.mask()

    # ------------------------------------------------------------------ forward
    def forward(self, feats: Tensor) -> dict[str, Tensor]:
        """(B, C, h, w) stride-8 features → dict(seg logits, center in [0, 1], offset px, mask) on the BEV grid."""
        if feats.dim() != 4 or feats.shape[1] != self.in_channels:
            raise ValueError(
                f"CoarseFineSampler expects features (B, {self.in_channels}, h, w), got {tuple(feats.shape)}"
            )
        if not self.training:
            out, mask = self._pass(feats, None)
            return {**out, "mask": mask}
        coarse, coarse_mask = self._pass(feats, self.coarse_indices(feats.shape[0], feats.device))
        if self.n_fine == 0:
            return {**coarse, "mask": coarse_mask}
        with torch.no_grad():
            score = torch.sigmoid(coarse["seg"]) * coarse_mask
            fine_idx = self.select_fine(score)
        fine, fine_mask = self._pass(feats, fine_idx)
        # Average where both passes sampled a cell (seg logits, post-sigmoid centerness, offsets),
        # docs/reference.md#merging-coarse-and-fine-passes.
        count = (coarse_mask.to(coarse["seg"].dtype) + fine_mask.to(coarse["seg"].dtype)).clamp_min(1.0)
        out = {k: (coarse[k] + fine[k]) / count for k in OUTPUT_KEYS}
        return {**out, "mask": coarse_mask | fine_mask}
