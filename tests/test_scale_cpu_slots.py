"""CPU slots of Ray tasks (contactart_data/scale/cpu_slots.py): each task's process, every thread of it, pinned
to CPUs no other running task holds; unpinned where none is free; the affinity restored after."""

from __future__ import annotations

import multiprocessing
import os
import threading

import pytest

from contactart_data.scale.cpu_slots import cpu_slot

ALLOWED = sorted(os.sched_getaffinity(0))


def _hold_slot(folder: str, report) -> None:
    import time
    from pathlib import Path

    with cpu_slot(1, Path(folder)) as cpus:
        report.put(sorted(cpus) if cpus else None)
        time.sleep(60)  # killed by the test


def _child_slot(folder: str, report) -> None:
    from pathlib import Path

    with cpu_slot(1, Path(folder)) as cpus:
        report.put(sorted(cpus) if cpus else None)


def test_every_thread_is_pinned_and_restored(tmp_path):
    stop = threading.Event()
    started_before = threading.Thread(target=stop.wait, daemon=True)  # as the renderer's threads are
    started_before.start()
    try:
        with cpu_slot(1, tmp_path) as cpus:
            assert cpus is not None and len(cpus) == 1 and cpus <= set(ALLOWED)
            assert os.sched_getaffinity(0) == cpus
            assert os.sched_getaffinity(started_before.native_id) == cpus
        assert os.sched_getaffinity(0) == set(ALLOWED)
        assert os.sched_getaffinity(started_before.native_id) == set(ALLOWED)
    finally:
        stop.set()


def test_fractional_or_oversized_requests_run_unpinned(tmp_path):
    for cpus_per_task in (0.5, 1.5, len(ALLOWED) + 1):
        with cpu_slot(cpus_per_task, tmp_path) as cpus:
            assert cpus is None
            assert os.sched_getaffinity(0) == set(ALLOWED)


@pytest.mark.skipif(len(ALLOWED) < 2, reason="needs 2 CPUs to give two processes slots of their own")
def test_concurrent_processes_get_distinct_cpus_and_a_dead_holder_frees_its_slot(tmp_path):
    ctx = multiprocessing.get_context("fork")  # the targets live in this test module
    report = ctx.Queue()

    def child(target):
        proc = ctx.Process(target=target, args=(str(tmp_path), report))
        proc.start()
        return proc, report.get(timeout=60)

    holders = []
    try:
        holders.append(child(_hold_slot))
        holders.append(child(_hold_slot))
        (_, first), (_, second) = holders
        assert first and second and set(first).isdisjoint(second), (first, second)
        if len(ALLOWED) == 2:
            third, got = child(_child_slot)  # both CPUs are held: it runs unpinned
            third.join(30)
            assert got is None, got
            holders[0][0].kill()  # a holder killed with its slot: the kernel drops the lock
            holders[0][0].join(10)
            fourth, got = child(_child_slot)
            fourth.join(30)
            assert got == first, (got, first)
    finally:
        for proc, _ in holders:
            proc.kill()
            proc.join(10)
