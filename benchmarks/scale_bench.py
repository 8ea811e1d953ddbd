"""Scale-out benchmark: render + label frame-views/s on 1 and 2 Ray workers into S3, against the local stage.

    .venv/bin/python benchmarks/scale_bench.py [--episodes 8 --views 2 --width 320 --height 240]
        [--stereo-width 424] [--fps 5] [--noop-tasks 40] [--forks 100] [--workers 1,2] [--targets s3,folder]
        [--pair] [--rounds 1]

In one run, on one machine, it starts a SeaweedFS S3 server and Ray heads on loopback (tests/scale_fixtures.py),
records the same episodes into each target (not timed), and times `render` then `label-contacts` (library calls,
progress off) three ways:

- local, pinned: the single-process stage into a folder, in a child process pinned to one CPU (the baseline:
  what one core does; unpinned, its writer thread compresses on the second core while the renderer runs);
- local, unpinned: the same in this process, for reference;
- ray-1 / ray-2: `--ray` with a head of 1 and of 2 CPUs, into s3://.

Every configuration runs with LP_NUM_THREADS=1 (lavapipe's rasteriser threads) and one OpenCV/BLAS thread, so
one worker is one core: otherwise the single-process baseline already spreads its rasterising over both cores,
and "2 workers" measures lavapipe's threading instead of the scale-out. The parallel efficiency is
rate(ray-n) / (n x rate(local, pinned)). The busy CPU of the whole machine (every process, the S3 server's and
Ray's daemons included) is reported per frame-view beside each figure.

With `--pair`, two pinned local stages also run at once, one per CPU, each on its own copy of the episodes: the
machine's own ceiling for two one-core processes that share nothing (docs/scale.md: 0.76-0.99 here, as the
machine drifts). Each row splits the busy CPU by process (driver, Ray workers, Ray's daemons, S3 server, other).

With `--rounds N`, the baseline and every configuration are measured N times, alternated, each configuration
against its own round's baseline, and the median efficiency over rounds is reported: the machine's speed drifts
over minutes (the same work cost 153-217 CPU-ms a frame-view in runs an hour apart), so a baseline measured once
and a configuration measured minutes later compare two machines.

The per-task overhead is measured separately: `--noop-tasks` tasks that only return their fork, through the same
pipeline (scheduling + fork + merge + commit), and `--forks` forks merged and committed at once (the merge and
commit cost at >= 100 concurrent forks, docs/scale.md).
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ONE_THREAD = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def noop_unit(url: str, fork, unit, payload: int):
    """A task that writes one tiny group into its fork: the pipeline's cost without the work."""
    import numpy as np
    import zarr

    g = zarr.open_group(fork.store, mode="r+").create_group(f"episodes/noop-{unit:04d}")
    g.create_array("x", shape=(payload,), dtype="u1", chunks=(payload,))[:] = np.zeros(payload, "u1")
    return fork, unit


def warm_renderer(seconds_apart: float = 0.0) -> tuple[int, float]:
    """This process's renderer and its first frame (6-25 s with lavapipe, once per process), and the stages'
    modules imported, as `_render_label` imports them before its clock starts in the local configurations
    (the label stage's imports, torch among them, take ~2.7 s; a Ray worker otherwise paid them inside its
    first task: in one traced 4-episode run its first render task took 9.2-9.8 s, the next 6.3-6.5 s);
    (pid, seconds)."""
    import contactart_data.label.stage  # noqa: F401
    import contactart_data.render.stage  # noqa: F401
    from contactart_data.render.stereo_eval import box_scene, rgb_camera

    start = time.perf_counter()
    scene, _ = box_scene()
    _, cam, _, _ = rgb_camera(scene, 64, 48)
    scene.update_render()
    cam.take_picture()
    cam.get_picture("Color")
    time.sleep(seconds_apart)  # hold the worker so the next warm-up task lands on another one
    return os.getpid(), time.perf_counter() - start


