"""A read-only training cache of label sets on local disk: one file per (snapshot, episode, label set, row
layout), holding the set's sample rows uncompressed (every key of every frame, as the loaders build them), so a
later process reads a set with one file read instead of a store request, a decode and the key building
(docs/loaders.md, "Set cache").

A snapshot never changes, so a file keyed by its snapshot id never goes stale; the loaders write a set's file
the first time they read the set from the store (atomically: a temporary file, then a rename, so concurrent
workers writing the same set are harmless). Every file carries a CRC-32C of its payload: a damaged or truncated
file is a miss (read from the store again and rewritten), never wrong values.

A file is read by mapping it (its pages come straight from the OS page cache, nothing is copied) and checking
its CRC-32C (hardware, google-crc32c): 0.16 ms for a 1.2 MB train5 set here, against 0.8 ms to read it into
fresh memory and check a zlib CRC-32 (docs/benchmarks.md, "Loaders"). The arrays are therefore read-only views
of the mapping. Never edit a cache file in place while a loader runs (a file truncated under a mapping faults
the reader); deleting files or the folder is always safe.

File layout: 8 bytes magic `CASET002`, a little-endian uint64 header length, the JSON header
`{"arrays": [[name, dtype, shape, offset, nbytes], ...], "crc32c": int, "payload": int, "meta": any}`, then the
payload (each array's C-order bytes at an 8-byte aligned offset). `meta` is the caller's (the loaders keep the
row layout there).
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import struct
from pathlib import Path

import google_crc32c
import numpy as np

MAGIC = b"CASET002"  # 001: the same with zlib CRC-32, arrays not rows (now a miss)


def set_path(root: str | os.PathLike, snapshot_id: str, episode_id: str, set_name: str,
             names: tuple[str, ...]) -> Path:
    """The cache file of one label set: `root/<snapshot id>/<episode id>/<set>-<hash of names>.caset`; `names`
    is whatever tells two kinds of file of one set apart (the loaders: their row layout's tag)."""
    tag = hashlib.blake2b("\n".join(names).encode(), digest_size=4).hexdigest()
    return Path(root) / snapshot_id / episode_id / f"{set_name}-{tag}.caset"


def write_set(path: Path, arrays: dict[str, np.ndarray], meta: object = None) -> None:
    """Write the arrays (and `meta`, JSON-able) to `path` atomically (temporary file in the same folder, then
    rename)."""
    entries, offset = [], 0
    for name, a in arrays.items():
        entries.append([name, a.dtype.str, list(a.shape), offset, int(a.nbytes)])
        offset += -(-a.nbytes // 8) * 8
    payload = bytearray(offset)
    for (_, _, _, at, n), a in zip(entries, arrays.values(), strict=True):
        payload[at:at + n] = np.ascontiguousarray(a).tobytes()
    header = json.dumps({"arrays": entries, "crc32c": google_crc32c.value(payload), "payload": offset,
                         "meta": meta}).encode()
    header += b" " * (-(16 + len(header)) % 8)  # the payload starts 8-byte aligned
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(MAGIC + struct.pack("<Q", len(header)) + header)
            fh.write(payload)
        os.replace(tmp, path)
    except OSError:  # a full or read-only disk only costs the cache, never the read
        tmp.unlink(missing_ok=True)


def read_set(path: Path, names: tuple[str, ...], *, with_meta: bool = False):
    """The arrays of a cache file ({name: read-only array viewing the file's mapping}; with `with_meta`,
    (arrays, meta)), or None when it is absent, damaged or lacks one of `names`."""
    try:
        with open(path, "rb") as fh:
            data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):  # ValueError: an empty file cannot be mapped
        return None
    try:
        if data[:8] != MAGIC:
            return None
        (n,) = struct.unpack_from("<Q", data, 8)
        header = json.loads(data[16:16 + n])
        payload = memoryview(data)[16 + n:]
        if len(payload) != header["payload"] or google_crc32c.value(payload) != header["crc32c"]:
            return None
        out = {}
        for name, dtype, shape, at, nbytes in header["arrays"]:
            out[name] = np.frombuffer(payload, dtype=np.dtype(dtype), count=int(np.prod(shape, dtype=np.int64)),
                                      offset=at).reshape(shape)
            if out[name].nbytes != nbytes:
                return None
    except (ValueError, KeyError, TypeError, struct.error, json.JSONDecodeError):
        return None
    if any(x not in out for x in names):
        return None
    arrays = {x: out[x] for x in names}
    return (arrays, header.get("meta")) if with_meta else arrays
