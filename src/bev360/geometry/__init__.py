"""Camera and BEV-grid geometry: the one place projections and cell conversions are defined."""

from bev360.geometry.camera import REFERENCE_FOV_DEG, DualFisheyeCamera
from bev360.geometry.grid import REFERENCE_HEIGHTS, REFERENCE_RANGES_M, BEVGrid

__all__ = ["BEVGrid", "DualFisheyeCamera", "REFERENCE_FOV_DEG", "REFERENCE_HEIGHTS", "REFERENCE_RANGES_M"]
