"""Integrity at rest: read every chunk of a version (`contactart validate --deep`), and reclaim space (`gc`).

Every array this release writes carries a CRC32C of each compressed chunk (zarr v3's `crc32c` codec,
`store.dataset.compressors`), so flipped bytes in a chunk file fail the read ("checksum mismatch") instead of
decoding to other values. Arrays written before checksums (before 2026-12-15) can only be decoded: a chunk that
still decodes after damage is not detected there, and the deep check counts such arrays.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import icechunk
import zarr

from contactart_data.store.dataset import _DECODE_ERRORS, Dataset, bad_chunks, writers_lock
from contactart_data.store.location import S3Location


@dataclass(frozen=True)
class BadChunk:
    """One chunk that fails to read: where it is, how it fails, and the snapshot that last wrote it."""

    episode: str  # episode id, or "assets/<id>" for an asset bundle
    array: str  # path inside the episode (views/0/rgb) or "bundle"
    chunk: tuple[int, ...]
    failure: str  # "checksum mismatch" or "does not decode (...)"
    written_in: str | None  # snapshot id, None when no ancestor's diff names it

    def __str__(self) -> str:
        where = f" (last written in snapshot {self.written_in})" if self.written_in else ""
        return f"{self.episode} / {self.array} / chunk {self.chunk}: {self.failure}{where}"


@dataclass
class DeepReport:
    """What `deep_check` read and found."""

    arrays: int = 0
    chunks: int = 0
    bytes_decoded: int = 0
    without_checksum: int = 0  # arrays written before checksums: decoded, not verified
    bad: list[BadChunk] = field(default_factory=list)


def _is_checksummed(arr: zarr.Array) -> bool:
    codecs = arr.metadata.codecs
    inner = getattr(codecs[0], "codecs", None) if len(codecs) == 1 else None
    names = [type(c).__name__ for c in (inner if inner is not None else codecs)]
    return "Crc32cCodec" in names


def _arrays(ds: Dataset) -> list[tuple[str, str, zarr.Array]]:
    """(episode or 'assets/<id>', path inside it, array) of every array at the version, in a stable order."""
    out = []
    for name, node in sorted(ds.root.members(max_depth=None), key=lambda m: m[0]):
        if not isinstance(node, zarr.Array):
            continue
        parts = name.split("/")
        if parts[0] == "episodes" and len(parts) > 2:
            out.append((parts[1], "/".join(parts[2:]), node))
        elif parts[0] == "assets" and len(parts) > 2:
            out.append((f"assets/{parts[1]}", "/".join(parts[2:]), node))
        else:
            out.append(("/", name, node))
    return out


def _written_in(repo: icechunk.Repository, snapshot: str, array_path: str, key: tuple[int, ...]) -> str | None:
    """The newest snapshot at or before `snapshot` whose diff against its parent updated chunk `key` (a stored
    chunk's grid index: the shard's, for sharded arrays) of `array_path`."""
    want = list(key)
    for snap in repo.ancestry(snapshot_id=snapshot):
        if snap.parent_id is None:
            return None
        diff = repo.diff(from_snapshot_id=snap.parent_id, to_snapshot_id=snap.id)
        chunks = diff.updated_chunks.get(array_path)
        if chunks is not None and want in [list(c) for c in chunks]:
            return snap.id
    return None


def deep_check(
    path: str | os.PathLike, at: str | None = None, *, progress: Callable[[int, int], None] | None = None
) -> DeepReport:
    """Read and verify every chunk of every array of the dataset at `at`. Arrays are read in slabs of whole
    stored chunks along their first axis (a shard at a time for images); a slab that fails is read chunk by
    chunk to name each bad one. `progress(done, total)` is called after each array."""
    ds = Dataset.open(path, at=at)
    report = DeepReport()
    items = _arrays(ds)
    repo = ds._repo
    for n, (episode, name, arr) in enumerate(items, 1):
        report.arrays += 1
        if not _is_checksummed(arr):
            report.without_checksum += 1
        shard0 = arr.shards[0] if arr.shards is not None else arr.chunks[0]
        step = max(1, shard0) if arr.ndim else 1
        length = arr.shape[0] if arr.ndim else 1
        report.chunks += int(arr.nchunks)
        for start in range(0, max(length, 1), step):
            sel = slice(start, min(start + step, length)) if arr.ndim else Ellipsis
            try:
                values = arr[sel]
                report.bytes_decoded += int(values.nbytes)
            except _DECODE_ERRORS:
                for idx, failure in bad_chunks(arr, sel):
                    per_shard = arr.shards if arr.shards is not None else arr.chunks
                    key = tuple(i * c // s for i, c, s in zip(idx, arr.chunks, per_shard, strict=True))
                    written = _written_in(repo, ds.snapshot_id, "/" + arr.path, key)
                    report.bad.append(BadChunk(episode, name, idx, failure, written))
        if progress:
            progress(n, len(items))
    return report


@dataclass
class GCReport:
    """What `collect_garbage` removed (or would remove, with dry_run)."""

    chunks_deleted: int
    manifests_deleted: int
    snapshots_deleted: int
    bytes_deleted: int
    snapshots_expired: int = 0
    dry_run: bool = False


# On S3 no lock tells gc that a batch is open (store/dataset.py writers_lock): objects younger than this are
# kept, so a worker's uncommitted fork (a view renders in minutes) is never collected under it.
S3_GC_GRACE = timedelta(hours=24)


def collect_garbage(
    path: str | os.PathLike, *, dry_run: bool = False, expire_older_than_days: float | None = None
) -> GCReport:
    """Remove the chunks, manifests and snapshots no branch, tag or snapshot reaches (icechunk's garbage
    collection): what a writer killed before its commit, a failed commit or a full disk left behind.

    `expire_older_than_days` first expires snapshots older than that many days (icechunk's expire_snapshots:
    their history goes; the data a branch or tag points at stays); tagged versions are never expired, and
    expired tags or branches are never deleted. Without it, no snapshot is expired, so every version stays.
    On S3, objects younger than S3_GC_GRACE stay (no lock there says whether a writer is mid-batch)."""
    ds = Dataset.open(path)
    repo = ds._repo
    expired = 0
    # Everything unreachable now is garbage, whatever its age: every open write batch holds the writers' lock
    # shared (Dataset.write), so with it held exclusively no process has uncommitted chunks in flight here.
    with writers_lock(ds.path, exclusive=True):
        if expire_older_than_days is not None and not dry_run:
            cutoff = datetime.now(UTC) - timedelta(days=float(expire_older_than_days))
            expired = len(repo.expire_snapshots(cutoff, delete_expired_branches=False, delete_expired_tags=False))
        if isinstance(ds.path, S3Location):
            older_than = datetime.now(UTC) - S3_GC_GRACE
        else:
            older_than = datetime.now(UTC) + timedelta(seconds=1)
        summary = repo.garbage_collect(older_than, dry_run=dry_run)
    return GCReport(
        chunks_deleted=int(summary.chunks_deleted),
        manifests_deleted=int(summary.manifests_deleted),
        snapshots_deleted=int(summary.snapshots_deleted),
        bytes_deleted=int(summary.bytes_deleted),
        snapshots_expired=expired,
        dry_run=dry_run,
    )
