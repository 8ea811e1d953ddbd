"""Helpers for tests that need a store in a state the store API refuses to make."""

from __future__ import annotations

from pathlib import Path


def set_stored_hand_model(path: Path, identity: dict) -> None:
    """Overwrite the hand-model identity of the store at `path` (a test's own copy), bypassing the store's
    refusal to change it: how a MANO dataset looks to a machine without the MANO files, or a foreign model."""
    import icechunk
    import zarr

    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(path)))
    session = repo.writable_session("main")
    zarr.open_group(session.store, mode="r+").attrs["hand_model"] = dict(identity)
    session.commit("test: replace the hand model identity")
