"""Errors a user can cause; the CLI prints them as one line and exits with code 2."""

from __future__ import annotations


class ContactArtError(Exception):
    """Bad input from the user: a missing file, a corrupt store, a wrong shape, an unknown name."""


class StoreError(ContactArtError):
    """The dataset store is missing, corrupt or of an unsupported schema."""


class MissingArrayError(StoreError):
    """A stored group has no array of the asked name (e.g. an episode recorded without a hand)."""


class SchemaError(StoreError):
    """A stored array or attribute does not follow the schema."""


class AssetError(ContactArtError):
    """An asset folder or asset file is broken."""


class HandModelError(ContactArtError):
    """A hand model file is missing or malformed."""


class InteropError(ContactArtError):
    """An export or import to another tool's format (ManiSkill3, HDF5, LeRobot) cannot proceed."""
