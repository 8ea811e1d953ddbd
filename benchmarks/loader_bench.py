"""Point-cloud loader throughput: samples/s of cold (first) and warm passes with 0, 1 and 2 DataLoader workers,
in order, uniformly shuffled and block-shuffled (`BlockShuffleSampler`), against the raw ceiling measured in
the same run: Blosc-decoding the same stored chunk bytes (fetched beforehand) into arrays, in one process, with
no zarr or icechunk in the timed loop.

    .venv/bin/python benchmarks/loader_bench.py [--store PATH [--split train]] [--instances 2] [--layout set|frame]
        [--repeats 3] [--epochs 3] [--window 16] [--cache-sets N] [--shuffled-batches 40] [--workers 0,1,2]

Without --store it builds one in a temporary folder through the real record -> render -> label path, shaped
like a train5 set (recipes/train5.yaml): all five categories, 2 scripted episodes per instance at 5 fps, 2 views
at 320x240, D415 stereo at 424 wide, 1024-point clouds from clean and stereo depth. `--layout frame` builds it
with the per-frame point-cloud layout of earlier versions (for before/after figures; reading is unchanged).

Every measurement runs in a fresh subprocess, so "cold" means empty process caches (worker start, store open
and every label-set read included; the index is read before the clock starts) while the OS page cache holds
the store's files, as it would on a second run of a training script. Figures are medians over --repeats (warm:
over every warm pass). A uniformly shuffled pass over many more sets than the caches hold decodes a set for
nearly every sample, so those passes stop after --shuffled-batches batches. "set reads" replays each order
through per-worker LRUs of `cache_sets` sets: whole-set decodes of the cold pass and of the warm ones.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ORDERS = ("in-order", "shuffled", "blocks")
CATEGORIES = ("laptop", "drawer", "safe", "microwave", "trashcan")


def build_store(path: Path, instances: int, points: int, layout: str) -> None:
    """All five categories x `instances` x 2 episodes at 5 fps, 2 views at 320x240 with D415 stereo at 424,
    point clouds from clean and stereo depth; `layout="frame"` writes the point-cloud sets one frame a chunk."""
    from contactart_data.label import LabelOptions, label_contacts
    from contactart_data.record.stage import RecordOptions, record_dataset
    from contactart_data.render.stage import RenderOptions, render_dataset
    from contactart_data.store import dataset as store

    if layout == "frame":  # the layout of stores written before per-set chunking
        set_layout = store.chunk_layout
        store.chunk_layout = lambda shape, per_frame=False, per_set=False: set_layout(shape, per_frame or per_set)
    for category in CATEGORIES:
        record_dataset(path, category, RecordOptions(episodes_per_instance=2, fps=5.0),
                       instances=list(range(instances)), progress=False)
    render_dataset(path, RenderOptions(views=2, width=320, height=240, stereo_width=424), progress=False)
    label_contacts(path, LabelOptions(points=points, depth="both"), progress=False)


def _label_sets(path: str, points: int, split: str) -> list[tuple[str, str]]:
    """(episode id, label-set path) of every stereo point-cloud set the loader reads, in its order."""
    from contactart_data import PointCloudDataset

    ds = PointCloudDataset(path, split=split, points=points)
    return [(ds.index.episodes[k].episode_id, f"labels/{ds.index.label_sets[(k, str(v))]}")
            for k, v in dict.fromkeys((int(k), int(v)) for k, v, _ in ds.samples)]


def _stored_chunks(arr) -> tuple[tuple, list[tuple[int, bytes]]]:
    """The stored objects of a zarr array chunked along axis 0 only: ((dtype, shape, chunk, inner chunks
    per object, checksum bytes per chunk), [(first frame, bytes)]), fetched through the array's own store.
    Bytes + Blosc, optionally followed by a CRC32C checksum (its 4 trailing bytes are dropped, not checked)."""
    import numpy as np
    from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    codecs = arr.metadata.codecs
    outer = arr.shards or arr.chunks
    inner = arr.chunks
    if isinstance(codecs[0], ShardingCodec):
        codecs = codecs[0].codecs
    trailer = 4 if codecs and isinstance(codecs[-1], Crc32cCodec) else 0
    codecs = codecs[:-1] if trailer else codecs
    if (len(codecs) != 2 or not isinstance(codecs[0], BytesCodec) or not isinstance(codecs[1], BloscCodec)
            or tuple(outer[1:]) != tuple(arr.shape[1:])):
        raise SystemExit(f"{arr.path}: layout not handled by the raw ceiling ({arr.metadata.codecs})")
    if not arr.ndim or not arr.shape[0]:
        raise SystemExit(f"{arr.path}: empty or 0-d arrays are not handled by the raw ceiling")
    starts = list(range(0, arr.shape[0], outer[0]))
    keys = [(f"{arr.path}/{arr.metadata.encode_chunk_key((s // outer[0],) + (0,) * (arr.ndim - 1))}", None)
            for s in starts]
    blobs = sync(arr.store_path.store.get_partial_values(default_buffer_prototype(), keys))
    meta = (np.dtype(arr.dtype), tuple(arr.shape), tuple(inner), outer[0] // inner[0] if arr.shards else 0, trailer)
    return meta, [(s, b.to_bytes()) for s, b in zip(starts, blobs, strict=True)]


def _decode(meta: tuple, objects: list[tuple[int, bytes]]):
    """Blosc-decode stored objects into one array (sharded objects: inner chunks via the shard index)."""
    import numcodecs.blosc
    import numpy as np

    dtype, shape, chunk, per_shard, trailer = meta
    out = np.empty(shape, dtype)
    for start, blob in objects:
        if not per_shard:
            out[start:start + chunk[0]] = np.frombuffer(numcodecs.blosc.decompress(blob[:len(blob) - trailer]),
                                                        dtype).reshape(chunk)[: shape[0] - start]
            continue
        index = np.frombuffer(blob, "<u8", count=2 * per_shard, offset=len(blob) - 16 * per_shard - 4)
        for i in range(per_shard):
            off, size = int(index[2 * i]), int(index[2 * i + 1])
            t = start + i * chunk[0]
            if t < shape[0] and off != 2**64 - 1:
                out[t:t + chunk[0]] = np.frombuffer(numcodecs.blosc.decompress(blob[off:off + size - trailer]),
                                                    dtype).reshape(chunk)
    return out


def ceiling_child(path: str, points: int, repeats: int, split: str = "all") -> dict:
    """Fetch the stored bytes of every array the loader reads from every set, check that decoding them gives
    zarr's values, then time decoding alone (`repeats` times)."""
    import numcodecs.blosc
    import numpy as np

    from contactart_data.loaders.datasets import PC_ARRAYS
    from contactart_data.store import Dataset

    ds = Dataset.open(path)
    numcodecs.blosc.set_nthreads(1)  # as the store configures it
    stored, samples, nbytes, objects = [], 0, 0, 0
    sets = _label_sets(path, points, split)
    for eid, name in sets:
        ep = ds.episode(eid)
        entry = []
        for a in PC_ARRAYS:
            arr = ep.array(f"{name}/{a}")
            meta, objs = _stored_chunks(arr)
            if not np.array_equal(_decode(meta, objs), arr[...]):
                raise SystemExit(f"raw decode of {eid}/{name}/{a} differs from zarr's")
            entry.append((meta, objs))
            nbytes += sum(len(b) for _, b in objs)
            objects += len(objs)
        samples += ep.array(f"{name}/points").shape[0]
        stored.append(entry)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for entry in stored:
            for meta, objs in entry:
                _decode(meta, objs)
        times.append(time.perf_counter() - start)
    chunks = ds.episode(sets[0][0]).array(f"{sets[0][1]}/points").chunks
    return {"samples": samples, "sets": len(stored), "arrays": len(PC_ARRAYS), "objects": objects,
            "mb": nbytes / 1e6, "points_chunks": list(chunks), "seconds": times}


