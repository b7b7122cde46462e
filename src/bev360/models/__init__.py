"""BEV networks: backbones, necks, samplers (each with its decoder and heads) and their assembly."""

from bev360.models.backbones import Backbone
from bev360.models.hub import ModelCardInfo
from bev360.models.necks import AGPNeck, UpsampleConcatNeck
from bev360.models.net import BEVNet, build_net
from bev360.models.samplers import CoarseFineSampler, DenseSampler

__all__ = [
    "AGPNeck",
    "BEVNet",
    "Backbone",
    "CoarseFineSampler",
    "DenseSampler",
    "ModelCardInfo",
    "UpsampleConcatNeck",
    "build_net",
]
