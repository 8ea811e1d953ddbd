"""contactart_data: hand-object interaction in SAPIEN as a versioned, multi-view, contact-labelled dataset."""

from __future__ import annotations

from contactart_data.errors import ContactArtError

__version__ = "0.1.0"

__all__ = ["ContactArtError", "__version__"]