def loader_child(path: str, points: int, workers: int, order: str, batch: int, epochs: int, window: int,
                 split: str = "all", max_batches: int = 0, cache_sets: int = 0, cache_dir: str | None = None) -> dict:
    """One DataLoader, `epochs` passes: the first cold (worker start and all reads), the others warm; each pass
    stops after `max_batches` batches when that is > 0; `cache_sets` > 0 overrides the dataset's default;
    `cache_dir`: the on-disk set cache (loaders/setcache.py)."""
    import torch

    from contactart_data import PointCloudDataset
    from contactart_data.loaders.sampler import BlockShuffleSampler

    ds = PointCloudDataset(path, split=split, points=points, cache_dir=cache_dir,
                           **({"cache_sets": cache_sets} if cache_sets else {}))
    kw: dict = {"shuffle": False}
    sampler = None
    if order == "shuffled":
        kw = {"shuffle": True, "generator": torch.Generator().manual_seed(0)}
    elif order == "blocks":
        sampler = BlockShuffleSampler.from_dataset(ds, batch_size=batch, num_workers=workers, window=window, seed=0)
        kw = {"sampler": sampler}
    loader = ds.dataloader(num_workers=workers, batch_size=batch, persistent_workers=workers > 0, **kw)
    passes, first = [], None
    for epoch in range(epochs):
        if sampler is not None:
            sampler.set_epoch(epoch)
        seen, start = 0, time.perf_counter()
        for i, b in enumerate(loader):
            if first is None:
                first = time.perf_counter() - start
            seen += len(b["index"])
            if i + 1 == max_batches:
                break
        passes.append((seen, time.perf_counter() - start))
        if seen != (min(len(ds), max_batches * batch) if max_batches else len(ds)):
            raise SystemExit(f"saw {seen} samples in a pass over {len(ds)}")
    ctx = loader.multiprocessing_context.get_start_method() if workers else "-"
    sets = [(int(k), int(v)) for k, v, _ in ds.samples]
    return {"samples": len(ds), "passes": passes, "first_batch_s": first, "context": ctx,
            "cache_sets": ds.cache_sets, "set_reads": set_reads(ds, sampler, sets, workers, batch, epochs, kw.get("shuffle", False),
                                   max_batches)}


