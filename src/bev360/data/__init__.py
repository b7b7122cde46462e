"""Dur360BEV data layer: on-disk layout, image re-arrangement, BEV targets, dataset and datamodule.

Heavy members (torch datasets, the Lightning datamodule) load on first use, so ``import bev360.data.layout``
stays light for tools that only read or write files.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from bev360.data import layout
from bev360.data.errors import DatasetFormatError, DatasetLayoutError

if TYPE_CHECKING:
    from bev360.data.datamodule import Dur360BEVDataModule
    from bev360.data.dataset import Dur360BEVDataset, collate_bev
    from bev360.data.images import raw_to_upright, upright_to_raw
    from bev360.data.targets import rasterize, rasterize_labels

_LAZY = {
    "raw_to_upright": "bev360.data.images",
    "upright_to_raw": "bev360.data.images",
    "rasterize": "bev360.data.targets",
    "rasterize_labels": "bev360.data.targets",
    "Dur360BEVDataset": "bev360.data.dataset",
    "collate_bev": "bev360.data.dataset",
    "Dur360BEVDataModule": "bev360.data.datamodule",
}

__all__ = [
    "layout",
    "DatasetLayoutError",
    "DatasetFormatError",
    "raw_to_upright",
    "upright_to_raw",
    "rasterize",
    "rasterize_labels",
    "Dur360BEVDataset",
    "collate_bev",
    "Dur360BEVDataModule",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'bev360.data' has no attribute {name!r}")
