"""Helpers for tests on stores: a store in a state the store API refuses to make, and comparing two stores."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def assert_stores_identical(a: Path, b: Path, at: str | None = None, at_b: str | None = None) -> str:
    """Every node, array (dtype, shape, bytes, layout) and attribute of store `a` at `at` equals store `b`'s at
    `at_b` (default: `at`), by tools/compare_stores.py in its own process (no --ignore-attr: on one machine with
    one code version nothing may differ). Returns its summary line."""
    cmd = [sys.executable, str(REPO / "tools" / "compare_stores.py"), str(a), str(b)]
    cmd += ["--at", at] if at else []
    cmd += ["--at-b", at_b] if at_b else []
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"{a} and {b} differ:\n{res.stdout[-4000:]}{res.stderr[-2000:]}"
    return res.stdout.strip().splitlines()[-1]


def set_stored_hand_model(path: Path, identity: dict) -> None:
    """Overwrite the hand-model identity of the store at `path` (a test's own copy), bypassing the store's
    refusal to change it: how a MANO dataset looks to a machine without the MANO files, or a foreign model."""
    import icechunk
    import zarr

    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(path)))
    session = repo.writable_session("main")
    zarr.open_group(session.store, mode="r+").attrs["hand_model"] = dict(identity)
    session.commit("test: replace the hand model identity")
