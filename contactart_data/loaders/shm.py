"""Shared-memory slots that DataLoader workers reuse for the batches they send to the main process.

A tensor that torch sends from a worker travels as a file descriptor of a fresh shared-memory segment, and a
buffer made for every batch pays for its fresh pages: each 4 KiB tmpfs page is faulted in and zeroed on first
write (~3 ms for the 2.8 MB of a frame-view, measured in docs/benchmarks.md "Store"), and again when the main
process first reads it. Here a worker keeps a few segments (files under /dev/shm) and writes each batch into a
slot that the main process has handed back: the batch crosses the pipe as a name, a generation and a length
(`SlotRef`); the main process maps each segment once, and either copies the batch out and frees the slot, or
keeps the batch's tensors as views of the slot (`lease`) and frees it when the last of them is gone.

Protocol: a segment is one slot, a 64-byte header and then its payload. The header's first uint32 is the state,
0 free or 1 taken; the second is a generation that the worker bumps on every take. The worker writes only a
free slot; the consumer frees it once it has copied the batch out, or once nothing views it any more (or drops it
unread), and checks on arrival
that the generation is the one sent, so a slot reused too early is an error, never a silently changed batch. A
worker with no free slot large enough makes a new one, up to `MAX_SLOTS`; past that `take` returns None and the
caller uses a fresh torch buffer, as before.

Cleanup: the main process unlinks a segment's file the first time it maps it (the mappings live on), so once
both processes end nothing is left in /dev/shm even after a SIGKILL. A worker's exit removes the files of the
segments that were never received. Only a worker killed before its first batch arrived leaves a file behind
(`contactart-shm-<pid>-*`, a batch in size).
"""

from __future__ import annotations

import mmap
import os
import secrets
import weakref
from dataclasses import dataclass
from multiprocessing import util

import numpy as np

SHM_DIR = "/dev/shm"
HEADER = 64  # bytes before the payload: state and generation (uint32 each), padded to keep the payload aligned
MAX_SLOTS = 8  # per worker process: the DataLoader keeps at most prefetch_factor + 1 of a worker's batches alive
FREE, TAKEN = 0, 1
MAX_ATTACHED = 64  # segments one consumer keeps mapped before it unmaps those of workers that have exited


@dataclass(frozen=True)
class SlotRef:
    """What crosses the pipe instead of the batch's bytes: the segment's file name, its size, the generation
    of this use, the worker's pid, and the payload bytes in use."""

    name: str
    size: int
    generation: int
    pid: int
    nbytes: int


class _Segment:
    """One mapped segment: the mmap, its uint32 header words and its uint8 payload."""

    def __init__(self, mm: mmap.mmap, name: str, pid: int):
        self.mm, self.name, self.pid = mm, name, pid
        self.header = np.frombuffer(mm, dtype=np.uint32, count=2)
        self.payload = np.frombuffer(mm, dtype=np.uint8, offset=HEADER)

    def close(self) -> None:
        self.header = self.payload = None  # type: ignore[assignment]
        try:
            self.mm.close()
        except BufferError:  # a view of it is still alive somewhere: let the garbage collector unmap it
            pass


# Worker side: this process's own segments (reset in a forked child, which must not write its parent's).
_own: list[_Segment] = []
_own_pid: int | None = None
# Consumer side: segments mapped by name.
_attached: dict[str, _Segment] = {}


def available() -> bool:
    """Whether this machine has a tmpfs at /dev/shm to make segments in."""
    return os.path.isdir(SHM_DIR) and os.access(SHM_DIR, os.W_OK)


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:  # the consumer already unlinked it
        pass


