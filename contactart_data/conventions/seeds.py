"""Stable seeds: random streams that depend on named parts only (dataset seed, ids, indices, purpose), the same on
every machine and Python run (no `hash()`, which is salted per process).

One family with two digests, kept because each one already fixed stored data:
- `stable_seed` / `stable_unit`: sha256 of the parts joined by "/" (assets, episodes, label samples, splits);
- `stable_rng`: a numpy SeedSequence of the parts, strings as their crc32 (camera, appearance and sensor streams
  of a rendered view).
Changing either formula changes stored datasets: add a new function instead.
"""

from __future__ import annotations

import hashlib
import zlib

import numpy as np


def _digest(parts: tuple[object, ...]) -> bytes:
    return hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()


def stable_seed(*parts: object) -> int:
    """A 31-bit seed from `parts`: the first 4 bytes (little-endian) of sha256("p0/p1/..."), top bit cleared."""
    return int.from_bytes(_digest(parts)[:4], "little") & 0x7FFFFFFF


def stable_unit(*parts: object) -> float:
    """A number in [0, 1) from `parts`: the first 8 bytes (little-endian) of sha256("p0/p1/...") over 2**64."""
    return int.from_bytes(_digest(parts)[:8], "little") / 2.0**64


def stable_rng(*parts: int | str) -> np.random.Generator:
    """A numpy Generator seeded by the SeedSequence of `parts`: ints as they are, strings as their crc32."""
    return np.random.default_rng([int(p) if not isinstance(p, str) else zlib.crc32(p.encode()) for p in parts])
