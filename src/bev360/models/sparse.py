"""Pure-PyTorch sparse 2D ops on lists of active BEV sites, standing in for spconv.

Facts: docs/reference.md#sparse-u-net (the layers of the coarse/fine U-Net) and #dense-emulation-of-sparse-ops
(their exact dense emulation).

A level of the U-Net is a :class:`SparseLayout` (the active sites: ``(N, 3)`` integer ``[batch, row, col]``
indices on a ``B × H × W`` grid) plus a ``(N, C)`` feature matrix, together a :class:`SparseMap`. Every op has two
exact implementations:

* ``"gather"``: im2col over the active sites' neighbour lists (one gather of the ``k × k`` neighbours per site,
  zero where inactive, then one matmul with the ``(k·k·C_in, C_out)`` weight). Its cost is proportional to the
  number of active sites, which is what makes sparse sampling pay at the finest levels.
* ``"dense"``: scatter the list into a zero-filled grid, run the ordinary dense op, read the active sites back.
  Cheaper when the grid is (nearly) full, as at the coarse levels and at evaluation.

``"auto"`` picks ``"gather"`` below ``dense_threshold`` occupancy and ``"dense"`` above. Both give the same numbers
(up to float rounding); the tests check each against the dense emulation (#dense-emulation-of-sparse-ops).

No op reads device data back to the host except the ``nonzero`` that lists a data-dependent active set
(``SparseLayout.from_mask``); a layout that covers its whole grid (:meth:`SparseLayout.full`, and every pooling of
one) needs none. The consistency checks that would read data (site bounds, duplicate sites, equal layouts in
:func:`sparse_add`) run only when the environment variable ``BEV360_DEBUG_CHECKS`` is set to a true value
(``1``, ``true``, ``yes``, ``on``): on a GPU each of them would stall the host until the device catches up.

Weights use PyTorch's layouts (``SubMConv2d`` is an ``nn.Conv2d``, ``SparseInverseConv2d`` an
``nn.ConvTranspose2d``), so a dense network with the same weights is the reference computation.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Occupancy above which ``mode="auto"`` switches from the gather path to the masked-dense path.
DENSE_THRESHOLD = 0.5
CONV_MODES = ("auto", "gather", "dense")
#: Environment variable that turns on the data-reading consistency checks (see the module docstring).
DEBUG_CHECKS_ENV = "BEV360_DEBUG_CHECKS"


def debug_checks_enabled() -> bool:
    """Whether ``BEV360_DEBUG_CHECKS`` asks for the consistency checks that read device data on the host."""
    # Read on every call, so a test or a debugging session can switch it without re-importing the module.
    return os.environ.get(DEBUG_CHECKS_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def _pair(v: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(v, int):
        return (v, v)
    a, b = v
    return (int(a), int(b))


class SparseLayout:
    """Active sites of one BEV level: ``(N, 3)`` long ``[batch, row, col]`` indices on a ``B × H × W`` grid.

    Sites must be unique and inside the grid; their order is the row order of the feature matrices living on this
    layout. Both rules are checked only under ``BEV360_DEBUG_CHECKS`` (the checks read the device). ``index_map``,
    the (B, H, W) table of each cell's row (−1 where inactive), may be passed when the caller already has it; it is
    trusted. Neighbour tables are built on first use and cached on the layout.
    """

    def __init__(
        self,
        indices: Tensor,
        batch_size: int,
        shape: Sequence[int],
        *,
        index_map: Tensor | None = None,
    ) -> None:
        if indices.dim() != 2 or indices.shape[1] != 3:
            raise ValueError(
                f"SparseLayout indices must be (N, 3) [batch, row, col], got {tuple(indices.shape)}"
            )
        self.indices = indices.long()
        # Not int(): under torch.export a symbolic batch size stays symbolic (a dynamic batch dimension).
        self.batch_size = batch_size
        self.shape = (int(shape[0]), int(shape[1]))
        h, w = self.shape
        n = self.indices.shape[0]
        if n > self.batch_size * h * w:
            raise ValueError(
                f"SparseLayout has {n} sites but a {self.batch_size}×{h}×{w} grid has only "
                f"{self.batch_size * h * w} cells, so some are duplicates"
            )
        check = debug_checks_enabled()
        if check and n:
            lo, hi = self.indices.amin(0), self.indices.amax(0)
            bound = torch.tensor([self.batch_size, h, w], device=hi.device)
            if bool((lo < 0).any()) or bool((hi >= bound).any()):
                raise ValueError(
                    f"SparseLayout indices fall outside the {self.batch_size}×{h}×{w} grid "
                    f"(min {lo.tolist()}, max {hi.tolist()})"
                )
        if index_map is None:
            index_map = torch.full((self.batch_size, h, w), -1, dtype=torch.long, device=self.indices.device)
            b, r, c = self.indices.unbind(1)
            index_map[b, r, c] = torch.arange(n, device=self.indices.device)
        self.index_map = index_map
        if check and int((self.index_map >= 0).sum()) != n:
            raise ValueError("SparseLayout indices contain duplicate sites")
        self._cache: dict[tuple, object] = {}

    @classmethod
    def full(
        cls, batch_size: int, shape: Sequence[int], device: torch.device | str | None = None
    ) -> SparseLayout:
        """Layout of every cell of a ``batch_size × H × W`` grid in raster order (as ``from_mask`` of all True)."""
        h, w = int(shape[0]), int(shape[1])
        flat = torch.arange(batch_size * h * w, device=device)
        # Built from the shape alone: no nonzero, hence no device→host sync, and the index map is the raster index.
        indices = torch.stack((flat // (h * w), (flat // w) % h, flat % w), dim=1)
        return cls(indices, batch_size, (h, w), index_map=flat.view(batch_size, h, w))

    @classmethod
    def from_mask(cls, mask: Tensor) -> SparseLayout:
        """Layout of the True cells of a (B, H, W) or (B, 1, H, W) bool mask, in raster order."""
        if mask.dim() == 4:
            if mask.shape[1] != 1:
                raise ValueError(f"mask must be (B, H, W) or (B, 1, H, W), got {tuple(mask.shape)}")
            mask = mask[:, 0]
        if mask.dim() != 3:
            raise ValueError(f"mask must be (B, H, W) or (B, 1, H, W), got {tuple(mask.shape)}")
        return cls(mask.bool().nonzero(), mask.shape[0], mask.shape[1:])

    # ------------------------------------------------------------------ properties
    @property
    def num_sites(self) -> int:
        return self.indices.shape[0]

    @property
    def device(self) -> torch.device:
        return self.indices.device

    @property
    def is_full(self) -> bool:
        """Whether every cell of the grid is active (known from the site count: sites are unique)."""
        h, w = self.shape
        return self.num_sites == self.batch_size * h * w

    @property
    def occupancy(self) -> float:
        """Fraction of the B·H·W cells that are active."""
        if self.is_full:  # known without dividing sizes, which a symbolic batch size cannot be
            return 1.0
        h, w = self.shape
        return self.num_sites / float(self.batch_size * h * w)

    def mask(self) -> Tensor:
        """(B, 1, H, W) bool mask of the active sites."""
        return (self.index_map >= 0)[:, None]

    # ------------------------------------------------------------------ neighbour tables
    def _lookup(self, b: Tensor, r: Tensor, c: Tensor) -> Tensor:
        """Row index of site (b, r, c), or ``num_sites`` (the zero/-inf sentinel row) if inactive or off-grid."""
        h, w = self.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        idx = self.index_map[b, r.clamp(0, h - 1), c.clamp(0, w - 1)]
        idx = torch.where(inside & (idx >= 0), idx, torch.full_like(idx, self.num_sites))
        return idx

    def neighbors(self, kernel_size: int | Sequence[int], dilation: int = 1) -> Tensor:
        """(N, kh·kw) rows of each site's k×k neighbours in raster order (centred); ``N`` marks an inactive one."""
        kh, kw = _pair(kernel_size)
        if kh % 2 == 0 or kw % 2 == 0:
            raise ValueError(f"submanifold kernels must be odd, got {kh}×{kw}")
        key = ("subm", kh, kw, dilation)
        if key not in self._cache:
            dy = (torch.arange(kh, device=self.device) - kh // 2) * dilation
            dx = (torch.arange(kw, device=self.device) - kw // 2) * dilation
            oy, ox = torch.meshgrid(dy, dx, indexing="ij")
            b, r, c = (t[:, None] for t in self.indices.unbind(1))
            self._cache[key] = self._lookup(
                b.expand(-1, kh * kw), r + oy.reshape(1, -1), c + ox.reshape(1, -1)
            )
        return self._cache[key]  # type: ignore[return-value]

    def pooled(
        self,
        kernel_size: int | Sequence[int] = 3,
        stride: int | Sequence[int] = 2,
        padding: int | Sequence[int] = 1,
    ) -> SparseLayout:
        """Layout after a sparse max-pool / strided conv: every output cell whose window holds an active site."""
        k, s, p = _pair(kernel_size), _pair(stride), _pair(padding)
        key = ("pooled", k, s, p)
        if key not in self._cache:
            if self.is_full:
                # Every window of a full grid holds an active cell (padding < kernel), so the output is full too.
                (h, w), (kh, kw), (sh, sw), (ph, pw) = self.shape, k, s, p
                out_shape = ((h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1)
                self._cache[key] = SparseLayout.full(self.batch_size, out_shape, self.device)
            else:
                # A pool over the boolean occupancy: O(H·W) comparisons, no feature FLOPs.
                m = F.max_pool2d(self.mask().to(torch.float32), k, s, p) > 0
                self._cache[key] = SparseLayout.from_mask(m)
        return self._cache[key]  # type: ignore[return-value]

    def window_sources(
        self,
        out: SparseLayout,
        kernel_size: int | Sequence[int],
        stride: int | Sequence[int],
        padding: int | Sequence[int],
    ) -> Tensor:
        """(N_out, kh·kw) rows of this layout read by each output site of a strided window op (input = s·q − p + k)."""
        (kh, kw), (sh, sw), (ph, pw) = _pair(kernel_size), _pair(stride), _pair(padding)
        ky = torch.arange(kh, device=self.device)
        kx = torch.arange(kw, device=self.device)
        oy, ox = (t.reshape(1, -1) for t in torch.meshgrid(ky, kx, indexing="ij"))
        b, q_r, q_c = (t[:, None] for t in out.indices.unbind(1))
        return self._lookup(b.expand(-1, kh * kw), q_r * sh - ph + oy, q_c * sw - pw + ox)

    def transposed_sources(
        self,
        out: SparseLayout,
        kernel_size: int | Sequence[int],
        stride: int | Sequence[int],
        padding: int | Sequence[int],
    ) -> Tensor:
        """(N_out, kh·kw) rows of this (coarse) layout feeding each output site of a transposed conv.

        Output p receives input q through kernel tap k when p = s·q − pad + k (conv_transpose2d's rule).
        """
        (kh, kw), (sh, sw), (ph, pw) = _pair(kernel_size), _pair(stride), _pair(padding)
        ky = torch.arange(kh, device=self.device)
        kx = torch.arange(kw, device=self.device)
        oy, ox = (t.reshape(1, -1) for t in torch.meshgrid(ky, kx, indexing="ij"))
        b, p_r, p_c = (t[:, None] for t in out.indices.unbind(1))
        num_r, num_c = p_r + ph - oy, p_c + pw - ox
        q_r, q_c = torch.div(num_r, sh, rounding_mode="floor"), torch.div(num_c, sw, rounding_mode="floor")
        idx = self._lookup(b.expand(-1, kh * kw), q_r, q_c)
        exact = (num_r - q_r * sh == 0) & (num_c - q_c * sw == 0)
        return torch.where(exact, idx, torch.full_like(idx, self.num_sites))


@dataclass
class SparseMap:
    """Features ``(N, C)`` of the active sites of ``layout``."""

    features: Tensor
    layout: SparseLayout

    def __post_init__(self) -> None:
        if self.features.dim() != 2 or self.features.shape[0] != self.layout.num_sites:
            raise ValueError(
                f"SparseMap features must be (N={self.layout.num_sites}, C), got {tuple(self.features.shape)}"
            )

    @property
    def channels(self) -> int:
        return int(self.features.shape[1])

    def with_features(self, features: Tensor) -> SparseMap:
        """Same layout, new features."""
        return SparseMap(features, self.layout)

    def dense(self, fill: float = 0.0) -> Tensor:
        """(B, C, H, W) grid with the features at active sites and ``fill`` elsewhere."""
        h, w = self.layout.shape
        grid = self.features.new_full((self.layout.batch_size, h, w, self.channels), fill)
        b, r, c = self.layout.indices.unbind(1)
        return grid.index_put((b, r, c), self.features).permute(0, 3, 1, 2)

    @classmethod
    def from_dense(cls, x: Tensor, layout: SparseLayout) -> SparseMap:
        """Read a (B, C, H, W) grid at the active sites of ``layout``."""
        if x.dim() != 4 or x.shape[0] != layout.batch_size or tuple(x.shape[2:]) != layout.shape:
            raise ValueError(
                f"grid {tuple(x.shape)} does not match layout {layout.batch_size}×C×{layout.shape[0]}×{layout.shape[1]}"
            )
        b, r, c = layout.indices.unbind(1)
        return cls(x.permute(0, 2, 3, 1)[b, r, c], layout)


def _check_mode(mode: str) -> None:
    if mode not in CONV_MODES:
        raise ValueError(f"sparse op mode must be one of {CONV_MODES}, got {mode!r}")


def _resolve_mode(mode: str, layout: SparseLayout, dense_threshold: float) -> str:
    _check_mode(mode)
    if mode == "auto":
        return "dense" if layout.occupancy >= dense_threshold else "gather"
    return mode


def _gather_rows(features: Tensor, rows: Tensor, fill: float) -> Tensor:
    """features[rows] with row ``N`` (the sentinel) reading ``fill``: (N_out, K, C)."""
    pad = features.new_full((1, features.shape[1]), fill)
    return torch.cat((features, pad), 0)[rows]


# ---------------------------------------------------------------------- functional ops
def submanifold_conv2d(
    x: SparseMap,
    weight: Tensor,
    bias: Tensor | None = None,
    mode: str = "auto",
    dense_threshold: float = DENSE_THRESHOLD,
) -> SparseMap:
    """Submanifold conv (odd k×k, stride 1): outputs at the input's active sites, inactive inputs read as 0."""
    c_out, c_in, kh, kw = weight.shape
    if x.channels != c_in:
        raise ValueError(
            f"submanifold_conv2d weight expects {c_in} input channels, features have {x.channels}"
        )
    if _resolve_mode(mode, x.layout, dense_threshold) == "dense":
        y = F.conv2d(x.dense(), weight, bias, padding=(kh // 2, kw // 2))
        return SparseMap.from_dense(y, x.layout)
    cols = _gather_rows(x.features, x.layout.neighbors((kh, kw)), 0.0)  # (N, kh·kw, C_in)
    w = weight.permute(2, 3, 1, 0).reshape(kh * kw * c_in, c_out)  # tap-major, matching the neighbour order
    y = cols.reshape(cols.shape[0], kh * kw * c_in) @ w
    if bias is not None:
        y = y + bias
    return x.with_features(y)


def sparse_max_pool2d(
    x: SparseMap,
    kernel_size: int | Sequence[int] = 3,
    stride: int | Sequence[int] = 2,
    padding: int | Sequence[int] = 1,
    mode: str = "auto",
    dense_threshold: float = DENSE_THRESHOLD,
) -> SparseMap:
    """Sparse max-pool: output sites = windows holding an active site, value = max over the active ones."""
    out = x.layout.pooled(kernel_size, stride, padding)
    if _resolve_mode(mode, x.layout, dense_threshold) == "dense":
        y = F.max_pool2d(x.dense(fill=float("-inf")), _pair(kernel_size), _pair(stride), _pair(padding))
        return SparseMap.from_dense(y, out)
    src = x.layout.window_sources(out, kernel_size, stride, padding)
    # Every output window holds at least one active site, so -inf never survives the max.
    vals = _gather_rows(x.features, src, float("-inf")).max(dim=1).values
    return SparseMap(vals, out)


def sparse_inverse_conv2d(
    x: SparseMap,
    weight: Tensor,
    target: SparseLayout,
    stride: int | Sequence[int] = 2,
    padding: int | Sequence[int] = 1,
    bias: Tensor | None = None,
    mode: str = "auto",
    dense_threshold: float = DENSE_THRESHOLD,
) -> SparseMap:
    """Inverse (transposed) conv of a pooled level back onto ``target`` (the pre-pool active set).

    Equals ``conv_transpose2d`` on the zero-filled coarse grid read at ``target``'s sites
    (docs/reference.md#dense-emulation-of-sparse-ops).
    """
    c_in, c_out, kh, kw = weight.shape
    if x.channels != c_in:
        raise ValueError(
            f"sparse_inverse_conv2d weight expects {c_in} input channels, features have {x.channels}"
        )
    if target.batch_size != x.layout.batch_size:
        raise ValueError("sparse_inverse_conv2d: target layout has a different batch size")
    (sh, sw), (ph, pw) = _pair(stride), _pair(padding)
    if _resolve_mode(mode, target, dense_threshold) == "dense":
        (hc, wc), (hf, wf) = x.layout.shape, target.shape
        op = (hf - ((hc - 1) * sh - 2 * ph + kh), wf - ((wc - 1) * sw - 2 * pw + kw))
        if not (0 <= op[0] < sh and 0 <= op[1] < sw):
            raise ValueError(
                f"sparse_inverse_conv2d cannot map a {hc}×{wc} grid onto {hf}×{wf} with stride {stride}, padding {padding}"
            )
        y = F.conv_transpose2d(x.dense(), weight, bias, stride=(sh, sw), padding=(ph, pw), output_padding=op)
        return SparseMap.from_dense(y, target)
    cols = _gather_rows(x.features, x.layout.transposed_sources(target, (kh, kw), (sh, sw), (ph, pw)), 0.0)
    w = weight.permute(2, 3, 0, 1).reshape(kh * kw * c_in, c_out)
    y = cols.reshape(cols.shape[0], kh * kw * c_in) @ w
    if bias is not None:
        y = y + bias
    return SparseMap(y, target)


def sparse_relu(x: SparseMap) -> SparseMap:
    """ReLU of the active features (inactive sites stay inactive, i.e. zero)."""
    return x.with_features(F.relu(x.features))


def sparse_add(x: SparseMap, y: SparseMap) -> SparseMap:
    """Sum of two maps on the same layout (skip connections)."""
    a, b = x.layout, y.layout
    if a is not b:
        # The site lists themselves are compared only under BEV360_DEBUG_CHECKS (torch.equal reads the device).
        if (a.num_sites, a.batch_size, a.shape) != (b.num_sites, b.batch_size, b.shape) or (
            debug_checks_enabled() and not torch.equal(a.indices, b.indices)
        ):
            raise ValueError("sparse_add needs both maps on the same active sites")
    return x.with_features(x.features + y.features)


# ---------------------------------------------------------------------- modules
class SubMConv2d(nn.Conv2d):
    """Submanifold k×k conv (odd k, stride 1) on a :class:`SparseMap`; weights laid out as ``nn.Conv2d``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        bias: bool = False,
        mode: str = "auto",
        dense_threshold: float = DENSE_THRESHOLD,
    ) -> None:
        if kernel_size % 2 == 0:
            raise ValueError(f"SubMConv2d needs an odd kernel, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, padding=kernel_size // 2, bias=bias)
        _check_mode(mode)
        self.mode = mode
        self.dense_threshold = dense_threshold

    def forward(self, x: SparseMap) -> SparseMap:  # type: ignore[override]
        """Sparse features on layout L → (N_L, out_channels) on the same layout."""
        return submanifold_conv2d(x, self.weight, self.bias, self.mode, self.dense_threshold)


class SparseInverseConv2d(nn.ConvTranspose2d):
    """Inverse of a stride-2 pool: transposed 3×3 conv onto a given finer layout; weights as ``nn.ConvTranspose2d``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 2,
        padding: int = 1,
        bias: bool = False,
        mode: str = "auto",
        dense_threshold: float = DENSE_THRESHOLD,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=bias)
        _check_mode(mode)
        self.mode = mode
        self.dense_threshold = dense_threshold

    def forward(self, x: SparseMap, target: SparseLayout) -> SparseMap:  # type: ignore[override]
        """Coarse sparse features → features on ``target`` (the layout the matching pool started from)."""
        padding = self.padding
        assert not isinstance(padding, str)  # ConvTranspose2d rejects string padding
        return sparse_inverse_conv2d(
            x, self.weight, target, self.stride, padding, self.bias, self.mode, self.dense_threshold
        )


class SparseMaxPool2d(nn.Module):
    """Sparse max-pool (spconv SparseMaxPool2d semantics): inactive cells never win the max."""

    def __init__(
        self,
        kernel_size: int = 3,
        stride: int = 2,
        padding: int = 1,
        mode: str = "auto",
        dense_threshold: float = DENSE_THRESHOLD,
    ) -> None:
        super().__init__()
        _check_mode(mode)
        self.kernel_size, self.stride, self.padding = kernel_size, stride, padding
        self.mode = mode
        self.dense_threshold = dense_threshold

    def forward(self, x: SparseMap) -> SparseMap:
        """Features on layout L → features on ``L.pooled(...)``."""
        return sparse_max_pool2d(
            x, self.kernel_size, self.stride, self.padding, self.mode, self.dense_threshold
        )


class SparseBatchNorm(nn.Module):
    """BatchNorm whose batch statistics come from the active sites only (the zero-filled grid never enters).

    The statistics live in the child ``norm``, a plain ``nn.BatchNorm1d`` over the ``(N, C)`` feature matrix. Being
    a wrapper rather than a BatchNorm subclass is what lets ``SyncBatchNorm.convert_sync_batchnorm`` (torch's,
    Lightning's or timm's) swap ``norm`` for a ``SyncBatchNorm`` while this module keeps its sparse forward.
    Checkpoints written when this class was a BatchNorm1d subclass (keys ``<name>.weight``, ...) still load: their
    keys are renamed to ``<name>.norm.weight``, ... on load.
    """

    _STATE_NAMES = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")

    def __init__(
        self,
        num_features: int,
        eps: float = 1e-5,
        momentum: float | None = 0.1,
        affine: bool = True,
        track_running_stats: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(
            num_features, eps, momentum, affine, track_running_stats, device=device, dtype=dtype
        )
        self.register_load_state_dict_pre_hook(_rename_flat_batch_norm_keys)

    # Read-only views of the inner BatchNorm, so code written against the BatchNorm1d subclass keeps working.
    @property
    def num_features(self) -> int:
        return self.norm.num_features

    @property
    def eps(self) -> float:
        return self.norm.eps

    @property
    def momentum(self) -> float | None:
        return self.norm.momentum

    @property
    def weight(self) -> Tensor | None:
        return self.norm.weight

    @property
    def bias(self) -> Tensor | None:
        return self.norm.bias

    @property
    def running_mean(self) -> Tensor | None:
        return self.norm.running_mean

    @property
    def running_var(self) -> Tensor | None:
        return self.norm.running_var

    @property
    def num_batches_tracked(self) -> Tensor | None:
        return self.norm.num_batches_tracked

    def forward(self, x: SparseMap) -> SparseMap:
        """Normalise the (N, C) active features; running statistics update as for BatchNorm1d."""
        return x.with_features(self.norm(x.features))


def _rename_flat_batch_norm_keys(
    module: nn.Module,
    state_dict: dict[str, Tensor],
    prefix: str,
    local_metadata: dict,
    strict: bool,
    missing_keys: list[str],
    unexpected_keys: list[str],
    error_msgs: list[str],
) -> None:
    """Load-state-dict pre-hook: ``<prefix>weight`` (the former flat layout) → ``<prefix>norm.weight``."""
    for name in SparseBatchNorm._STATE_NAMES:
        old, new = prefix + name, prefix + "norm." + name
        if old in state_dict and new not in state_dict:
            state_dict[new] = state_dict.pop(old)
