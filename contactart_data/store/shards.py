"""Frame reads of sharded image arrays without zarr's per-chunk machinery (`EpisodeReader.read_frames`).

A rendered view's arrays are [T, ...], one frame per inner chunk, `FRAMES_PER_SHARD` frames per shard
(docs/format.md). zarr reads one frame of such an array in ~2.4 ms at 320 x 240, of which the Blosc decode is
~0.2 ms: the rest is its async pipeline and the shard-index fetch of every read. Here a frame costs one
byte-range request per array (all arrays of a call in one `get_partial_values`), the shard's index is fetched
once per reader and kept (a read-only snapshot never changes), and the chunk is CRC-checked and Blosc-decoded
straight into the output array. Any layout or chunk this module does not handle goes back to zarr (the caller's
`read`), so values and error messages stay exactly zarr's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import google_crc32c
import numcodecs.blosc
import numpy as np

_EMPTY = 2**64 - 1  # offset and length of an inner chunk that was never written (zarr's sharding codec)


@dataclass(frozen=True)
class FrameLayout:
    """How one sharded [T, ...] array is stored: what the fast path needs of its metadata document."""

    dtype: np.dtype
    shape: tuple[int, ...]
    frames_per_shard: int
    chunk_crc: bool  # inner chunks end with a CRC32C (the crc32c codec)
    index_crc: bool  # the shard index ends with one
    index_at_end: bool

    @property
    def index_bytes(self) -> int:
        """Size of a shard's index: (offset, length) uint64 pairs of every inner chunk, then the CRC."""
        return 16 * self.frames_per_shard + 4 * self.index_crc

    def shard_key(self, shard: int) -> str:
        """Chunk key of a shard (default encoding, '/' separator), relative to the array."""
        return "c/" + "/".join([str(shard)] + ["0"] * (len(self.shape) - 1))


def frame_layout(meta: dict[str, Any]) -> FrameLayout | None:
    """The layout of an array whose metadata document is `meta`, when it is a [T, ...] array sharded along T
    only, with one frame per little-endian Blosc inner chunk; None for anything else (read through zarr)."""
    try:
        shape = tuple(int(x) for x in meta["shape"])
        grid = meta["chunk_grid"]
        shard = tuple(int(x) for x in grid["configuration"]["chunk_shape"])
        keys = meta.get("chunk_key_encoding", {"name": "default"})
        (codec,) = meta["codecs"]
        conf = codec["configuration"]
        inner = tuple(int(x) for x in conf["chunk_shape"])
        chunk_codecs, index_codecs = conf["codecs"], conf.get("index_codecs", [{"name": "bytes"}, {"name": "crc32c"}])
        dtype = np.dtype(meta["data_type"])
    except (KeyError, TypeError, ValueError):
        return None
    names = [c.get("name") for c in chunk_codecs]
    index_names = [c.get("name") for c in index_codecs]
    little = all(c.get("configuration", {}).get("endian", "little") == "little"
                 for c in (*chunk_codecs, *index_codecs) if c.get("name") == "bytes")
    if (meta.get("zarr_format") != 3 or meta.get("node_type") != "array" or grid.get("name") != "regular"
            or codec.get("name") != "sharding_indexed" or meta.get("storage_transformers")
            or len(shape) < 2 or len(shard) != len(shape) or len(inner) != len(shape)
            or inner != (1, *shape[1:]) or shard[1:] != shape[1:] or shard[0] < 1
            or names not in (["bytes", "blosc"], ["bytes", "blosc", "crc32c"])
            or index_names not in (["bytes"], ["bytes", "crc32c"]) or not little
            or keys.get("name") != "default" or keys.get("configuration", {}).get("separator", "/") != "/"
            or dtype.kind not in "biuf" or conf.get("index_location", "end") not in ("start", "end")):
        return None
    return FrameLayout(dtype, shape, shard[0], len(names) == 3, len(index_names) == 2,
                       conf.get("index_location", "end") == "end")


def layout_of(array) -> FrameLayout | None:
    """`frame_layout` of an open zarr array (its metadata is already in memory: no request)."""
    try:
        meta = array.metadata.to_dict()
    except AttributeError:
        return None
    return frame_layout(json.loads(json.dumps(meta, default=str)))


def parse_index(layout: FrameLayout, blob: np.ndarray) -> np.ndarray | None:
    """[frames_per_shard, 2] (offset, length) of a shard's inner chunks from its index bytes (uint8 [n]), or
    None when they do not check."""
    if len(blob) != layout.index_bytes:
        return None
    body = blob[: 16 * layout.frames_per_shard]
    if layout.index_crc and google_crc32c.value(body).to_bytes(4, "little") != blob[-4:].tobytes():
        return None
    return body.view("<u8").reshape(-1, 2).copy()


def decode_frame(layout: FrameLayout, blob: np.ndarray, out: np.ndarray) -> bool:
    """Check and decode one inner chunk (uint8 [n], as fetched: not copied) into `out` (shape[1:], the layout's
    dtype); False when it fails."""
    raw = blob
    if layout.chunk_crc:
        raw, stored = blob[:-4], blob[-4:].tobytes()
        if google_crc32c.value(raw).to_bytes(4, "little") != stored:
            return False
    try:
        numcodecs.blosc.decompress(raw, out)  # a size mismatch raises: corrupt bytes
    except (RuntimeError, ValueError, TypeError):
        return False
    return True


def chunk_range(index: np.ndarray, i: int) -> tuple[int, int] | None:
    """(start, stop) bytes of inner chunk i in its shard, or None when it was never written."""
    offset, length = (int(x) for x in index[i])
    if offset == _EMPTY and length == _EMPTY:
        return None
    return offset, offset + length
