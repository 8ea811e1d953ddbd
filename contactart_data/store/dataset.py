"""A contactart dataset: a zarr v3 hierarchy in an icechunk repository, with immutable versions."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import fnmatch
import hashlib
import io
import itertools
import json
import os
import re
import shutil
import tarfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import google_crc32c
import icechunk
import numcodecs.blosc
import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from contactart_data._version import __version__
from contactart_data.conventions.categories import CATEGORIES, check_category
from contactart_data.conventions.splits import (
    FRACTIONS,
    HASH_FRACTIONS,
    assign_by_category,
    hash_split,
    read_splits_attr,
    split_counts,
    splits_attr,
)
from contactart_data.errors import ContactArtError, MissingArrayError, SchemaError, StoreError
from contactart_data.store import shards
from contactart_data.store.location import Location, S3Location, parse_location
from contactart_data.store.schema import (
    SCHEMA_VERSION,
    ArraySpec,
    GroupSpec,
    check_attrs,
    group_specs,
    prepare_array,
)

BRANCH = "main"
LOCK_NAME = ".contactart-commit.lock"
TAG_NOTES = ".contactart-tag-messages.json"
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
# Image-like arrays are chunked one frame per chunk, with frames grouped into shards to keep file counts
# down (6.5x fewer files at ~0.9x read speed, benchmarks/store_bench.py); the rest is one chunk per episode.
_IMAGE_NDIM = 3
FRAMES_PER_SHARD = 32



_CONFIGURED = False


def _configure_engines() -> None:
    """Process-wide settings of the engines under the store, made when a dataset is first opened or created
    (not at import, so that importing contactart_data changes nothing for a program that never opens one)."""
    global _CONFIGURED
    if not _CONFIGURED:
        # icechunk logs recoverable conflicts and retries at warn level; the store reports its own errors.
        icechunk.set_logs_filter("error")
        # One Blosc thread: two were slower than one on ~1 MB image chunks, and DataLoader workers parallelise.
        numcodecs.blosc.set_nthreads(1)
        _CONFIGURED = True


def _software() -> dict[str, str]:
    import sapien

    return {
        "contactart_data": __version__,
        "zarr": zarr.__version__,
        "icechunk": icechunk.__version__,
        "numpy": np.__version__,
        "sapien": sapien.__version__,
    }


def default_root_attrs(categories: list[str], split_seed: int, description: str) -> dict[str, Any]:
    """Root attributes of a new dataset."""
    return {
        "format": "contactart-data",
        "schema_version": SCHEMA_VERSION,
        "units": {"length": "m", "angle": "rad", "time": "s"},
        "conventions": {
            "world": "z up; object canonical frame: see docs/conventions.md",
            "pose": "[x, y, z, qw, qx, qy, qz], child-to-parent (SAPIEN Pose)",
            "camera": "OpenCV: x right, y down, z forward; extrinsics map world to camera",
            "nocs": "part-level, per-part tight box at rest, scaled by its diagonal",
        },
        "categories": list(categories),
        "created_with": {"contactart_data": __version__},
        "split_seed": int(split_seed),
        "hand_model": None,
        "description": description,
    }


BLOSC_LEVEL = 1


def blosc_shuffle(dtype: Any) -> str:
    """The Blosc shuffle of a stored dtype: byte shuffle for multi-byte types, bit shuffle for bool, none for bytes."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return "bitshuffle"
    return "shuffle" if dtype.itemsize > 1 else "noshuffle"


def compressor(dtype: Any) -> BloscCodec:
    """The codec of every stored array: Blosc zstd at BLOSC_LEVEL with the dtype's shuffle."""
    # zstd 1 without shuffle for uint8 colour compresses rendered views 2.7x faster than zstd 3 with zarr's
    # default bit shuffle, for 6% more bytes over all view arrays (docs/format.md).
    return BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle=blosc_shuffle(dtype))  # typesize: from the array


def compressors(dtype: Any) -> list:
    """The bytes-to-bytes codecs of every stored array: Blosc (`compressor`), then a CRC32C checksum of the
    compressed chunk (zarr v3's `crc32c` codec), so flipped bytes at rest fail a read instead of decoding to other
    values. In a sharded array they apply per inner chunk (one frame); the shard index has its own CRC32C."""
    return [compressor(dtype), Crc32cCodec()]


def _is_image(shape: tuple[int, ...]) -> bool:
    return len(shape) >= _IMAGE_NDIM and shape[0] > 0 and int(np.prod(shape[1:])) >= 4096


# Point-cloud label sets are decoded whole by the loaders: one chunk per array per set, up to this many values
# (16 MiB of float32) per chunk along T; a set then reads in one chunk per array, not one per array and frame
# (docs/format.md, "Chunking and compression").
SET_CHUNK_VALUES = 1 << 22


