"""BEV samplers: lift image features onto the BEV lattice and decode them (each owns its decoder and heads)."""

from bev360.models.samplers.coarse_fine import CoarseFineSampler
from bev360.models.samplers.dense import DenseSampler

__all__ = ["CoarseFineSampler", "DenseSampler"]
