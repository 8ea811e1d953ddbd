"""Pin a Ray task's process to CPUs of its own for the task's duration.

Ray's CPU resources are logical: a task that asks for 1 CPU is counted against one, but its process may run on
any of the node's CPUs, and so may its threads. A render task has two busy threads (Python converting frames,
lavapipe rasterising the next), so two unpinned tasks on two CPUs are four threads that the kernel moves
between the CPUs. Measured on this project's VM (2 cores, 2026-12-22, 8 episodes x 2 views each, render +
label, `/tmp`-run pairs of `benchmarks/scale_bench.py --local-only`): two local stages at once reach 0.99 and
0.90 of twice one pinned stage when each is pinned to its own CPU, 0.89 and 0.72 when neither is; the Ray
configurations measured 0.67-0.87 unpinned (docs/benchmarks.md).

Slots are claimed with `flock` on one file per CPU group in a folder every process of the node sees, so tasks
of any worker process, or of two drivers on one node, never share a slot; the kernel drops a dead process's
lock. A task that finds no free slot (more processes running tasks than slots: a fractional `num_cpus`, other
jobs) runs unpinned, as Ray would have run it. The slot is released when the task ends, so an idle worker
holds none.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def slot_dir() -> Path:
    """The node-wide folder of slot lock files (CONTACTART_CPU_SLOTS, or `<tmp>/contactart-cpu-slots`)."""
    return Path(os.environ.get("CONTACTART_CPU_SLOTS") or Path(tempfile.gettempdir()) / "contactart-cpu-slots")


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: the calling thread only
        return [0]


def _set_affinity(cpus: set[int]) -> None:
    # sched_setaffinity acts on one thread; threads started before the task (the renderer's, Ray's) need it too.
    for tid in _threads():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(tid, cpus)


@contextlib.contextmanager
def cpu_slot(cpus_per_task: float, folder: Path | None = None) -> Iterator[set[int] | None]:
    """Pin every thread of this process to a free group of `cpus_per_task` CPUs for the block; yields the CPUs,
    or None where it runs unpinned (a fractional or too large `cpus_per_task`, no free group, no affinity
    support). The CPUs allowed before are restored after."""
    if not hasattr(os, "sched_setaffinity") or cpus_per_task < 1 or cpus_per_task != int(cpus_per_task):
        yield None
        return
    allowed = sorted(os.sched_getaffinity(0))
    size = int(cpus_per_task)
    groups = [allowed[i:i + size] for i in range(0, len(allowed) - size + 1, size)]
    folder = folder or slot_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        yield None
        return
    held = None
    for group in groups:
        fd = os.open(folder / f"cpu-{'-'.join(map(str, group))}", os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        held = (fd, set(group))
        break
    if held is None:
        yield None
        return
    fd, cpus = held
    try:
        _set_affinity(cpus)
        yield cpus
    finally:
        _set_affinity(set(allowed))
        os.close(fd)  # drops the lock