def chunk_layout(
    shape: tuple[int, ...], per_frame: bool = False, per_set: bool = False
) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """(chunks, shards) used to store an array of this shape; `per_frame` chunks any [T, ...] array by frame;
    `per_set` stores the whole array in one chunk (images included), split along T only beyond SET_CHUNK_VALUES."""
    if per_set and shape:
        frames = min(shape[0], max(1, SET_CHUNK_VALUES // max(1, int(np.prod(shape[1:])))))
        return tuple(max(1, s) for s in (frames, *shape[1:])), None
    if _is_image(shape) or (per_frame and len(shape) >= 2 and shape[0] > 0):
        return (1, *shape[1:]), (min(shape[0], FRAMES_PER_SHARD), *shape[1:])
    return tuple(max(1, s) for s in shape), None


def _check_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise StoreError(f"bad {kind} name {name!r}: use letters, digits, '_', '-' and '.' only")
    return name


@dataclass(frozen=True)
class Version:
    """One snapshot in a dataset's history."""

    snapshot_id: str
    message: str
    written_at: datetime
    tags: tuple[str, ...]


WRITERS_LOCK = ".contactart-writers.lock"
# Free space a write needs at least (check_free_space): a rendered view of 24 frames at 320x240 stores ~2 MB,
# one at 640x480 with 143 frames and stereo ~50 MB; commits add manifests and a snapshot.
MIN_FREE_BYTES = 16 * 2**20
_STORAGE_ERRNOS = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "read-only file system",
}


def storage_failure(exc: BaseException) -> str | None:
    """What went wrong, when `exc` is the file system refusing a write (full, quota, permissions, read-only):
    an OSError with that errno, or an IcechunkError whose message carries it ('... (os error 28)')."""
    if isinstance(exc, OSError) and exc.errno in _STORAGE_ERRNOS:
        where = f" ({exc.filename})" if exc.filename else ""
        return _STORAGE_ERRNOS[exc.errno] + where
    if isinstance(exc, icechunk.IcechunkError):
        match = re.search(r"os error (\d+)", str(exc))
        if match and int(match.group(1)) in _STORAGE_ERRNOS:
            return _STORAGE_ERRNOS[int(match.group(1))]
    return None


def _disk_used(path: Location) -> int:
    """Bytes used on the file system holding `path` (one statvfs call: walking a large store per write would
    cost ~1 s at 50k files). The delta over a write also counts other processes' writes to that file system
    meanwhile, which only makes the free-space estimate more cautious. 0 for S3."""
    return 0 if isinstance(path, S3Location) else shutil.disk_usage(path).used


@contextlib.contextmanager
def writers_lock(path: Location, exclusive: bool) -> Iterator[None]:
    """Shared by every open write batch; exclusive for garbage collection, which then refuses at once (StoreError)
    rather than wait while a batch is open. On S3 there is no lock to take: `collect_garbage` keeps every object
    younger than S3_GC_GRACE there instead."""
    if isinstance(path, S3Location):
        yield
        return
    with open(Path(path) / WRITERS_LOCK, "a+") as fh:
        try:
            fcntl.flock(fh, (fcntl.LOCK_EX | fcntl.LOCK_NB) if exclusive else fcntl.LOCK_SH)
        except BlockingIOError:
            raise StoreError(f"{path}: a writer has a batch open; run gc when it has finished") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class _CommitLock:
    """Serialises commits: icechunk's local file system storage is not safe for concurrent commits. Its S3
    storage is (branch refs are written with conditional puts), so on S3 this is no lock."""

    def __init__(self, path: Location):
        self.path = None if isinstance(path, S3Location) else path / LOCK_NAME

    def __enter__(self):
        if self.path is not None:
            self._fh = open(self.path, "a+")
            fcntl.flock(self._fh, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        if self.path is not None:
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()


def s3_failure(location: Location, exc: BaseException) -> StoreError | None:
    """The one-line StoreError for an icechunk error about S3 access (credentials, bucket, endpoint), or None."""
    why = location.failure(exc) if isinstance(location, S3Location) else None
    return StoreError(why) if why else None


def _open_repo(path: Location) -> icechunk.Repository:
    _configure_engines()
    if isinstance(path, S3Location):
        path.check_reachable()
        try:
            storage = path.storage()
            if not icechunk.Repository.exists(storage):
                raise StoreError(f"no dataset at {path}: create one with `contactart init {path}`")
            return icechunk.Repository.open(storage)
        except icechunk.IcechunkError as exc:
            raise (s3_failure(path, exc) or StoreError(f"corrupt dataset at {path}: {_first_line(exc)}")) from None
    if not path.exists():
        raise StoreError(f"no dataset at {path}: create one with `contactart init {path}`")
    if not (path / "config.yaml").is_file() and not (path / "refs").is_dir():
        raise StoreError(f"{path} is not a contactart dataset (no icechunk repository found)")
    try:
        return icechunk.Repository.open(icechunk.local_filesystem_storage(str(path)))
    except icechunk.IcechunkError as exc:
        raise StoreError(f"corrupt dataset at {path}: {_first_line(exc)}") from exc


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# What zarr and icechunk raise on bytes that fail: zarr's crc32c codec a ValueError ("Stored and computed checksum
# do not match"), Blosc a RuntimeError ("error during blosc decompression"), icechunk an IcechunkError (a missing
# or unreadable chunk file).
_DECODE_ERRORS = (ValueError, RuntimeError, TypeError, OSError, icechunk.IcechunkError)


def chunk_failure(exc: BaseException) -> str:
    """'checksum mismatch' or 'does not decode (...)' for an exception of a chunk read."""
    text = _first_line(exc)
    return "checksum mismatch" if "checksum" in text.lower() else f"does not decode ({text})"


def bad_chunks(arr: zarr.Array, selection: Any = Ellipsis) -> list[tuple[tuple[int, ...], str]]:
    """(chunk index, failure) of every chunk of `arr` under `selection` (a basic selection: ints, slices,
    Ellipsis) that fails to read, found by reading them one at a time."""
    grid = [range(-(-s // c)) for s, c in zip(arr.shape, arr.chunks, strict=True)]
    if selection is not Ellipsis:
        sel = selection if isinstance(selection, tuple) else (selection,)
        for axis, item in enumerate(sel[: len(grid)]):
            c, n = arr.chunks[axis], arr.shape[axis]
            if isinstance(item, int | np.integer):
                i = int(item) % n if n else 0
                grid[axis] = range(i // c, i // c + 1)
            elif isinstance(item, slice):
                lo, hi, _ = item.indices(n)
                grid[axis] = range(lo // c, -(-hi // c)) if hi > lo else range(0)
    found = []
    for idx in itertools.product(*grid):
        region = tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(idx, arr.chunks, arr.shape, strict=True))
        try:
            arr[region]  # zarr's block selection works in shards; a region of one chunk reads that chunk alone
        except _DECODE_ERRORS as exc:
            found.append((tuple(int(i) for i in idx), chunk_failure(exc)))
    return found


def _bad_chunk_message(arr: zarr.Array, selection: Any, exc: BaseException, where: str) -> str:
    try:
        bad = bad_chunks(arr, selection)
    except Exception:  # locating is best effort: the first error still names the array
        bad = []
    if not bad:
        return f"{where}: {chunk_failure(exc)}"
    (idx, failure), more = bad[0], f" (and {len(bad) - 1} more chunks)" if len(bad) > 1 else ""
    return f"{where}: chunk {idx}: {failure}{more}"


class LazyArray:
    """An episode's array that reads on indexing (`EpisodeReader.lazy`): `a[t]` is `reader.read(name, t)`."""

    def __init__(self, reader: EpisodeReader, name: str):
        self._reader, self.name = reader, name
        arr = reader.array(name)
        self.shape, self.dtype = arr.shape, arr.dtype

    def __getitem__(self, selection: Any) -> np.ndarray:
        return self._reader.read(self.name, selection)

    def __len__(self) -> int:
        return self.shape[0]


@dataclass
class _FramePlan:
    """One `read_frames` call on its way through the steps of `read_frames_batch`."""

    reader: EpisodeReader
    names: tuple[str, ...]
    ts: list[int]
    single: bool
    out: dict[str, np.ndarray]
    fast: list[tuple[str, shards.FrameLayout]] = field(default_factory=list)
    frames: dict[str, list[int]] = field(default_factory=dict)
    need: list[tuple[str, int]] = field(default_factory=list)
    targets: list[tuple[str, shards.FrameLayout, list]] = field(default_factory=list)
    result: dict[str, np.ndarray] = field(default_factory=dict)
    slow: set[str] = field(default_factory=set)


def read_frames_batch(reads: Sequence[tuple[EpisodeReader, Sequence[str], int | Sequence[int]]
                                      | tuple[EpisodeReader, Sequence[str], int | Sequence[int],
                                              dict[str, np.ndarray] | None]]) -> list[dict[str, np.ndarray]]:
    """`[reader.read_frames(names, frames, out) for reader, names, frames[, out] in reads]`, with the byte-range
    requests of all of them in one call per store (two while shard indexes are still to fetch), as a
    FrameDataset batch reads. The gain is small: icechunk's fetch costs per byte more than per request (batches
    of 8 frame-views 2.81 ms a sample against 3.18 one at a time: docs/benchmarks.md, "Store"). Values and
    errors are exactly read_frames's; readers may be of different episodes of one dataset (one store) or of
    several."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    plans = [r[0]._plan_frames(r[1], r[2], r[3] if len(r) > 3 else None) for r in reads]
    by_store: dict[int, list[_FramePlan]] = {}
    for plan in plans:
        if plan.fast:
            by_store.setdefault(id(plan.reader._group.store_path.store), []).append(plan)
    proto = default_buffer_prototype()

    def fetch(group: list[_FramePlan], step) -> list[list]:
        asked = [step(plan) for plan in group]
        store = group[0].reader._group.store_path.store
        flat = [req for reqs in asked for req in reqs]
        try:
            blobs = sync(store.get_partial_values(proto, flat)) if flat else []
        except _DECODE_ERRORS:  # e.g. an absent shard: zarr reads each and says what is wrong
            blobs = [None] * len(flat)
        split, at = [], 0
        for reqs in asked:
            split.append(list(blobs[at:at + len(reqs)]))
            at += len(reqs)
        return split

    for group in by_store.values():
        for plan, blobs in zip(group, fetch(group, lambda p: p.reader._index_requests(p)), strict=True):
            plan.reader._take_indexes(plan, blobs)
        for plan, blobs in zip(group, fetch(group, lambda p: p.reader._chunk_requests(p)), strict=True):
            plan.reader._finish_frames(plan, blobs)
    return [{n: plan.result[n] for n in plan.names} for plan in plans]


class EpisodeReader:
    """Read access to one stored episode: attributes, arrays (cached handles), views and label sets.

    Array names are paths inside the episode: 'sim/qpos', 'views/0/rgb', 'labels/<set>/contact'."""

    def __init__(self, group: zarr.Group, episode_id: str, dataset: str = ""):
        self._group = group
        self.episode_id = episode_id
        self.dataset = dataset  # the dataset's path, for messages
        self.attrs = dict(group.attrs)
        self._arrays: dict[str, zarr.Array] = {}
        self._layouts: dict[str, shards.FrameLayout | None] = {}
        self._shard_index: dict[tuple[str, int], np.ndarray] = {}  # read_frames: kept for read-only snapshots

    def array(self, name: str) -> zarr.Array:
        """The zarr array at `name`; handles are cached. MissingArrayError when there is none."""
        if name not in self._arrays:
            try:
                node = self._group[name]
            except KeyError:
                raise MissingArrayError(f"episode {self.episode_id} has no array {name}") from None
            if not isinstance(node, zarr.Array):
                raise StoreError(f"episode {self.episode_id}: {name} is a group, not an array")
            self._arrays[name] = node
        return self._arrays[name]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.read(name)

    def lazy(self, name: str) -> LazyArray:
        """The array at `name`, read on indexing through `read` (decode and checksum failures are one line)."""
        return LazyArray(self, name)

    def read(self, name: str, selection: Any = Ellipsis) -> np.ndarray:
        """`array(name)[selection]`, with a chunk that fails its checksum or does not decode turned into a
        one-line StoreError naming the dataset, episode, array and chunk (every stage reads arrays this way)."""
        arr = self.array(name)
        try:
            return arr[selection]
        except _DECODE_ERRORS as exc:
            raise StoreError(_bad_chunk_message(arr, selection, exc, f"{self.dataset + ': ' if self.dataset else ''}"
                                                f"episode {self.episode_id}: array {name}")) from None

    def read_arrays(self, names: list[str] | tuple[str, ...]) -> dict[str, np.ndarray]:
        """Several whole arrays at once: {name: values}, equal to `self[name]` for each.

        Arrays stored as one Blosc chunk (every point-cloud label set, docs/format.md) are read in two requests
        for all of them (metadata documents, then chunks) and decoded with numcodecs; any other layout goes
        through zarr. A label set of 17 arrays reads in ~5 ms instead of ~50 ms one array at a time
        (benchmarks/loader_bench.py)."""
        return _read_whole(self._group, self.episode_id, tuple(names), self.dataset)

    def read_frames(self, names: Sequence[str], frames: int | Sequence[int],
                    out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Frames of several [T, ...] arrays: {name: values}, equal to `self.read(name, t)` for an int t, and to
        those stacked [len(frames), ...] for a sequence of frames. `out` may give arrays to decode into.

        A rendered view's arrays (sharded, one frame a chunk: docs/format.md) are read with one byte-range
        request per frame and array, all in one call to the store, CRC-checked and Blosc-decoded here
        (store/shards.py); a shard's index is fetched once per reader. A full 640 x 480 frame-view (rgb, depth,
        segmentation) reads several times faster than through zarr (docs/benchmarks.md, "Store"). Any other
        layout, a chunk never written, and a chunk that fails its checksum or decode go through `read`, so
        values and one-line errors are exactly its own. `read_frames_batch` reads for several readers (a
        batch of samples) in one call."""
        return read_frames_batch([(self, names, frames, out)])[0]

    def _plan_frames(self, names: Sequence[str], frames: int | Sequence[int],
                     out: dict[str, np.ndarray] | None) -> _FramePlan:
        """Step 1 of a read_frames: which arrays take the fast path; the others are read (zarr) now."""
        single = isinstance(frames, int | np.integer)
        ts = [int(frames)] if single else [int(t) for t in frames]
        plan = _FramePlan(self, tuple(names), ts, single, out or {})
        for name in names:
            arr = self.array(name)
            if name not in self._layouts:
                self._layouts[name] = shards.layout_of(arr)
            layout = self._layouts[name]
            n = arr.shape[0] if arr.shape else 0
            if layout is None or not all(-n <= t < n for t in ts):
                plan.result[name] = self._read_slow(name, ts, single)
            else:
                plan.fast.append((name, layout))
                plan.frames[name] = [t % layout.shape[0] for t in ts]  # negative frames count from the end
        return plan

    def _index_requests(self, plan: _FramePlan) -> list[tuple[str, Any]]:
        """Step 2: the shard indexes this read needs that the reader does not hold: (key, byte request)."""
        from zarr.abc.store import RangeByteRequest, SuffixByteRequest

        base = self._group.store_path.path
        layouts = dict(plan.fast)
        plan.need = sorted({key for name, lay in plan.fast for t in plan.frames[name]
                            if (key := (name, t // lay.frames_per_shard)) not in self._shard_index})
        requests = []
        for name, shard in plan.need:
            lay = layouts[name]
            where = SuffixByteRequest(lay.index_bytes) if lay.index_at_end else RangeByteRequest(0, lay.index_bytes)
            requests.append((f"{base}/{name}/{lay.shard_key(shard)}", where))
        return requests

    def _take_indexes(self, plan: _FramePlan, blobs: list) -> None:
        layouts = dict(plan.fast)
        for key, blob in zip(plan.need, blobs, strict=True):
            index = None if blob is None else shards.parse_index(layouts[key[0]], blob.as_numpy_array())
            if index is not None:
                self._shard_index[key] = index

    def _chunk_requests(self, plan: _FramePlan) -> list[tuple[str, Any]]:
        """Step 3: the byte ranges of the frames' chunks (a close run of one shard's frames as one range), with
        the output arrays they decode into (plan.targets)."""
        from zarr.abc.store import RangeByteRequest

        base, ts, out = self._group.store_path.path, plan.ts, plan.out
        requests = []
        for name, lay in plan.fast:
            frame_shape = (len(ts), *lay.shape[1:])
            dest = out.get(name)
            if dest is None:
                dest = np.empty(frame_shape, lay.dtype)
            elif (dest.dtype != lay.dtype or dest.size != int(np.prod(frame_shape))
                  or not dest.flags.c_contiguous or not dest.flags.writeable):
                raise ValueError(f"read_frames: out[{name!r}] must be a writeable C-contiguous {lay.dtype} array of "
                                 f"shape {frame_shape[1:] if plan.single else frame_shape}")
            ranges = []
            for t in plan.frames[name]:
                index = self._shard_index.get((name, t // lay.frames_per_shard))
                ranges.append(None if index is None else shards.chunk_range(index, t % lay.frames_per_shard))
            if any(r is None for r in ranges):  # a shard or chunk never written (fill values), or a bad index
                plan.slow.add(name)
                continue
            view = dest.reshape(frame_shape)  # a view: dest is C-contiguous
            groups: dict[int, list[tuple[np.ndarray, int, int]]] = {}
            for i, (t, (start, stop)) in enumerate(zip(plan.frames[name], ranges, strict=True)):
                groups.setdefault(t // lay.frames_per_shard, []).append((view[i], start, stop))
            for shard, parts in groups.items():
                key = f"{base}/{name}/{lay.shard_key(shard)}"
                lo, hi = min(p[1] for p in parts), max(p[2] for p in parts)
                if len(parts) > 1 and hi - lo <= 2 * sum(p[2] - p[1] for p in parts):
                    # Several frames of one shard that lie close together (a block of frames, as the label stage
                    # reads): one request for their span; icechunk costs ~0.2-0.4 ms a request here.
                    requests.append((key, RangeByteRequest(lo, hi)))
                    plan.targets.append((name, lay, [(d, a - lo, b - lo) for d, a, b in parts]))
                else:
                    for d, a, b in parts:
                        requests.append((key, RangeByteRequest(a, b)))
                        plan.targets.append((name, lay, [(d, 0, b - a)]))
            plan.result[name] = dest if not plan.single or out.get(name) is not None else dest[0]
        return requests

    def _finish_frames(self, plan: _FramePlan, blobs: list) -> dict[str, np.ndarray]:
        """Step 4: decode the fetched chunks; what did not check or decode is read through zarr."""
        for (name, lay, parts), blob in zip(plan.targets, blobs, strict=True):
            if name in plan.slow:
                continue
            data = None if blob is None else blob.as_numpy_array()
            if data is None or not all(shards.decode_frame(lay, data[a:b], d) for d, a, b in parts):
                plan.slow.add(name)
        for name in plan.slow:
            values = self._read_slow(name, plan.ts, plan.single)  # zarr reads it: its values (fill) or its error
            if plan.out.get(name) is not None:
                plan.out[name].reshape(values.shape)[...] = values
                values = plan.out[name]
            plan.result[name] = values
        store = self._group.store_path.store
        if not getattr(getattr(store, "session", None), "read_only", False):
            self._shard_index.clear()  # a writable session's shards may change: fetch the index again next time
        return {n: plan.result[n] for n in plan.names}

    def _read_slow(self, name: str, ts: list[int], single: bool) -> np.ndarray:
        if single:
            return self.read(name, ts[0])
        return np.stack([self.read(name, t) for t in ts]) if ts else self.read(name, slice(0, 0))

    def has_array(self, name: str) -> bool:
        """Whether the episode has an array at `name`."""
        try:
            self.array(name)
        except StoreError:
            return False
        return True

    def _subgroup(self, kind: str, name: str) -> zarr.Group:
        try:
            node = self._group[f"{kind}/{name}"]
        except KeyError:
            what = {"views": "view", "labels": "label set"}[kind]
            raise StoreError(f"episode {self.episode_id} has no {what} {name!r}") from None
        if not isinstance(node, zarr.Group):
            raise StoreError(f"episode {self.episode_id}: {kind}/{name} is an array, not a group")
        return node

    def view_ids(self) -> list[str]:
        """Names of the rendered views, in numeric order."""
        if "views" not in self._group:
            return []
        return sorted(self._group["views"].group_keys(), key=lambda v: (len(v), v))

    def view_attrs(self, view: str) -> dict[str, Any]:
        """The camera attributes of one view."""
        return dict(self._subgroup("views", view).attrs)

    def view_arrays(self, view: str) -> list[str]:
        """Names of the arrays of one view (rgb, depth, segmentation, stereo_depth, ...), sorted."""
        return sorted(self._subgroup("views", view).array_keys())

    def label_sets(self) -> list[str]:
        """Names of the episode's label sets."""
        return sorted(self._group["labels"].group_keys()) if "labels" in self._group else []

    def label_attrs(self, labelset: str) -> dict[str, Any]:
        """The attributes of one label set (its parameters, seed, hand model)."""
        return dict(self._subgroup("labels", labelset).attrs)

    def label_arrays(self, labelset: str) -> list[str]:
        """Names of the arrays of one label set, sorted."""
        return sorted(self._subgroup("labels", labelset).array_keys())


def _single_chunk(meta: dict[str, Any]) -> tuple[np.dtype, tuple[int, ...], tuple[int, ...], str, bool] | None:
    """(dtype, shape, chunk shape, chunk key, has CRC32C) of an array stored as one little-endian Blosc chunk
    (optionally followed by the crc32c codec) with the default chunk-key encoding, else None (read through zarr)."""
    try:
        shape = tuple(int(x) for x in meta["shape"])
        grid = meta["chunk_grid"]
        chunks = tuple(int(x) for x in grid["configuration"]["chunk_shape"])
        codecs = meta["codecs"]
        keys = meta.get("chunk_key_encoding", {"name": "default"})
        dtype = np.dtype(meta["data_type"])
    except (KeyError, TypeError, ValueError):
        return None
    if (meta.get("zarr_format") != 3 or meta.get("node_type") != "array" or grid.get("name") != "regular"
            or not shape or len(chunks) != len(shape) or any(s == 0 or s > c for s, c in zip(shape, chunks, strict=True))
            or len(codecs) not in (2, 3) or codecs[0].get("name") != "bytes"
            or (len(codecs) == 3 and codecs[2].get("name") != "crc32c")
            or codecs[0].get("configuration", {}).get("endian", "little") != "little"
            or codecs[1].get("name") != "blosc" or keys.get("name") != "default"
            or keys.get("configuration", {}).get("separator", "/") != "/" or dtype.kind not in "biuf"
            or meta.get("storage_transformers")):
        return None
    return dtype, shape, chunks, "c/" + "/".join("0" * len(shape)), len(codecs) == 3


def _read_whole(group: zarr.Group, episode_id: str, names: tuple[str, ...], dataset: str = "") -> dict[str, np.ndarray]:
    """EpisodeReader.read_arrays: metadata of all arrays in one request, single-chunk arrays' chunks in a
    second, Blosc-decoded here; the rest (and missing chunks: fill values) through zarr."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    store, base = group.store_path.store, group.store_path.path
    proto = default_buffer_prototype()
    paths = [f"{base}/{n}" for n in names]
    try:
        docs = sync(store.get_partial_values(proto, [(f"{p}/zarr.json", None) for p in paths]))
    except TypeError:  # icechunk fails on an absent key instead of returning None: find which, one by one
        reader = EpisodeReader(group, episode_id, dataset)
        return {n: reader[n] for n in names}
    out: dict[str, np.ndarray] = {}
    fast: list[tuple[str, str, tuple]] = []
    for name, path, doc in zip(names, paths, docs, strict=True):
        if doc is None:
            raise MissingArrayError(f"episode {episode_id} has no array {name}")
        layout = _single_chunk(json.loads(doc.to_bytes()))
        if layout is None:
            out[name] = EpisodeReader(group, episode_id, dataset)[name]
        else:
            fast.append((name, f"{path}/{layout[3]}", layout))
    blobs = sync(store.get_partial_values(proto, [(key, None) for _, key, _ in fast])) if fast else []
    for (name, _, (dtype, shape, chunks, _, crc)), blob in zip(fast, blobs, strict=True):
        if blob is None:  # never written: zarr knows the fill value
            out[name] = EpisodeReader(group, episode_id, dataset)[name]
            continue
        where = f"{dataset + ': ' if dataset else ''}episode {episode_id}: array {name}: chunk {(0,) * len(shape)}"
        raw = blob.to_bytes()
        if crc:
            raw, stored = raw[:-4], raw[-4:]
            if google_crc32c.value(raw).to_bytes(4, "little") != stored:
                raise StoreError(f"{where}: checksum mismatch")
        try:
            values = np.empty(chunks, dtype)
            numcodecs.blosc.decompress(raw, values)  # a size mismatch raises: corrupt bytes
        except (RuntimeError, ValueError, TypeError) as exc:
            raise StoreError(f"{where}: does not decode ({_first_line(exc)})") from exc
        out[name] = values[tuple(slice(0, n) for n in shape)]
    return {n: out[n] for n in names}


class Dataset:
    """A contactart dataset opened at one version; `write()` appends episodes as one atomic commit."""

    def __init__(
        self, path: Location, repo: icechunk.Repository | None, session: icechunk.Session, ref: str,
        check: bool = True,
    ):
        self._largest_write = 0  # bytes, the largest write of this process (check_free_space)
        self.path = path
        self._repo = repo
        self._session = session
        self.ref = ref
        self.snapshot_id: str = session.snapshot_id
        self.root = zarr.open_group(session.store, mode="r")
        self.attrs = dict(self.root.attrs)
        if check:
            self._check_schema_version()

    # -- opening -----------------------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        categories: list[str] | tuple[str, ...] = CATEGORIES,
        split_seed: int = 0,
        description: str = "",
    ) -> Dataset:
        """Create an empty dataset at `path` (which must not exist or be an empty folder), or at an S3 URL
        (`s3://bucket/prefix`, where no dataset may exist yet)."""
        path = parse_location(path)
        for c in categories:
            check_category(c, StoreError)
        if isinstance(path, S3Location):
            return cls._create_s3(path, list(categories), split_seed, description)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise StoreError(f"{path} already exists and is not empty")
        tmp = path.with_name(f".{path.name}.creating-{os.getpid()}")
        _configure_engines()
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            repo = icechunk.Repository.create(icechunk.local_filesystem_storage(str(tmp)))
            _init_root(repo, list(categories), split_seed, description)
            if path.exists():
                path.rmdir()
            tmp.rename(path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls.open(path)

    @classmethod
    def _create_s3(cls, location: S3Location, categories: list[str], split_seed: int, description: str) -> Dataset:
        _configure_engines()
        location.check_reachable()
        try:
            storage = location.storage()
            if icechunk.Repository.exists(storage):
                raise StoreError(f"{location} already holds a dataset")
            repo = icechunk.Repository.create(storage)
            # The repository exists from here; until the root commit lands, `open` calls it a dataset without
            # a root (a re-run of init then refuses: remove the prefix and try again).
            _init_root(repo, categories, split_seed, description)
        except icechunk.IcechunkError as exc:
            raise (s3_failure(location, exc) or StoreError(f"creating {location} failed: {_first_line(exc)}")) from None
        return cls.open(location)

    @classmethod
    def open(cls, path: str | os.PathLike | S3Location, at: str | None = None, check_schema: bool = True) -> Dataset:
        """Open a dataset read-only at a tag, branch or snapshot id (default: the latest commit); `path` is a
        folder or an S3 URL (`s3://bucket/prefix`)."""
        path = parse_location(path)
        repo = _open_repo(path)
        try:
            if at is None or at == BRANCH:
                session, ref = repo.readonly_session(branch=BRANCH), BRANCH
            elif at in repo.list_tags():
                session, ref = repo.readonly_session(tag=at), at
            elif at in repo.list_branches():
                session, ref = repo.readonly_session(branch=at), at
            else:
                try:
                    session, ref = repo.readonly_session(snapshot_id=at), at
                except (icechunk.IcechunkError, ValueError):
                    raise StoreError(
                        f"unknown version {at!r} of {path}: not a tag, branch or snapshot id "
                        f"(list them with `contactart log {path}`)"
                    ) from None
        except icechunk.IcechunkError as exc:
            raise (s3_failure(path, exc) or StoreError(f"corrupt dataset at {path}: {_first_line(exc)}")) from exc
        try:
            return cls(path, repo, session, ref, check=check_schema)
        except (KeyError, FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
            raise StoreError(f"{path} holds no contactart dataset root: {_first_line(exc)}") from exc

    def _check_schema_version(self) -> None:
        version = self.attrs.get("schema_version")
        if self.attrs.get("format") != "contactart-data" or not isinstance(version, int):
            raise StoreError(f"{self.path} is not a contactart dataset (root attribute format/schema_version)")
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} has schema_version {version}, newer than this contactart_data "
                f"{__version__} reads ({SCHEMA_VERSION}); upgrade contactart_data"
            )

    @classmethod
    def on_session(cls, path: str | os.PathLike | S3Location, session: icechunk.Session) -> Dataset:
        """The dataset as a session sees it: a worker's fork (contactart_data/scale/) reads the snapshot it was
        forked from, and a `WriteBatch(ds, session)` over it writes into the fork; only the driver commits."""
        return cls(parse_location(path), None, session, session.snapshot_id)

    def writable_session(self) -> icechunk.Session:
        """A new writable session at the branch tip, to fork for workers and later pass to `write(session=)`."""
        return self._repo.writable_session(BRANCH)

    def __reduce__(self):
        # Reopen by path and snapshot in the unpickling process: no handle crosses a process boundary.
        # (an S3 location pickles with the AWS_* environment it was opened with: store/location.py)
        return (Dataset.open, (self.path, self.snapshot_id))

    def reopen(self) -> Dataset:
        """The latest version of the same dataset."""
        return Dataset.open(self.path)

    # -- reading -------------------------------------------------------------------------------------------
    @property
    def categories(self) -> list[str]:
        """The categories this dataset was created for."""
        return list(self.attrs["categories"])

    @property
    def hand_model(self) -> dict[str, Any] | None:
        """Identity of the hand model whose parameters the episodes hold, or None before the first episode."""
        return self.attrs.get("hand_model")

    def episode_ids(self) -> list[str]:
        """All episode ids at this version, sorted."""
        return sorted(self.root["episodes"].group_keys())

    def select_episodes(self, selector: str | None) -> list[str]:
        """Episode ids matching a selector: comma-separated ids or globs, or `category:NAME`; None, '' or 'all'
        selects every episode. The one selector syntax of every stage's --episodes."""
        ids = self.episode_ids()
        if selector is None or selector.strip() in ("", "all", "*"):
            return ids
        chosen: list[str] = []
        for term in (t.strip() for t in selector.split(",")):
            if not term:
                continue
            if term.startswith("category:"):
                category = term.split(":", 1)[1]
                hits = [e for e in ids if self.episode(e).attrs.get("category") == category]
            else:
                hits = [e for e in ids if fnmatch.fnmatchcase(e, term)]
            if not hits:
                raise StoreError(f"episodes= {term!r} matches no episode of {self.path}")
            chosen.extend(h for h in hits if h not in chosen)
        return sorted(chosen)

    def has_episode(self, episode_id: str) -> bool:
        """Whether the episode exists at this version (an id that is not a valid name never does)."""
        return isinstance(episode_id, str) and bool(_NAME.match(episode_id)) and episode_id in self.root["episodes"]

    def episode(self, episode_id: str) -> EpisodeReader:
        """Read access to one episode."""
        _check_name("episode", episode_id)  # zarr would raise its own ValueError on '..' or '/'
        try:
            group = self.root[f"episodes/{episode_id}"]
        except KeyError:
            raise StoreError(f"no episode {episode_id!r} in {self.path} at {self.ref}") from None
        return EpisodeReader(group, episode_id, str(self.path))

    def episodes(self) -> Iterator[EpisodeReader]:
        """Iterate over all episodes at this version."""
        for eid in self.episode_ids():
            yield self.episode(eid)

    def asset_ids(self) -> list[str]:
        """Ids of the assets stored with the dataset, sorted."""
        return sorted(self.root["assets"].group_keys()) if "assets" in self.root else []

    def asset_meta(self, asset_id: str) -> dict[str, Any]:
        """The stored metadata (meta.json contents) of one asset."""
        return dict(self._asset_group(asset_id).attrs)["meta"]

    def export_asset(self, asset_id: str, dest: str | os.PathLike) -> Path:
        """Unpack a stored asset folder (URDF, meshes, meta.json) into `dest/<asset_id>`; returns that folder."""
        group = self._asset_group(asset_id)
        out = Path(dest) / asset_id
        digest = group.attrs["sha256"]
        if (out / ".contactart-asset").is_file() and (out / ".contactart-asset").read_text() == digest:
            return out  # already unpacked from the same content
        blob = group["bundle"][...].tobytes()
        if hashlib.sha256(blob).hexdigest() != digest:
            raise StoreError(f"asset {asset_id} in {self.path} is corrupt (content hash mismatch)")
        tmp = Path(dest) / f".{asset_id}.unpacking-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tar:
            tar.extractall(tmp, filter="data")
        (tmp / ".contactart-asset").write_text(digest)
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
        return out

    def _asset_group(self, asset_id: str) -> zarr.Group:
        try:
            return self.root[f"assets/{asset_id}"]
        except KeyError:
            raise StoreError(f"no asset {asset_id!r} stored in {self.path} at {self.ref}") from None

    def tags(self) -> dict[str, str]:
        """Tag name to snapshot id."""
        return {t: self._repo.lookup_tag(t) for t in sorted(self._repo.list_tags())}

    def log(self) -> list[Version]:
        """The history that leads to this version, newest first."""
        by_snapshot: dict[str, list[str]] = {}
        for name, sid in self.tags().items():
            by_snapshot.setdefault(sid, []).append(name)
        return [
            Version(s.id, s.message, s.written_at, tuple(by_snapshot.get(s.id, ())))
            for s in self._repo.ancestry(snapshot_id=self.snapshot_id)
        ]

    def size_bytes(self) -> int:
        """Bytes on disk (or in the bucket, under the prefix) of the whole repository, all versions included."""
        if isinstance(self.path, S3Location):
            from contactart_data.store import s3objects

            return s3objects.prefix_bytes(self.path)
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())

    def version_bytes(self) -> int:
        """Bytes of what this version references: every array's stored chunks and metadata document (a chunk
        shared with other versions counts here too; icechunk's manifests and snapshots do not)."""
        return sum(int(node.nbytes_stored()) for _, node in self.root.members(max_depth=None)
                   if isinstance(node, zarr.Array))

    def info(self) -> dict[str, Any]:
        """A summary: categories, episodes, frames, views, QA, split counts, size and versions."""
        per_category: dict[str, int] = {}
        qa_reasons: dict[str, int] = {}
        frames = views = failed = 0
        for ep in self.episodes():
            per_category[ep.attrs["category"]] = per_category.get(ep.attrs["category"], 0) + 1
            frames += int(ep.attrs["n_frames"])
            views += len(ep.view_ids())
            if not ep.attrs["qa"]["passed"]:
                failed += 1
                for reason in ep.attrs["qa"]["reasons"]:
                    qa_reasons[reason] = qa_reasons.get(reason, 0) + 1
        return {
            "path": str(self.path),
            "version": self.ref,
            "snapshot_id": self.snapshot_id,
            "schema_version": self.attrs["schema_version"],
            "categories": self.categories,
            "episodes": sum(per_category.values()),
            "episodes_per_category": per_category,
            "frames": frames,
            "views": views,
            "qa_failed": failed,
            "qa_reasons": qa_reasons,
            "hand_model": self.hand_model,
            **_split_summary(self),
            "size_bytes": self.size_bytes(),
            "version_bytes": self.version_bytes(),
            "tags": self.tags(),
            "snapshots": len(self.log()),
        }

    # -- writing -------------------------------------------------------------------------------------------
    def tag(self, name: str, message: str | None = None, at: str | None = None) -> str:
        """Create an immutable tag at `at` (default: the latest commit); returns its snapshot id."""
        _check_name("tag", name)
        if name in self._repo.list_tags():
            raise StoreError(f"tag {name!r} already exists at {self._repo.lookup_tag(name)} (tags are immutable)")
        snapshot = Dataset.open(self.path, at=at).snapshot_id
        with _CommitLock(self.path):
            self._repo.create_tag(name, snapshot)
            if message:
                # icechunk 1.1 tags carry no message; keep it beside the repository, keyed by the tag.
                notes = self.tag_messages()
                notes[name] = message
                text = json.dumps(notes, indent=1, sort_keys=True)
                if isinstance(self.path, S3Location):
                    from contactart_data.store import s3objects

                    s3objects.put_text(self.path, TAG_NOTES, text)
                else:
                    tmp = self.path / f"{TAG_NOTES}.tmp"
                    tmp.write_text(text)
                    tmp.replace(self.path / TAG_NOTES)
        return snapshot

    def tag_messages(self) -> dict[str, str]:
        """Messages given with `tag --message`, by tag name."""
        if isinstance(self.path, S3Location):
            from contactart_data.store import s3objects

            text = s3objects.get_text(self.path, TAG_NOTES)
            return json.loads(text) if text is not None else {}
        path = self.path / TAG_NOTES
        return json.loads(path.read_text()) if path.is_file() else {}

    def set_hand_model(self, identity: dict[str, Any]) -> None:
        """Record the hand model that produced the dataset; refuse to mix two models in one dataset."""
        with _CommitLock(self.path):
            session = self._repo.writable_session(BRANCH)
            root = zarr.open_group(session.store, mode="r+")
            current = root.attrs.get("hand_model")
            if current is not None:
                if current.get("sha256") != identity.get("sha256"):
                    raise StoreError(
                        f"{self.path} holds episodes of hand model {current.get('name')} "
                        f"({current.get('sha256', '')[:12]}); refusing to add {identity.get('name')} "
                        f"({identity.get('sha256', '')[:12]}): vertices of two models must not mix"
                    )
                return
            attrs = dict(root.attrs)
            attrs["hand_model"] = dict(identity)
            check_attrs(attrs, "root_attrs.schema.json", "/")
            root.attrs["hand_model"] = dict(identity)
            session.commit(f"hand model {identity.get('name')}")
        self.attrs["hand_model"] = dict(identity)

    @contextlib.contextmanager
    def write(self, message: str, session: icechunk.Session | None = None) -> Iterator[WriteBatch]:
        """Open a batch; everything added in the `with` block becomes visible in one commit, or not at all.

        `session` is a writable session made earlier by `writable_session()`, into which forks written by
        workers are merged (`WriteBatch.merge`, contactart_data/scale/); default: a new one at the branch tip.

        The batch holds the writers' lock shared while it is open: `gc` takes it exclusively, so it never
        deletes the not-yet-committed chunks of a batch in progress (store/integrity.py)."""
        self.check_free_space()
        before = _disk_used(self.path)
        with writers_lock(self.path, exclusive=False):
            batch = WriteBatch(self, session if session is not None else self._repo.writable_session(BRANCH))
            try:
                yield batch
                batch.commit(message)
            except BaseException as exc:
                batch.session.discard_changes()
                failed = s3_failure(self.path, exc)
                if failed is not None:
                    raise failed from None
                why = storage_failure(exc)
                if why:
                    raise StoreError(
                        f"writing {self.path} failed: {why}; everything committed is intact (re-run to resume; "
                        f"`contactart gc {self.path}` frees what the failed write left)") from None
                raise
        # The next write is expected to be about as large as the largest so far (an episode, a view, a label
        # set), with a margin: check_free_space refuses to start one that would not fit.
        self._largest_write = max(self._largest_write, int(1.5 * max(0, _disk_used(self.path) - before)))

    def check_free_space(self, need: int | None = None) -> None:
        """StoreError when the file system of the store has less than `need` bytes free (default: the estimate
        of the next write, 1.5 x the largest write of this process so far, at least MIN_FREE_BYTES), so a stage
        stops before an episode instead of failing in the middle of writing it."""
        floor = MIN_FREE_BYTES
        if os.environ.get("CONTACTART_MIN_FREE_MB"):  # a smaller (or larger) floor, e.g. for a small disk
            floor = int(float(os.environ["CONTACTART_MIN_FREE_MB"]) * 2**20)
        if isinstance(self.path, S3Location):
            return  # object storage has no free space to run out of (a quota shows as a failed commit)
        need = max(floor, self._largest_write) if need is None else int(need)
        free = shutil.disk_usage(self.path).free
        if free < need:
            raise StoreError(
                f"not enough free space for the next write to {self.path}: {free / 2**20:.1f} MiB free, about "
                f"{need / 2**20:.1f} MiB needed; stopped before writing, everything committed is intact")


def _init_root(repo: icechunk.Repository, categories: list[str], split_seed: int, description: str) -> None:
    """The first commit of a new dataset: root attributes and the empty `episodes` and `assets` groups."""
    session = repo.writable_session(BRANCH)
    root = zarr.open_group(session.store, mode="w")
    attrs = default_root_attrs(categories, split_seed, description)
    attrs["created_with"] = _software()
    check_attrs(attrs, "root_attrs.schema.json", "/")
    root.attrs.update(attrs)
    root.create_group("episodes")
    root.create_group("assets")
    session.commit("create dataset")


def _split_summary(ds: Dataset) -> dict[str, Any]:
    """`split_rule` and `splits_per_category` ({category: {"train": n, "val": n, "test": n}}) of `ds.info()`: the
    stored assignment, or for a store without one the hash split the loaders use by default."""
    current = ds.attrs.get("splits")
    if current is not None:
        try:
            assigned, _, fractions = read_splits_attr(current)
        except ContactArtError as exc:
            raise StoreError(f"{ds.path}: {exc}") from None
        per_category = {c: split_counts(ids) for c, ids in sorted(assigned.items())}
        return {"split_rule": current["rule"], "split_fractions": list(fractions), "splits_per_category": per_category}
    by_category: dict[str, dict[str, str]] = {}
    seed = int(ds.attrs.get("split_seed", 0))
    for asset_id in ds.asset_ids():
        category = ds.asset_meta(asset_id).get("category", "?")
        by_category.setdefault(category, {})[asset_id] = hash_split(seed, asset_id)
    per_category = {c: split_counts(ids) for c, ids in sorted(by_category.items())}
    return {"split_rule": "hash", "split_fractions": list(HASH_FRACTIONS), "splits_per_category": per_category}


class WriteBatch:
    """Episodes and views added to one writable session, committed together."""

    def __init__(self, dataset: Dataset, session: icechunk.Session):
        self.dataset = dataset
        self.session = session
        self.root = zarr.open_group(session.store, mode="r+")
        self.added: list[str] = []
        self.new_assets: dict[str, str] = {}  # asset id -> category, of the assets this batch adds
        self.snapshot_id: str | None = None

    def has_episode(self, episode_id: str) -> bool:
        """Whether the episode exists at the branch tip this batch started from, or in the batch."""
        return episode_id in self.root["episodes"]

    def merge(self, *forks: icechunk.ForkSession) -> None:
        """Take in what workers wrote into forks of this batch's session (icechunk's Session.merge)."""
        if forks:
            self.session.merge(*forks)
            self.root = zarr.open_group(self.session.store, mode="r+")

    def rebase_to_tip(self, what: str = "episodes") -> None:
        """Bring the batch's changes onto the branch tip now (before adding what may have been added meanwhile,
        such as an asset another episode's commit stored); `what` names the conflict in its error."""
        if self.dataset._repo.lookup_branch(BRANCH) != self.session.snapshot_id:
            try:
                self.session.rebase(icechunk.ConflictDetector())
            except icechunk.RebaseFailedError as exc:
                raise StoreError(
                    f"another writer added the same {what} meanwhile ({_first_line(exc)}); re-run to resume"
                ) from exc
            self.root = zarr.open_group(self.session.store, mode="r+")

    def replace_root_attrs(self, attrs: dict[str, Any]) -> None:
        """Replace the root attributes as a whole (a store rebuilt from an export: interop/hdf5.py), after checking
        them against schemas/root_attrs.schema.json; committed with the batch like everything else."""
        check_attrs(attrs, "root_attrs.schema.json", "/")
        self.root.attrs.put(dict(attrs))

    def add_episode(self, episode_id: str, attrs: dict[str, Any], arrays: dict[str, Any]) -> bool:
        """Add one episode; returns False (and writes nothing) when it already exists."""
        _check_name("episode", episode_id)
        if self.has_episode(episode_id):
            return False
        attrs = {**attrs, "episode_id": episode_id}
        where = f"episodes/{episode_id}"
        spec = group_specs()["episode"]
        check_attrs(attrs, spec.attrs_schema, where)
        if attrs["category"] not in self.dataset.categories:
            raise StoreError(
                f"{where}: category {attrs['category']!r} is not one of this dataset's {self.dataset.categories}"
            )
        self._write_group(where, spec, attrs, arrays, {"T": int(attrs["n_frames"])})
        self.added.append(episode_id)
        return True

    def _episode_group(self, episode_id: str, adding: str) -> zarr.Group:
        if not self.has_episode(episode_id):
            raise StoreError(f"no episode {episode_id!r} to add {adding} to")
        return self.root[f"episodes/{episode_id}"]

    def _write_group(
        self, where: str, spec: GroupSpec, attrs: dict[str, Any], arrays: dict[str, Any], dims: dict[str, int],
        per_frame: bool = False, per_set: bool = False,
    ) -> None:
        # Every array is checked before the group is created, so a bad array leaves nothing behind.
        prepared = _prepare_group(spec.arrays, arrays, where, dims)
        group = self.root.create_group(where)
        _write_arrays(group, prepared, per_frame, per_set)
        group.attrs.update(attrs)

    def add_asset(self, asset_id: str, folder: str | os.PathLike, meta: dict[str, Any]) -> bool:
        """Store an asset folder (URDF, meshes, metadata) with the dataset; False when already stored."""
        _check_name("asset", asset_id)
        if asset_id in self.root["assets"]:
            return False
        if not isinstance(meta.get("category"), str):
            raise StoreError(f"asset {asset_id}: its metadata names no category (needed for its split)")
        blob = pack_folder(Path(folder))
        group = self.root.create_group(f"assets/{asset_id}")
        arr = np.frombuffer(blob, dtype=np.uint8)
        group.create_array("bundle", shape=arr.shape, dtype=arr.dtype, chunks=(max(1, arr.size),),
                           compressors=compressors(arr.dtype), fill_value=0)[...] = arr
        group.attrs.update({"meta": meta, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob)})
        self.new_assets[asset_id] = meta["category"]  # its split is assigned at commit (`_assign_splits`)
        return True

    def add_view(self, episode_id: str, view: str, attrs: dict[str, Any], arrays: dict[str, Any]) -> bool:
        """Add one rendered view to an episode; returns False when the view already exists."""
        _check_name("view", view)
        group = self._episode_group(episode_id, f"view {view}")
        if "views" in group and view in group["views"]:
            return False
        spec = group_specs()["view"]
        where = f"episodes/{episode_id}/views/{view}"
        check_attrs(attrs, spec.attrs_schema, where)
        dims = {"T": int(group.attrs["n_frames"]), "Hpx": int(attrs["height"]), "Wpx": int(attrs["width"])}
        self._write_group(where, spec, attrs, arrays, dims)
        return True

    def add_labels(self, episode_id: str, labelset: str, attrs: dict[str, Any], arrays: dict[str, Any]) -> bool:
        """Add one label set (group kind given by attrs['kind']) to an episode; False when it already exists."""
        _check_name("label set", labelset)
        group = self._episode_group(episode_id, f"labels {labelset}")
        if "labels" in group and labelset in group["labels"]:
            return False
        specs = group_specs()
        kind = attrs.get("kind")
        where = f"episodes/{episode_id}/labels/{labelset}"
        if kind not in specs or not specs[kind].path.endswith("/labels/{labelset}"):
            raise SchemaError(f"{where}: unknown label kind {kind!r}")
        check_attrs(attrs, specs[kind].attrs_schema, where)
        # Point clouds are written once, whole, and the loaders decode a whole set on its first sample: one chunk
        # per array per set (stores written per frame by earlier versions read the same; docs/format.md).
        self._write_group(where, specs[kind], attrs, arrays, {"T": int(group.attrs["n_frames"])},
                          per_set=kind == "pointcloud")
        return True

    def commit(self, message: str) -> str | None:
        """Commit under the dataset's commit lock, rebasing onto commits made meanwhile by other writers."""
        if not self.session.has_uncommitted_changes:
            return None
        with _CommitLock(self.dataset.path):
            if self.new_assets:
                self._assign_splits()
            for attempt in range(5):
                try:
                    self.snapshot_id = self.session.commit(message, rebase_with=icechunk.ConflictDetector())
                    return self.snapshot_id
                except icechunk.ConflictError:
                    time.sleep(0.05 * (attempt + 1))
                except icechunk.RebaseFailedError as exc:
                    raise StoreError(
                        f"another writer added the same episodes meanwhile ({_first_line(exc)}); re-run to resume"
                    ) from exc
        raise StoreError(f"could not commit to {self.dataset.path} after 5 attempts")

    def _assign_splits(self) -> None:
        """Under the commit lock: bring the session to the branch tip, then extend the root attribute `splits`
        (conventions.splits) by every stored asset it does not assign yet, this batch's included.

        Rebasing first keeps both writers' assignments: two batches that each rewrote the root attributes from
        their parent snapshot conflict on rebase (tried: the second commit failed, "1 conflicts found"), and a
        solver that resolved it would keep one writer's dict. At the tip, under the lock, the attribute read here
        is the newest, and no other commit lands before this one."""
        self.rebase_to_tip("assets")
        root = zarr.open_group(self.session.store, mode="r+")
        attrs = root.attrs.asdict()
        stored = sorted(root["assets"].group_keys())
        current = attrs.get("splits")
        if current is None:
            if any(a not in self.new_assets for a in stored):
                return  # assets stored before splits were: that store keeps the hash split (docs/loaders.md)
            assigned, seed, fractions = {}, int(attrs.get("split_seed", 0)), FRACTIONS
        else:
            try:
                assigned, seed, fractions = read_splits_attr(current)
            except ContactArtError as exc:
                raise StoreError(f"{self.dataset.path}: {exc}") from None
        known = {a for ids in assigned.values() for a in ids}
        new: dict[str, list[str]] = {}
        for asset_id in stored:
            if asset_id not in known:  # this batch's, or one an older contactart_data added to this store
                category = self.new_assets.get(asset_id) or dict(root[f"assets/{asset_id}"].attrs)["meta"].get("category")
                if isinstance(category, str):
                    new.setdefault(category, []).append(asset_id)
        attrs["splits"] = splits_attr(assign_by_category(assigned, new, seed, fractions), seed, fractions)
        check_attrs(attrs, "root_attrs.schema.json", "/")
        root.attrs["splits"] = attrs["splits"]


def pack_folder(folder: Path) -> bytes:
    """A deterministic tar of a folder: sorted names, zero times and ids, so equal folders give equal bytes."""
    if not folder.is_dir():
        raise StoreError(f"asset folder not found: {folder}")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for path in sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".")):
            info = tarfile.TarInfo(path.relative_to(folder).as_posix())
            info.size = path.stat().st_size
            info.mode = 0o644
            with open(path, "rb") as fh:
                tar.addfile(info, fh)
    return buf.getvalue()


def _prepare_group(
    specs: dict[str, ArraySpec], arrays: dict[str, Any], where: str, dims: dict[str, int]
) -> dict[str, np.ndarray]:
    unknown = sorted(set(arrays) - set(specs))
    if unknown:
        raise SchemaError(f"{where}/{unknown[0]}: not an array of the schema (schemas/arrays.json)")
    missing = [name for name, s in specs.items() if s.required and name not in arrays]
    if missing:
        raise SchemaError(f"{where}/{missing[0]}: required array missing")
    return {name: prepare_array(specs[name], arrays[name], dims, f"{where}/{name}") for name in sorted(arrays)}


def _write_arrays(
    group: zarr.Group, arrays: dict[str, np.ndarray], per_frame: bool = False, per_set: bool = False
) -> None:
    for name, arr in arrays.items():
        chunks, shards = chunk_layout(arr.shape, per_frame, per_set)
        out = group.create_array(
            name,
            shape=arr.shape,
            dtype=arr.dtype,
            chunks=chunks,
            shards=shards,
            compressors=compressors(arr.dtype),
            fill_value=0,
            # Skips zarr's per-chunk "all fill value?" scan: a third of the write CPU of a rendered view
            # (7.6 instead of 12 ms per 640x480 frame-view). All-zero chunks are then stored, compressed to bytes.
            config={"write_empty_chunks": True},
        )
        if arr.size:
            out[...] = arr
