"""Torch loaders over a contactart store: point clouds, frames and temporal windows (docs/loaders.md).

Names are imported on first use, so the index builder's subprocess imports neither torch nor the datasets.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "FrameDataset": "datasets", "PointCloudDataset": "datasets", "SequenceDataset": "datasets", "collate": "datasets",
    "rot6d": "targets", "set_pose_targets": "targets", "BlockShuffleSampler": "sampler",
    "icechunk_runtime_live": "index", "read_split_file": "index", "resolve_splits": "index", "split_of": "index",
    "Compose": "transforms", "Dropout": "transforms", "Jitter": "transforms", "RotateUp": "transforms",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    """Lazy access to the loader classes and helpers."""
    if name in _WHERE:
        return getattr(importlib.import_module(f"contactart_data.loaders.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'contactart_data.loaders' has no attribute {name!r}")