def set_reads(ds, sampler, sets: list, workers: int, batch: int, epochs: int, shuffled: bool,
              max_batches: int = 0) -> list[int]:
    """Whole-set decodes per epoch, all workers together, simulated: the loader's order through per-worker LRUs
    of `ds.cache_sets` sets (batch i goes to worker i % workers; the uniform shuffle by an equivalent draw)."""
    from collections import OrderedDict

    import torch

    gen = torch.Generator().manual_seed(0)
    caches = [OrderedDict() for _ in range(max(1, workers))]
    out = []
    for epoch in range(epochs):
        if sampler is not None:
            sampler.set_epoch(epoch)
            order = list(sampler)
        elif shuffled:
            order = torch.randperm(len(sets), generator=gen).tolist()
        else:
            order = list(range(len(sets)))
        reads = 0
        for i in range(0, min(len(order), max_batches * batch) if max_batches else len(order), batch):
            cache = caches[(i // batch) % len(caches)]
            for j in order[i:i + batch]:
                key = sets[j]
                if key in cache:
                    cache.move_to_end(key)
                    continue
                reads += 1
                cache[key] = True
                while len(cache) > ds.cache_sets:
                    cache.popitem(last=False)
        out.append(reads)
    return out


def runs_cache(runs: dict) -> int:
    """The cache_sets the loaders ran with."""
    return next(iter(runs.values()))[0]["cache_sets"]


def _child(kind: str, **kw) -> dict:
    """Run a measurement in a fresh interpreter (so workers fork from a process that never ran icechunk)."""
    res = subprocess.run([sys.executable, __file__, "--child", kind, json.dumps(kw)], capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{kind} measurement {kw} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    """Run the benchmark and print markdown tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", help="an existing store (default: build one in a temporary folder)")
    ap.add_argument("--instances", type=int, default=2, help="instances per category of the built store")
    ap.add_argument("--layout", choices=("set", "frame"), default="set", help="point-cloud layout of the built store")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--split", default="all", help="the loader's split (train for a training pass)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--epochs", type=int, default=3, help="passes per loader: 1 cold, then warm")
    ap.add_argument("--window", type=int, default=16, help="BlockShuffleSampler window (sets)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache-sets", type=int, default=0, help="the datasets' cache_sets (0: their default)")
    ap.add_argument("--shuffled-batches", type=int, default=40,
                    help="uniformly shuffled passes stop after this many batches (0: whole passes)")
    ap.add_argument("--workers", default="0,1,2")
    ap.add_argument("--set-cache", action="store_true",
                    help="also measure the on-disk set cache: a first pass that writes it (emptied before), then "
                         "a fresh process that reads it")
    ap.add_argument("--orders", default=",".join(ORDERS))
    args = ap.parse_args()
    tmp = None
    path = args.store
    if path is None:
        tmp = tempfile.TemporaryDirectory(prefix="contactart-loader-bench-")
        path = str(Path(tmp.name) / "ds")
        t = time.perf_counter()
        _child("build", path=path, instances=args.instances, points=args.points, layout=args.layout)
        print(f"built {path} ({args.layout} layout) in {time.perf_counter() - t:.0f} s")
    workers = [int(w) for w in args.workers.split(",")]
    orders = [o for o in args.orders.split(",") if o]
    ceilings: list[float] = []
    sources = ("store", "cache-write", "cache-read") if args.set_cache else ("store",)
    runs: dict[tuple[int, str, str], list[dict]] = {(w, o, src): [] for w in workers for o in orders for src in sources}
    cache_dir = tempfile.mkdtemp(prefix="contactart-set-cache-")
    load = [os.getloadavg()[0]]
    for r in range(args.repeats):
        c = _child("ceiling", path=path, points=args.points, repeats=3, split=args.split)
        ceilings.append(c["samples"] / statistics.median(c["seconds"]))
        combos = [(w, o) for w in workers for o in orders]
        for w, o in combos[r % len(combos):] + combos[: r % len(combos)]:  # rotate the order across repeats
            for src in sources:  # cache-write empties the cache first; cache-read reads what it wrote
                if src == "cache-write":
                    shutil.rmtree(cache_dir, ignore_errors=True)
                runs[(w, o, src)].append(_child(
                    "loader", path=path, points=args.points, workers=w, order=o, batch=args.batch, epochs=args.epochs,
                    window=args.window, split=args.split, max_batches=args.shuffled_batches if o == "shuffled" else 0,
                    cache_sets=args.cache_sets, cache_dir=None if src == "store" else cache_dir))
        load.append(os.getloadavg()[0])
    cache_mb = sum(f.stat().st_size for f in Path(cache_dir).rglob("*") if f.is_file()) / 1e6
    shutil.rmtree(cache_dir, ignore_errors=True)
    ceiling = statistics.median(ceilings)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load (1 min) "
          f"{min(load):.1f}-{max(load):.1f}; store {path}, split {args.split}")
    print(f"{c['sets']} sets ({c['arrays']} arrays each, points chunks {c['points_chunks']}), {c['samples']} samples, "
          f"{c['objects'] / c['sets']:.0f} stored objects/set, {c['mb']:.1f} MB compressed; batch {args.batch}, "
          f"{args.epochs} passes, window {args.window}, cache_sets {runs_cache(runs)}, medians of {args.repeats}")
    print(f"raw ceiling (Blosc decode of the fetched bytes, 1 process): {ceiling:.0f} samples/s "
          f"(runs {', '.join(f'{x:.0f}' for x in ceilings)})")
    if args.set_cache:
        print(f"set cache after the last run: {cache_mb:.1f} MB on disk")
    print("| order | workers | source | start | first batch s | cold samples/s | cold / ceiling | warm samples/s "
          "| warm / ceiling | set reads cold / warm |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (w, o, src), rs in runs.items():
        cold = statistics.median(n / s for x in rs for n, s in x["passes"][:1])
        warm = statistics.median(n / s for x in rs for n, s in x["passes"][1:]) if args.epochs > 1 else float("nan")
        first = statistics.median(x["first_batch_s"] for x in rs)
        reads = rs[0]["set_reads"]
        label = f"{o} (first {args.shuffled_batches} batches)" if o == "shuffled" and args.shuffled_batches else o
        print(f"| {label} | {w} | {src} | {rs[0]['context']} | {first:.2f} | {cold:.0f} | {cold / ceiling:.2f} | {warm:.0f} | "
              f"{warm / ceiling:.2f} | {reads[0]} / {'-'.join(str(x) for x in sorted(set(reads[1:])))} |")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        kind, kw = sys.argv[2], json.loads(sys.argv[3])
        if kind == "build":
            build_store(Path(kw["path"]), kw["instances"], kw["points"], kw["layout"])
            print("{}")
        else:
            print(json.dumps((ceiling_child if kind == "ceiling" else loader_child)(**kw)))
    else:
        main()