def _warm_workers(n: int) -> str:
    import ray

    remote = ray.remote(num_cpus=1)(warm_renderer)
    results = ray.get([remote.remote(2.0) for _ in range(n)])
    pids = {pid for pid, _ in results}
    return f"{len(pids)} worker(s) warmed, {statistics.median(t for _, t in results) - 2.0:.1f} s each"


def _record(url: str, categories: list[str], instances: int, fps: float) -> None:
    from contactart_data.record.stage import RecordOptions, record_dataset
    from contactart_data.store import Dataset

    Dataset.create(url, categories=categories)
    for category in categories:
        record_dataset(url, category, RecordOptions(episodes_per_instance=1, fps=fps),
                       instances=list(range(instances)), progress=False)


class _Cpu:
    """Busy CPU-seconds of the whole machine (every process: workers, driver, S3 server, Ray's daemons), of the
    S3 server's process alone (`server`: its pid), and per kind of process (`by_kind`: the driver, Ray workers,
    Ray's daemons, the S3 server, the rest), from each process's own CPU times at the start and the end."""

    def __init__(self, server: int | None = None):
        self.server_pid, self.server = server, 0.0

    def _kind(self, proc) -> str:
        if proc.pid == os.getpid():
            return "driver"
        if proc.pid == self.server_pid:
            return "s3 server"
        name = " ".join(proc.info["cmdline"] or [proc.info["name"] or ""])
        if "ray::" in name or "default_worker.py" in name:
            return "ray workers"
        if any(k in name for k in ("raylet", "gcs_server", "ray/", "dashboard", "log_monitor", "monitor.py")):
            return "ray daemons"
        return "other"

    def _snapshot(self) -> dict[int, tuple[str, float]]:
        import psutil

        out = {}
        for proc in psutil.process_iter(["cmdline", "name", "cpu_times"]):
            t = proc.info["cpu_times"]
            if t is not None:
                out[proc.pid] = (self._kind(proc), t.user + t.system)
        return out

    def __enter__(self):
        import psutil

        self._procs = self._snapshot()
        self._t0, self._c0 = time.perf_counter(), psutil.cpu_times()
        return self

    def __exit__(self, *exc):
        import psutil

        c1 = psutil.cpu_times()
        self.busy = sum(getattr(c1, f) - getattr(self._c0, f) for f in ("user", "system", "nice", "irq", "softirq"))
        self.cores = self.busy / (time.perf_counter() - self._t0)
        self.by_kind: dict[str, float] = {}
        for pid, (kind, cpu) in self._snapshot().items():
            before = self._procs.get(pid, (kind, 0.0))[1]  # a process started meanwhile counts from zero
            self.by_kind[kind] = self.by_kind.get(kind, 0.0) + max(0.0, cpu - before)
        self.server = self.by_kind.get("s3 server", 0.0)

    def split(self, frame_views: int) -> str:
        """CPU-ms a frame-view per kind of process, largest first."""
        parts = sorted(self.by_kind.items(), key=lambda kv: -kv[1])
        return ", ".join(f"{k} {v / frame_views * 1000:.0f}" for k, v in parts if v / frame_views >= 0.0005)


def _pinned_cmd(args, folder: Path, cpu: int, barrier: Path | None = None) -> list[str]:
    cmd = ["taskset", "-c", str(cpu), sys.executable, __file__, "--local-only", str(folder),
           "--episodes", str(args.episodes), "--views", str(args.views), "--width", str(args.width), "--height",
           str(args.height), "--stereo-width", str(args.stereo_width), "--fps", str(args.fps)]
    return cmd + (["--barrier", str(barrier)] if barrier else [])