def _new_segment(payload_bytes: int) -> _Segment | None:
    size = HEADER + max(1, payload_bytes)
    size = -(-size // mmap.PAGESIZE) * mmap.PAGESIZE
    name = f"contactart-shm-{os.getpid()}-{secrets.token_hex(6)}"
    path = os.path.join(SHM_DIR, name)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    except OSError:
        return None
    try:
        # fallocate, not ftruncate: a sparse file on a full tmpfs (docker's 64 MB /dev/shm) maps fine and then
        # kills the writer with SIGBUS on its first write; reserved pages fail here, with ENOSPC, instead
        os.posix_fallocate(fd, 0, size)
        mm = mmap.mmap(fd, size)
    except OSError:
        os.close(fd)
        _unlink(path)
        return None
    os.close(fd)
    util.Finalize(None, _unlink, args=(path,), exitpriority=0)  # run at a worker's exit (multiprocessing)
    return _Segment(mm, name, os.getpid())


def take(nbytes: int) -> tuple[SlotRef, np.ndarray] | None:
    """In a worker: a free slot of at least `nbytes` payload bytes, marked taken, as (its ref, a uint8 view of
    its first `nbytes` bytes); None when no slot can be had (no /dev/shm, `MAX_SLOTS` all taken, or a full
    tmpfs), and the caller sends a fresh buffer instead."""
    global _own, _own_pid
    if _own_pid != os.getpid():
        _own, _own_pid = [], os.getpid()
    seg = next((s for s in _own if s.header[0] == FREE and s.payload.size >= nbytes), None)
    if seg is None:
        if len(_own) >= MAX_SLOTS or not available():
            return None
        # 1/8 more than asked: a batch of another category (more slots, wider rows) still fits next time
        seg = _new_segment(nbytes + nbytes // 8)
        if seg is None:
            return None
        _own.append(seg)
    seg.header[1] += 1
    seg.header[0] = TAKEN
    ref = SlotRef(seg.name, len(seg.mm), int(seg.header[1]), seg.pid, int(nbytes))
    return ref, seg.payload[:nbytes]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def attach(ref: SlotRef) -> np.ndarray:
    """In the consumer: the slot's payload (a uint8 view of `ref.nbytes` bytes, valid until `release`). The
    segment is mapped on its first use and its file unlinked then."""
    seg = _attached.get(ref.name)
    if seg is None:
        if len(_attached) >= MAX_ATTACHED:  # unmap the segments of workers that have exited
            for name in [n for n, s in _attached.items() if not _pid_alive(s.pid)]:
                _attached.pop(name).close()
        path = os.path.join(SHM_DIR, ref.name)
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as exc:
            raise RuntimeError(f"shared-memory slot {ref.name} of DataLoader worker {ref.pid} is gone ({exc})") from exc
        try:
            mm = mmap.mmap(fd, ref.size)
        finally:
            os.close(fd)
        _unlink(path)
        seg = _attached[ref.name] = _Segment(mm, ref.name, ref.pid)
    if seg.header[0] != TAKEN or int(seg.header[1]) != ref.generation:
        raise RuntimeError(f"shared-memory slot {ref.name} was reused before its batch was read "
                           f"(generation {int(seg.header[1])}, sent {ref.generation})")
    return seg.payload[:ref.nbytes]


def release(ref: SlotRef) -> None:
    """In the consumer: hand the slot back to its worker (after the batch was copied out of it)."""
    seg = _attached.get(ref.name)
    if seg is not None and int(seg.header[1]) == ref.generation:
        seg.header[0] = FREE


def lease(ref: SlotRef) -> np.ndarray:
    """In the consumer: the slot's payload as a uint8 array of `ref.nbytes` bytes that owns the slot: it goes back
    to its worker once this array and every array or tensor viewing it are gone (a batch handed out without a
    copy). The worker writes only a freed slot, so a batch kept alive is never overwritten; while a consumer
    keeps more than `MAX_SLOTS` of a worker's batches, that worker sends fresh buffers instead."""
    attach(ref)  # maps it, and checks that the slot still holds this batch
    arr = np.frombuffer(memoryview(_attached[ref.name].mm)[HEADER:HEADER + ref.nbytes], dtype=np.uint8)
    # numpy holds the buffer through a memoryview of its own: the base of `arr` and of every view of it (a
    # view's base skips arrays that do not own their data), so it dies with the last of them
    assert isinstance(arr.base, memoryview)
    weakref.finalize(arr.base, release, ref)
    return arr
