"""A read-only training cache of label sets on local disk: one file per (snapshot, episode, label set), holding
the set's decoded arrays uncompressed, so a later process reads a set with one file read instead of a store
request per array and a decode (docs/loaders.md, "Set cache").

A snapshot never changes, so a file keyed by its snapshot id never goes stale; the loaders write a set's file
the first time they read the set from the store (atomically: a temporary file, then a rename, so concurrent
workers writing the same set are harmless). Every file carries a CRC-32 of its payload: a damaged or truncated
file is a miss (read from the store again and rewritten), never wrong values.

File layout: 8 bytes magic `CASET001`, a little-endian uint64 header length, the JSON header
`{"arrays": [[name, dtype, shape, offset, nbytes], ...], "crc32": int, "payload": int}`, then the payload
(each array's C-order bytes at an 8-byte aligned offset).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from pathlib import Path

import numpy as np

MAGIC = b"CASET001"


def set_path(root: str | os.PathLike, snapshot_id: str, episode_id: str, set_name: str,
             names: tuple[str, ...]) -> Path:
    """The cache file of one label set: `root/<snapshot id>/<episode id>/<set>-<hash of the array names>.caset`."""
    tag = hashlib.blake2b("\n".join(names).encode(), digest_size=4).hexdigest()
    return Path(root) / snapshot_id / episode_id / f"{set_name}-{tag}.caset"


def write_set(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write the arrays to `path` atomically (temporary file in the same folder, then rename)."""
    entries, offset = [], 0
    for name, a in arrays.items():
        entries.append([name, a.dtype.str, list(a.shape), offset, int(a.nbytes)])
        offset += -(-a.nbytes // 8) * 8
    payload = bytearray(offset)
    for (_, _, _, at, n), a in zip(entries, arrays.values(), strict=True):
        payload[at:at + n] = np.ascontiguousarray(a).tobytes()
    header = json.dumps({"arrays": entries, "crc32": zlib.crc32(payload), "payload": offset}).encode()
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


def read_set(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file ({name: writable array}), or None when it is absent, damaged or lacks one of
    `names`."""
    try:
        with open(path, "rb") as fh:
            data = bytearray(os.fstat(fh.fileno()).st_size)  # read straight into a writable buffer, one copy
            if fh.readinto(data) != len(data):
                return None
    except OSError:
        return None
    try:
        if data[:8] != MAGIC:
            return None
        (n,) = struct.unpack_from("<Q", data, 8)
        header = json.loads(bytes(data[16:16 + n]))
        payload = memoryview(data)[16 + n:]
        if len(payload) != header["payload"] or zlib.crc32(payload) != header["crc32"]:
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
    return {x: out[x] for x in names}
