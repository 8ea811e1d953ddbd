"""Stages on a Ray cluster: one Ray task per episode, writing into an icechunk fork that the driver merges and
commits.

For each unit of work (an episode) the driver opens a writable session at the branch tip and forks it
(icechunk's `Session.fork()`); the fork travels to a Ray task, which reads the dataset as of that snapshot through
the fork (assets included: workers need no shared disk) and writes the episode's new groups into it. The task
returns the fork; the driver merges it into the session it came from (`Session.merge`) and commits, rebasing onto
whatever was committed meanwhile. So:

- nothing is visible in the store before the driver's commit, and each commit holds whole episodes;
- commits land in the order the units were planned, the order of the local stage, so the split assignment and
  every array equal a local run's (tests/test_scale.py compares them array by array);
- a task whose worker process dies is retried by Ray (`max_retries`) from the same fork, and what the dead
  worker wrote is unreferenced (`contactart gc` removes it);
- a driver that dies loses only uncommitted episodes: a re-run plans what the store still lacks, as the
  local stages do.

The fork carries icechunk's storage settings, S3 credentials included, inside Ray's object store (icechunk's
design for distributed writes); they are never printed or logged.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from contactart_data.errors import ContactArtError

# Ray's address forms besides host:port: "auto" (a cluster this machine belongs to: RAY_ADDRESS or the one
# `ray start` left in /tmp/ray) and "local" (start a single-machine cluster inside this process).
LOCAL = "local"


class ScaleError(ContactArtError):
    """Ray is missing, a cluster cannot be reached, or a task failed for a reason of the user's."""


@dataclass(frozen=True)
class RayOptions:
    """Where and how to run tasks: the cluster address and what each task asks of it.

    The per-task figures are the scheduler's reservations, not limits. 1.5 GiB is a choice, not a measurement:
    no task's peak memory was measured (a 640x480 view with stereo holds ~50 MB of arrays, plus SAPIEN and
    lavapipe)."""

    address: str = "auto"
    cpus_per_task: float = 1.0
    memory_per_task_mb: int = 1536
    gpus_per_task: float = 0.0  # the CPU renderer and stereo use none; a CUDA SAPIEN backend could ask for one
    max_retries: int = 3  # Ray re-runs a task whose worker died this many times
    in_flight: int = 0  # tasks submitted ahead of the oldest uncommitted one; 0: 2 x the cluster's CPUs
    # Each task pins its process to cpus_per_task CPUs of its own while it runs (scale/cpu_slots.py): two
    # unpinned render processes on 2 cores reached 0.72-0.89 of the pinned ones' throughput on this project's VM.
    pin_cpus: bool = True

    def check(self) -> RayOptions:
        """Raise ScaleError naming the first bad option; return self."""
        if not self.address:
            raise ScaleError("--ray needs an address: host:port, auto or local")
        if self.cpus_per_task <= 0:
            raise ScaleError(f"cpus_per_task= must be > 0, got {self.cpus_per_task}")
        if self.memory_per_task_mb < 0 or self.gpus_per_task < 0 or self.max_retries < 0 or self.in_flight < 0:
            raise ScaleError("memory_per_task_mb=, gpus_per_task=, max_retries= and in_flight= must be >= 0")
        return self


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ScaleError("--ray needs Ray: pip install 'contactart-data[scale]' (docs/scale.md)") from None
    return ray


def connect(options: RayOptions):
    """Connect this process to the cluster (once); returns the `ray` module. ScaleError when unreachable."""
    ray = _import_ray()
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = dict(log_to_driver=False, include_dashboard=False, configure_logging=False)
    try:
        if options.address == LOCAL:
            # A cluster inside this process, capped like tests/test_scale.py's: the object store would otherwise
            # reserve 30% of RAM.
            ray.init(address="local", num_cpus=os.cpu_count(), object_store_memory=512 * 2**20, **kwargs)
        else:
            kwargs.pop("include_dashboard")
            ray.init(address=options.address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        text = str(exc).strip().splitlines()
        raise ScaleError(f"cannot connect to the Ray cluster at {options.address}: "
                         f"{text[0] if text else type(exc).__name__}") from None
    return ray


def _pinned(fn: Callable, cpus_per_task: float, *args):
    """Run `fn(*args)` with this process pinned to a CPU slot of its own (None: unpinned)."""
    from contactart_data.scale.cpu_slots import cpu_slot

    with cpu_slot(cpus_per_task):
        return fn(*args)


_REMOTES: dict[Callable, Any] = {}


def _submit(ray, fn: Callable, options: RayOptions, *args):
    """Submit `fn(*args)` as a Ray task (named after fn) with the options' resources; returns its ObjectRef."""
    target, call = (_pinned, (fn, options.cpus_per_task, *args)) if options.pin_cpus else (fn, args)
    if target not in _REMOTES:
        _REMOTES[target] = ray.remote(target)
    return _REMOTES[target].options(
        name=getattr(fn, "__name__", "task"),
        num_cpus=options.cpus_per_task,
        memory=int(options.memory_per_task_mb * 2**20) or None,
        num_gpus=options.gpus_per_task or None,
        max_retries=options.max_retries,
        retry_exceptions=False,  # a ContactArtError is the user's to fix, not a flaky worker
    ).remote(*call)


@dataclass
class TaskTiming:
    """Driver-side seconds spent per unit, outside the task itself (the overhead scale_bench.py reports)."""

    fork: float = 0.0  # writable session + fork
    merge_commit: float = 0.0  # merge + commit (with rebase)
    units: int = 0


def run_units(
    ds,
    units: Iterable[Any],
    task: Callable[..., tuple[Any, Any]],
    args: tuple,
    options: RayOptions,
    message: Callable[[Any, Any], str | None],
    before_commit: Callable[[Any, Any, Any], None] | None = None,
    timing: TaskTiming | None = None,
) -> Iterator[tuple[Any, Any]]:
    """Run `task(dataset_url, fork, unit, *args) -> (fork, result)` for every unit on the cluster, and commit each
    unit's fork in unit order: merged into the session it was forked from, in a `ds.write(message(unit, result))`
    batch, where `before_commit(batch, unit, result)` may add more. A message of None commits nothing (a rejected
    episode). Yields (unit, result) after each commit."""
    ray = connect(options.check())
    window = options.in_flight or max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
    timing = timing if timing is not None else TaskTiming()
    url = str(ds.path)
    pending: deque[tuple[Any, Any, Any]] = deque()

    def finish_oldest() -> tuple[Any, Any]:
        unit, session, ref = pending.popleft()
        try:
            fork, result = ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, ContactArtError):
                raise cause from None
            raise
        except ray.exceptions.WorkerCrashedError:
            raise ScaleError(f"the task of {unit!r} lost its worker {options.max_retries + 1} times; "
                             "re-run to resume (finished episodes are committed)") from None
        start = time.perf_counter()
        text = message(unit, result)
        if text is not None:
            with ds.write(text, session=session) as batch:
                batch.merge(fork)
                if before_commit is not None:
                    before_commit(batch, unit, result)
        timing.merge_commit += time.perf_counter() - start
        timing.units += 1
        return unit, result

    for unit in units:
        if len(pending) >= window:
            yield finish_oldest()
        start = time.perf_counter()
        session = ds.writable_session()
        fork = session.fork()
        timing.fork += time.perf_counter() - start
        pending.append((unit, session, _submit(ray, task, options, url, fork, unit, *args)))
    while pending:
        yield finish_oldest()
