"""contactart_data: hand-object interaction in SAPIEN as a versioned, multi-view, contact-labelled dataset."""

from __future__ import annotations

from typing import Any

from contactart_data._version import __version__
from contactart_data.errors import ContactArtError

# The torch loaders are imported on first use, so `import contactart_data` stays cheap (no torch, no icechunk).
_LAZY = {"PointCloudDataset", "FrameDataset", "SequenceDataset"}

__all__ = ["ContactArtError", "FrameDataset", "PointCloudDataset", "SequenceDataset", "__version__"]


def __getattr__(name: str) -> Any:
    """Lazy access to the loaders."""
    if name in _LAZY:
        from contactart_data import loaders

        return getattr(loaders, name)
    raise AttributeError(f"module 'contactart_data' has no attribute {name!r}")