def _local_pinned(args, folder: Path) -> dict:
    """The local stage in a child process pinned to one CPU (every thread: icechunk's and OpenCV's included)."""
    import json
    import subprocess

    cpu = sorted(os.sched_getaffinity(0))[0]
    res = subprocess.run(_pinned_cmd(args, folder / "pinned", cpu), capture_output=True, text=True,
                         env={**os.environ, **ONE_THREAD}, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _local_pinned_pair(args, folder: Path) -> list[dict]:
    """The machine's own ceiling: two independent pinned local stages at once, one per CPU, each on its own
    copy of the episodes, their timed parts started together (a barrier after each has recorded and warmed its
    renderer). Two processes that share nothing but the machine can only lose to the hardware (shared caches,
    memory bandwidth, the hypervisor's scheduling), not to Ray, icechunk or the S3 server."""
    import json
    import subprocess

    cpus = sorted(os.sched_getaffinity(0))[:2]
    if len(cpus) < 2:
        raise SystemExit("--pair needs 2 CPUs; this process may use 1")
    barrier = folder / "pair-barrier"
    barrier.mkdir()
    procs = [subprocess.Popen(_pinned_cmd(args, folder / f"pair{i}", cpu, barrier), stdout=subprocess.PIPE,
                              text=True, env={**os.environ, **ONE_THREAD}) for i, cpu in enumerate(cpus)]
    out = []
    try:
        for proc in procs:
            stdout, _ = proc.communicate()
            if proc.returncode:
                raise RuntimeError(f"pinned pair child exited with {proc.returncode}")
            out.append(json.loads(stdout.strip().splitlines()[-1]))
    finally:
        for proc in procs:  # the other child would wait at the barrier for one that failed
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out


def _wait_barrier(barrier: Path, n: int = 2, timeout: float = 600.0) -> None:
    (barrier / str(os.getpid())).touch()
    deadline = time.monotonic() + timeout
    while len(list(barrier.iterdir())) < n:
        if time.monotonic() > deadline:
            raise RuntimeError(f"barrier {barrier}: the other process never arrived")
        time.sleep(0.01)


def _render_label(url: str, args, ray_options) -> tuple[float, int]:
    from contactart_data.label import LabelOptions, label_contacts
    from contactart_data.render.stage import RenderOptions, render_dataset

    render = RenderOptions(views=args.views, width=args.width, height=args.height, stereo="d415",
                           stereo_width=args.stereo_width)
    start = time.perf_counter()
    summary = render_dataset(url, render, progress=False, ray=ray_options)
    label_contacts(url, LabelOptions(points=1024, depth="stereo", surface_samples=4096), progress=False,
                   ray=ray_options)
    return time.perf_counter() - start, summary.frames_rendered


def _round(args, tmp: Path, s3, token: str, categories: list[str], instances: int, rows: list[tuple[str, str]],
           tag: str, efficiencies: dict[str, list[float]], noop: bool) -> float:
    """One round: the pinned baseline, then every configuration, each efficiency against this round's baseline
    (the machine's speed drifts over minutes: run 9 on 2026-12-22 saw 153-217 CPU-ms a frame-view for the same
    work). Appends rows and efficiencies; returns the baseline's seconds an episode."""
    from scale_fixtures import BUCKET, ray_head

    # local baseline
    tmp.mkdir(parents=True)
    local = str(tmp / "local")
    _record(local, categories, instances, args.fps)
    pinned = _local_pinned(args, tmp)
    base = pinned["frame_views"] / pinned["seconds"]
    rows.append((tag + "local stage, 1 process pinned to 1 CPU, folder (the baseline)",
                 f"{base:.2f} frame-views/s ({pinned['frame_views']} in {pinned['seconds']:.1f} s)"))
    per_episode = pinned["seconds"] / (instances * len(categories))
    if args.pair:
        pair = _local_pinned_pair(args, tmp)
        pair_rate = sum(p["frame_views"] for p in pair) / max(p["seconds"] for p in pair)
        efficiency = pair_rate / (2 * base)
        efficiencies.setdefault("2 pinned local stages", []).append(efficiency)
        rows.append((tag + "2 pinned local stages at once, 1 CPU each, folders (the machine's ceiling)",
                     f"{pair_rate:.2f} frame-views/s together; efficiency {efficiency:.2f} "
                     "(" + ", ".join(f"{p['seconds']:.1f}" for p in pair) + " s)"))
    with _Cpu() as cpu:
        seconds, frame_views = _render_label(local, args, None)
    rate = frame_views / seconds
    rows.append((tag + "local stage, 1 process, unpinned, folder",
                 f"{rate:.2f} frame-views/s (x{rate / base:.2f}; {cpu.cores:.2f} cores busy, "
                 f"{cpu.busy / frame_views * 1000:.0f} CPU-ms a frame-view; by process: "
                 f"{cpu.split(frame_views)})"))
    for n, target in ((int(w), t) for w in args.workers.split(",") for t in args.targets.split(",")):
        url = f"s3://{BUCKET}/{tmp.name}-ray{n}" if target == "s3" else str(tmp / f"bench-ray{n}")
        _record(url, categories, instances, args.fps)
        with ray_head(extra_env=ONE_THREAD, cpus=n, token=token) as head:
            os.environ.update(head.env)
            from contactart_data.scale import RayOptions, TaskTiming, connect, run_units

            options = RayOptions(address=head.address)
            connect(options)
            warmed = _warm_workers(n)
            with _Cpu(s3.proc.pid if target == "s3" else None) as cpu:
                seconds, frame_views = _render_label(url, args, options)
            rate = frame_views / seconds
            efficiency = rate / (n * base)
            efficiencies.setdefault(f"ray, {n} worker(s), {target}", []).append(efficiency)
            rows.append((tag + f"ray, {n} worker(s), {target}",
                         f"{rate:.2f} frame-views/s ({frame_views} in {seconds:.1f} s); "
                         f"efficiency {efficiency:.2f}; {cpu.cores:.2f} cores busy, "
                         f"{cpu.busy / frame_views * 1000:.0f} CPU-ms a frame-view, of which the S3 server "
                         f"{cpu.server / frame_views * 1000:.0f} ({warmed}); by process: "
                         f"{cpu.split(frame_views)}"))
            if n == max(int(w) for w in args.workers.split(",")) and target == "s3" and args.noop_tasks and noop:
                from contactart_data.store import Dataset

                ds = Dataset.open(url)
                timing = TaskTiming()

                start = time.perf_counter()
                for _ in run_units(ds, range(args.noop_tasks), noop_unit, (1024,), options,
                                   lambda _unit, _result: "noop", timing=timing):
                    pass
                wall = time.perf_counter() - start
                rows.append((tag + f"per-task overhead, {n} workers, s3 ({args.noop_tasks} no-op tasks)",
                             f"{wall / args.noop_tasks * 1000:.0f} ms a task end to end; driver: fork "
                             f"{timing.fork / timing.units * 1000:.1f} ms, merge + commit "
                             f"{timing.merge_commit / timing.units * 1000:.1f} ms"))
            import ray

            ray.shutdown()
    return per_episode


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes (laptop and microwave, half each)")
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--stereo-width", type=int, default=424)
    parser.add_argument("--fps", type=float, default=5.0)
    parser.add_argument("--noop-tasks", type=int, default=40)
    parser.add_argument("--forks", type=int, default=100)
    parser.add_argument("--workers", default="1,2", help="Ray head sizes (CPUs) to measure")
    parser.add_argument("--targets", default="s3", help="s3, folder or s3,folder: where the Ray runs write")
    parser.add_argument("--rounds", type=int, default=1,
                        help="measure the baseline and every configuration this many times, alternated; "
                             "report the median efficiency (the machine's speed drifts)")
    parser.add_argument("--pair", action="store_true",
                        help="also run two pinned local stages at once, one per CPU: the machine's own ceiling")
    parser.add_argument("--local-only", default=None, metavar="FOLDER", help=argparse.SUPPRESS)
    parser.add_argument("--barrier", default=None, metavar="FOLDER", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.local_only:  # the pinned baseline's child process: print its figures as one JSON line
        import json

        os.environ.update(ONE_THREAD)
        categories = ["laptop", "microwave"]
        _record(args.local_only, categories, max(1, args.episodes // 2), args.fps)
        warm_renderer()
        if args.barrier:
            _wait_barrier(Path(args.barrier))
        seconds, frame_views = _render_label(args.local_only, args, None)
        print(json.dumps({"seconds": seconds, "frame_views": frame_views}))
        return
    os.environ.update(ONE_THREAD)
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # before Ray is first imported (it reads it then)
    sys.path.insert(0, str(REPO / "tests"))
    import cv2
    from scale_fixtures import BUCKET, seaweedfs

    cv2.setNumThreads(1)
    token = secrets.token_hex(32)  # one for every head: a driver process keeps the first token it read
    categories = ["laptop", "microwave"]
    instances = max(1, args.episodes // len(categories))
    rows: list[tuple[str, str]] = []
    tmp = Path(tempfile.mkdtemp(prefix="scale-bench-"))
    try:
        with seaweedfs(tmp) as s3:
            os.environ.update(s3.env)
            _, first = warm_renderer()  # every configuration is timed with its renderers started
            rows.append(("renderer start-up + first frame, once per process", f"{first:.1f} s (not timed below)"))
            efficiencies: dict[str, list[float]] = {}
            for rnd in range(args.rounds):
                tag = f"round {rnd + 1}: " if args.rounds > 1 else ""
                per_episode = _round(args, tmp / f"round{rnd}", s3, token, categories, instances, rows, tag,
                                     efficiencies, noop=rnd == args.rounds - 1)
            if args.rounds > 1:
                for name, values in efficiencies.items():
                    rows.append((f"median over {args.rounds} rounds: {name}",
                                 f"efficiency {statistics.median(values):.2f} (rounds: "
                                 + ", ".join(f"{v:.2f}" for v in values) + ")"))
            if args.forks:
                rows += _fork_rows(tmp, args.forks, BUCKET)
            rows.append(("per-episode render + label, local, 1 core", f"{per_episode:.1f} s at these settings"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    width = max(len(k) for k, _ in rows)
    print(f"scale_bench: {args.episodes} episodes x {args.views} views at {args.width}x{args.height}, D415 stereo "
          f"{args.stereo_width}, fps {args.fps:g}; load {os.getloadavg()[0]:.2f} at the end")
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")


def _fork_rows(tmp: Path, n: int, bucket: str) -> list[tuple[str, str]]:
    """Merge + commit of n forks out at once (each rebased onto the others' commits), folder and S3."""
    import numpy as np
    import zarr

    from contactart_data.store import Dataset

    rows = []
    for where, url in (("folder", str(tmp / "forks")), ("s3", f"s3://{bucket}/forks")):
        ds = Dataset.create(url, categories=["laptop"])
        sessions = [ds.writable_session() for _ in range(n)]
        forks = [s.fork() for s in sessions]
        for i, f in enumerate(forks):
            g = zarr.open_group(f.store, mode="r+").create_group(f"episodes/e{i:04d}")
            g.create_array("x", shape=(16,), dtype="f4", chunks=(16,))[:] = np.full(16, i, "f4")
        times = []
        for session, fork in zip(sessions, forks, strict=True):
            start = time.perf_counter()
            with ds.write("fork", session=session) as batch:
                batch.merge(fork)
            times.append(time.perf_counter() - start)
        assert len(Dataset.open(url).episode_ids()) == n
        rows.append((f"merge + commit, {n} concurrent forks, {where}",
                     f"median {statistics.median(times) * 1000:.1f} ms, last {times[-1] * 1000:.1f} ms, "
                     f"total {sum(times):.1f} s"))
    return rows


if __name__ == "__main__":
    main()
