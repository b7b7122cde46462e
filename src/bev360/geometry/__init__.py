"""Camera and BEV-grid geometry: the one place projections and cell conversions are defined."""

from bev360.geometry.camera import REFERENCE_FOV_DEG, DualFisheyeCamera
from bev360.geometry.equirect import (
    check_equirect_shape,
    directions_to_equirect,
    equirect_directions,
    equirect_remap,
    equirect_to_upright,
)
from bev360.geometry.grid import REFERENCE_HEIGHTS, REFERENCE_RANGES_M, BEVGrid

__all__ = [
    "BEVGrid",
    "DualFisheyeCamera",
    "REFERENCE_FOV_DEG",
    "REFERENCE_HEIGHTS",
    "REFERENCE_RANGES_M",
    "check_equirect_shape",
    "directions_to_equirect",
    "equirect_directions",
    "equirect_remap",
    "equirect_to_upright",
]
