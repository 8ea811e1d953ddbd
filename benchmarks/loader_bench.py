"""Point-cloud loader throughput: samples/s with 0, 1 and 2 DataLoader workers against the raw ceiling (reading
and decoding the same label-set chunks in one process with no per-sample Python work), and their ratio.

    .venv/bin/python benchmarks/loader_bench.py [--store PATH] [--instances 3] [--views 2] [--points 1024]

Without --store it builds one in a temporary folder through the real record -> render -> label path.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path


def build_store(path: Path, instances: int, views: int, points: int) -> None:
    """laptop and drawer x `instances`, `views` views at 160x120, point clouds from stereo depth."""
    from contactart_data.label import LabelOptions, label_contacts
    from contactart_data.record.stage import RecordOptions, record_dataset
    from contactart_data.render.stage import RenderOptions, render_dataset

    for category in ("laptop", "drawer"):
        record_dataset(path, category, RecordOptions(episodes_per_instance=1, fps=5.0), instances=list(range(instances)), progress=False)
    render_dataset(path, RenderOptions(views=views, width=160, height=120, stereo_width=424), progress=False)
    label_contacts(path, LabelOptions(points=points, depth="stereo"), progress=False)


def raw_ceiling(path: str, points: int) -> tuple[int, float]:
    """(samples, seconds) to read and decode every label-set array the loader reads, once, in this process."""
    from contactart_data.loaders.datasets import PC_ARRAYS
    from contactart_data.loaders.index import set_name
    from contactart_data.store import Dataset

    ds = Dataset.open(path)
    sets = []
    for eid in ds.episode_ids():
        ep = ds.episode(eid)
        for v in ep.view_ids():
            sets.append((ep, f"labels/{set_name('stereo', points, 0.005, v)}"))
    for ep, name in sets:  # open the handles first: the loader keeps them too
        for a in PC_ARRAYS:
            ep.array(f"{name}/{a}")
    n = 0
    start = time.perf_counter()
    for ep, name in sets:
        arrays = {a: ep.array(f"{name}/{a}")[...] for a in PC_ARRAYS}
        n += len(arrays["points"])
    return n, time.perf_counter() - start


def loader_rate(path: str, points: int, workers: int, batch: int, epochs: int) -> dict[str, float]:
    """Cold first epoch (worker start and reads included) and warm later epochs, samples/s."""
    import torch

    from contactart_data import PointCloudDataset

    ds = PointCloudDataset(path, split="all", points=points)
    loader = ds.dataloader(num_workers=workers, batch_size=batch, shuffle=True,
                           generator=torch.Generator().manual_seed(0), persistent_workers=workers > 0)
    times = []
    for _ in range(epochs):
        start = time.perf_counter()
        first = None
        for _b in loader:
            first = first or time.perf_counter()
        end = time.perf_counter()
        times.append((end - start, first - start))
    n = len(ds)
    warm = sum(t for t, _ in times[1:]) / max(1, len(times) - 1)
    return {"samples": n, "cold": n / times[0][0], "first_batch_s": times[0][1], "warm": n / warm, "context": loader.multiprocessing_context.get_start_method() if workers else "-"}


def main() -> None:
    """Run the benchmark and print a markdown table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store")
    ap.add_argument("--instances", type=int, default=3)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--epochs", type=int, default=4)
    args = ap.parse_args()
    tmp = None
    path = args.store
    if path is None:
        tmp = tempfile.TemporaryDirectory(prefix="contactart-loader-bench-")
        path = str(Path(tmp.name) / "ds")
        t = time.perf_counter()
        # The store is built in a subprocess, so that this process never runs icechunk before forking workers.
        import subprocess
        import sys

        subprocess.run([sys.executable, __file__, "--build-only", path, str(args.instances), str(args.views),
                        str(args.points)], check=True)
        print(f"built {path} in {time.perf_counter() - t:.0f} s")
    # Loaders first (they fork from a process that has not used icechunk), the raw ceiling last.
    # Workers first, while this process has not run icechunk (so dataloader() forks); 0 workers then reads here.
    rows = {w: loader_rate(path, args.points, w, args.batch, args.epochs) for w in (2, 1, 0)}
    n, seconds = raw_ceiling(path, args.points)
    ceiling = n / seconds
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
          f"{n} samples of {args.points} points, batch {args.batch}, {args.epochs} epochs")
    print(f"raw ceiling (read + decode every label-set chunk once, 1 process): {ceiling:.0f} samples/s")
    print("| workers | start | first batch s | cold epoch samples/s (reads included) | cold / ceiling "
          "| warm epoch samples/s (sets cached) |")
    print("|---|---|---|---|---|---|")
    for w in sorted(rows):
        r = rows[w]
        print(f"| {w} | {r['context']} | {r['first_batch_s']:.2f} | {r['cold']:.0f} | {r['cold'] / ceiling:.2f} | "
              f"{r['warm']:.0f} |")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "--build-only":
        build_store(Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
    else:
        main()
