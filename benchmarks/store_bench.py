"""Store benchmark: write MB/s and random-access read samples/s, next to raw disk and raw chunk decoding.

Run: .venv/bin/python benchmarks/store_bench.py [--frames 12] [--views 8] [--repeats 3] [--dir /tmp]
                                               [--checksums-only]
Prints a table of medians over --repeats runs; each store figure comes with its same-run baseline and ratio.
First the cost of the per-chunk CRC32C checksums: the same data written and read with and without them.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset

from contactart_data.loaders import shm
from contactart_data.store import Dataset, read_frames_batch
from contactart_data.store.synthetic import synthetic_episode

W, H = 640, 480
BATCH = 8  # samples a batch read (`read_frames_batch`), as a FrameDataset DataLoader with batch_size 8


def rendered_like_view(seed: int, n_frames: int) -> tuple[dict, dict]:
    """Images with the statistics of renders: flat regions, edges, mild sensor noise (not white noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb = np.empty((n_frames, H, W, 3), np.uint8)
    depth = np.empty((n_frames, H, W), np.float32)
    seg = np.zeros((n_frames, H, W), np.int16)
    for t in range(n_frames):
        base = np.stack([(xx * 0.2 + t) % 256, (yy * 0.3) % 256, np.full_like(xx, 90)], -1).astype(np.float32)
        d = (1.2 + 0.0004 * yy).astype(np.float32)
        for k in range(1, 5):
            x0, y0 = rng.integers(0, W - 160), rng.integers(0, H - 120)
            w, h = rng.integers(60, 160), rng.integers(40, 120)
            mask = (xx >= x0) & (xx < x0 + w) & (yy >= y0) & (yy < y0 + h)
            base[mask] = rng.integers(0, 255, 3)
            d[mask] = rng.uniform(0.5, 1.0) + 0.0003 * xx[mask]
            seg[t][mask] = k
        rgb[t] = np.clip(base + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8)
        depth[t] = d
    f = 0.9 * W
    attrs = {
        "intrinsics": [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]],
        "extrinsics": np.eye(4).tolist(),
        "width": W,
        "height": H,
        "near": 0.05,
        "far": 10.0,
        "sensor": {"model": "benchmark"},
    }
    return attrs, {"rgb": rgb, "depth": depth, "segmentation": seg}


def raw_disk(folder: Path, mbytes: int = 256) -> tuple[float, float]:
    """Sequential write (with fsync) and cold read MB/s of one file, page cache dropped for the file."""
    path = folder / "raw.bin"
    block = np.random.default_rng(0).integers(0, 256, 8 << 20, dtype=np.uint8).tobytes()
    t = time.perf_counter()
    with open(path, "wb") as fh:
        for _ in range(mbytes // 8):
            fh.write(block)
        fh.flush()
        os.fsync(fh.fileno())
    write = mbytes / (time.perf_counter() - t)
    fd = os.open(path, os.O_RDONLY)
    os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    t = time.perf_counter()
    while os.read(fd, 8 << 20):
        pass
    read = mbytes / (time.perf_counter() - t)
    os.close(fd)
    path.unlink()
    return write, read


class FrameViews(TorchDataset):
    """One sample = rgb + depth + segmentation of one (view, frame); the store opens lazily per worker.

    reader "zarr": the zarr array handles (`arr[t]`, as before 2026-12-21); "frames": `EpisodeReader.read_frames`
    (one byte-range request per array, all three in one call, decoded without zarr: store/shards.py); "batch":
    `__getitems__` reads a batch's samples with `read_frames_batch` (every range of the batch in one call, as
    `FrameDataset` reads a batch)."""

    def __init__(self, path: str, episode: str, views: list[str], n_frames: int, reader: str = "zarr"):
        self.path, self.episode, self.reader = path, episode, reader
        self.index = [(v, t) for v in views for t in range(n_frames)]
        self._arrays = None
        self._ep = None

    def __len__(self) -> int:
        return len(self.index)

    def _open(self):
        ep = Dataset.open(self.path).episode(self.episode)
        self._ep = ep
        return {(v, k): ep.array(f"views/{v}/{k}") for v, _ in self.index for k in ("rgb", "depth", "segmentation")}

    def _read(self, indices: list[int]):
        """The samples at `indices` through `read_frames_batch` (one sample: what `read_frames` does). Here: a
        list of samples. In a worker: the images of all of them decoded into one buffer born in shared memory, so
        they cross to the main process as one segment and no copy (torch would copy each tensor into its own)."""
        if self._arrays is None:
            self._arrays = self._open()
        keys = ("rgb", "depth", "segmentation")
        reads = [(self._ep, [f"views/{self.index[i][0]}/{k}" for k in keys], self.index[i][1]) for i in indices]
        if torch.utils.data.get_worker_info() is None:
            return [{k: torch.from_numpy(a) for k, a in zip(keys, got.values(), strict=True)}
                    for got in read_frames_batch(reads)]
        arrays = [self._arrays[(self.index[indices[0]][0], k)] for k in keys]
        sizes = [int(np.prod(a.shape[1:])) * a.dtype.itemsize for a in arrays]
        slot = shm.take(sum(sizes) * len(indices)) if self.reader == "slots" else None
        if slot is not None:  # a reused shared-memory slot (loaders/shm.py), handed back by the consumer
            buf = slot[1]
        else:
            buf = torch.empty(0, dtype=torch.uint8)
            buf = buf.new(buf._typed_storage()._new_shared(sum(sizes) * len(indices))).numpy()
        flat, at, withs = buf, 0, []
        for ep, names, t in reads:
            out = {}
            for name, a, n in zip(names, arrays, sizes, strict=True):
                out[name] = flat[at:at + n].view(a.dtype).reshape(a.shape[1:])
                at += n
            withs.append((ep, names, t, out))
        read_frames_batch(withs)
        return {"packed": torch.from_numpy(buf) if slot is None else slot[0], "samples": len(indices),
                "layout": [(k, str(a.dtype), a.shape[1:]) for k, a in zip(keys, arrays, strict=True)]}

    def __getitem__(self, i: int):
        if self.reader == "frames":
            got = self._read([i])
            return got[0] if isinstance(got, list) else got
        if self._arrays is None:
            self._arrays = self._open()
        v, t = self.index[i]
        return {k: torch.from_numpy(self._arrays[(v, k)][t]) for k in ("rgb", "depth", "segmentation")}

    def __getitems__(self, indices: list[int]):
        return self._read(indices) if self.reader in ("batch", "slots") else [self[i] for i in indices]


def unpack_sample(sample: dict | list) -> list[dict]:
    """The samples of a FrameViews worker's sample or batch, viewed out of its one shared buffer (no copy); from
    a shared-memory slot, viewed out of a lease of it, the slot handed back when the views are gone (as the
    loaders do, `PackedBatch.unpack`)."""
    if isinstance(sample, list):
        return sample
    if "packed" not in sample:
        return [sample]
    ref = sample["packed"] if isinstance(sample["packed"], shm.SlotRef) else None
    flat = shm.lease(ref) if ref is not None else sample["packed"].numpy()
    samples, at = [], 0
    for _ in range(sample.get("samples", 1)):
        out = {}
        for k, dtype, shape in sample["layout"]:
            n = int(np.prod(shape)) * np.dtype(dtype).itemsize
            x = flat[at:at + n].view(dtype).reshape(shape)
            out[k] = torch.from_numpy(x)
            at += n
        samples.append(out)
    return samples


def _identity(batch):
    return batch


def read_rate(ds: FrameViews, workers: int, order: list[int], batch: int | None = None) -> float:
    """Samples/s over `order`, one sample at a time (batch None) or `batch` samples a `__getitems__` call."""
    if workers == 0:
        ds._arrays = None
        ds[order[0]]  # open the store outside the timing, as workers do at start-up
        t = time.perf_counter()
        if batch is None:
            for i in order:
                ds[i]
        else:
            for at in range(0, len(order), batch):
                ds.__getitems__(order[at:at + batch])
        return len(order) / (time.perf_counter() - t)
    loader = DataLoader(
        ds,
        batch_size=batch,
        sampler=order,
        num_workers=workers,
        multiprocessing_context="spawn",
        prefetch_factor=4,
        persistent_workers=False,
        collate_fn=_identity if batch is not None else None,
    )
    it = iter(loader)
    for _ in range(min(workers * 2, len(loader) - 1)):  # exclude worker start-up (spawn + imports + store open)
        next(it)
    t = last = time.perf_counter()
    n = 0
    for sample in it:
        n += len(unpack_sample(sample))
        last = time.perf_counter()
    # up to the last sample: the iterator's end also shuts its workers down (0.1-0.5 s here, as much as the
    # reads themselves on this store), which is no more a read than their start-up
    return n / (last - t)


def raw_chunk_rate(path: Path, ds: Dataset, episode: str, views: list[str], order: list[tuple[str, int]]) -> float:
    """Read and decode the same chunks with zarr's codecs but no zarr/icechunk machinery: the decode ceiling."""
    from numcodecs import Blosc

    from contactart_data.store.dataset import BLOSC_LEVEL, blosc_shuffle

    shuffles = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}
    ep = ds.episode(episode)
    blobs = []
    for v, t in order:
        for k in ("rgb", "depth", "segmentation"):
            arr = ep.array(f"views/{v}/{k}")
            raw = arr[t]
            codec = Blosc(cname="zstd", clevel=BLOSC_LEVEL, shuffle=shuffles[blosc_shuffle(raw.dtype)])
            blobs.append((codec.encode(raw), raw.dtype, raw.shape))
    codec = Blosc(cname="zstd", clevel=BLOSC_LEVEL)  # decoding reads the shuffle mode from the blob header
    t0 = time.perf_counter()
    for blob, dtype, shape in blobs:
        np.frombuffer(codec.decode(blob), dtype=dtype).reshape(shape)
    return len(order) / (time.perf_counter() - t0)


def unsharded_variant(folder: Path, views: list[tuple[dict, dict]], n_frames: int, order) -> tuple[int, float]:
    """The same images without the sharding codec (one file per frame chunk): files and 0-worker reads."""
    import icechunk
    import zarr

    from contactart_data.store.dataset import compressor

    path = folder / "unsharded"
    repo = icechunk.Repository.create(icechunk.local_filesystem_storage(str(path)))
    session = repo.writable_session("main")
    root = zarr.open_group(session.store, mode="w")
    for v, (_, arrays) in enumerate(views):
        for k, a in arrays.items():
            out = root.create_array(f"{v}/{k}", shape=a.shape, dtype=a.dtype, chunks=(1, *a.shape[1:]),
                                    compressors=[compressor(a.dtype)])
            out[...] = a
    session.commit("unsharded")
    files = count_files(path)
    root = zarr.open_group(repo.readonly_session(branch="main").store, mode="r")
    handles = {(str(v), k): root[f"{v}/{k}"] for v in range(len(views)) for k in ("rgb", "depth", "segmentation")}
    t = time.perf_counter()
    for v, frame in order:
        for k in ("rgb", "depth", "segmentation"):
            handles[(v, k)][frame]
    rate = len(order) / (time.perf_counter() - t)
    shutil.rmtree(path)
    return files, rate


def checksum_cost(folder: Path, n_frames: int, n_views: int, seed: int, passes: int = 5) -> dict:
    """The same episode and views written with the store's codecs (Blosc + CRC32C per chunk) and without the
    CRC32C (Blosc only, as before 2026-12-15), in the same run: write throughput, and random full frame-view
    reads (rgb + depth + segmentation) through EpisodeReader.read, 0 workers, the same order in both stores.
    Read passes alternate between the stores (the first pass of a process reads slower), median of `passes`."""
    import contactart_data.store.dataset as store_dataset

    views = [rendered_like_view(seed * 100 + v, n_frames) for v in range(n_views)]
    raw_bytes = sum(a.nbytes for _, arrays in views for a in arrays.values())
    attrs, arrays = synthetic_episode(seed, n_frames=n_frames)
    order = [(str(v), t) for v in range(n_views) for t in range(n_frames)]
    order = [order[i] for i in np.random.default_rng(seed).permutation(len(order))]
    with_crc = store_dataset.compressors
    out, readers = {}, {}
    for label, codecs in (("crc", with_crc), ("plain", lambda dtype: [store_dataset.compressor(dtype)])):
        store_dataset.compressors = codecs
        try:
            path = folder / f"checksum-{label}-{seed}"
            ds = Dataset.create(path, categories=["laptop"])
            t = time.perf_counter()
            with ds.write("bench") as batch:
                batch.add_episode("ep0", attrs, arrays)
                for v, (vattrs, varrays) in enumerate(views):
                    batch.add_view("ep0", str(v), vattrs, varrays)
            out[f"{label}_write_MBps"] = raw_bytes / 1e6 / (time.perf_counter() - t)
        finally:
            store_dataset.compressors = with_crc
        readers[label] = Dataset.open(path).episode("ep0")
        for v in range(n_views):  # open every array outside the timing
            for k in ("rgb", "depth", "segmentation"):
                readers[label].read(f"views/{v}/{k}", 0)
    rates: dict[str, list[float]] = {"crc": [], "plain": []}
    for k in range(passes):
        for label in (("crc", "plain") if k % 2 == 0 else ("plain", "crc")):
            ep = readers[label]
            t = time.perf_counter()
            for v, frame in order:
                for key in ("rgb", "depth", "segmentation"):
                    ep.read(f"views/{v}/{key}", frame)
            rates[label].append(len(order) / (time.perf_counter() - t))
    for label in rates:
        out[f"{label}_read"] = statistics.median(rates[label])
        shutil.rmtree(folder / f"checksum-{label}-{seed}")
    return out


def count_files(path: Path) -> int:
    return sum(1 for f in path.rglob("*") if f.is_file())


def one_run(folder: Path, n_frames: int, n_views: int, seed: int) -> dict:
    path = folder / f"ds{seed}"
    ds = Dataset.create(path, categories=["laptop"])
    views = [rendered_like_view(seed * 100 + v, n_frames) for v in range(n_views)]
    raw_bytes = sum(a.nbytes for _, arrays in views for a in arrays.values())
    attrs, arrays = synthetic_episode(seed, n_frames=n_frames)
    t = time.perf_counter()
    with ds.write("bench") as batch:
        batch.add_episode("ep0", attrs, arrays)
        for v, (vattrs, varrays) in enumerate(views):
            batch.add_view("ep0", str(v), vattrs, varrays)
    write_s = time.perf_counter() - t
    stored = sum(f.stat().st_size for f in (path / "chunks").rglob("*") if f.is_file())
    ds = ds.reopen()
    view_ids = [str(v) for v in range(n_views)]
    rng = np.random.default_rng(seed)
    fv = FrameViews(str(path), "ep0", view_ids, n_frames)
    order = rng.permutation(len(fv)).tolist()
    reads = {w: read_rate(fv, w, order * (1 if w == 0 else 2)) for w in (0, 1, 2)}
    fast = FrameViews(str(path), "ep0", view_ids, n_frames, reader="frames")
    reads.update({f"frames{w}": read_rate(fast, w, order * (1 if w == 0 else 2)) for w in (0, 1, 2)})
    batched = FrameViews(str(path), "ep0", view_ids, n_frames, reader="batch")
    reads.update({f"batch{w}": read_rate(batched, w, order * (1 if w == 0 else 2), batch=BATCH) for w in (0, 1, 2)})
    slots = FrameViews(str(path), "ep0", view_ids, n_frames, reader="slots")
    reads.update({f"slots{w}": read_rate(slots, w, order * 2, batch=BATCH) for w in (1, 2)})
    raw_order = [fv.index[i] for i in order]
    ceiling = raw_chunk_rate(path, ds, "ep0", view_ids, raw_order)
    flat_files, flat_read = unsharded_variant(folder, views, n_frames, raw_order)
    disk_w, disk_r = raw_disk(folder)
    out = {
        "write_MBps": raw_bytes / 1e6 / write_s,
        "compression": raw_bytes / stored,
        "files": count_files(path),
        "read0": reads[0],
        "read1": reads[1],
        "read2": reads[2],
        "frames0": reads["frames0"],
        "frames1": reads["frames1"],
        "frames2": reads["frames2"],
        "batch0": reads["batch0"],
        "batch1": reads["batch1"],
        "batch2": reads["batch2"],
        "slots1": reads["slots1"],
        "slots2": reads["slots2"],
        "ceiling": ceiling,
        "unsharded_files": flat_files,
        "unsharded_read0": flat_read,
        "disk_write_MBps": disk_w,
        "disk_read_MBps": disk_r,
    }
    shutil.rmtree(path)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dir", default=None, help="Folder for the temporary stores (default: system temp).")
    parser.add_argument("--checksums-only", action="store_true",
                        help="Only the checksum cost: the same data with and without per-chunk CRC32C.")
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder = Path(tempfile.mkdtemp(prefix="store_bench_", dir=args.dir))
    try:
        sums = [checksum_cost(folder, args.frames, args.views, seed) for seed in range(args.repeats)]
        runs = [] if args.checksums_only else [one_run(folder, args.frames, args.views, seed)
                                               for seed in range(args.repeats)]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    cs = {k: statistics.median(r[k] for r in sums) for k in sums[0]}
    print(f"store_bench checksums  {time.strftime('%Y-%m-%d')}  {platform.node()}  {os.cpu_count()} cpus  "
          f"{args.views} views x {args.frames} frames, median of {args.repeats} runs")
    print(f"{'figure':44s} {'CRC32C':>10s} {'without':>10s} {'ratio':>7s}")
    print(f"{'write MB/s (raw bytes in / s)':44s} {cs['crc_write_MBps']:10.1f} {cs['plain_write_MBps']:10.1f} "
          f"{cs['crc_write_MBps'] / cs['plain_write_MBps']:7.2f}")
    print(f"{'read frame-views/s, 0 workers (EpisodeReader)':44s} {cs['crc_read']:10.1f} {cs['plain_read']:10.1f} "
          f"{cs['crc_read'] / cs['plain_read']:7.2f}")
    print("checksum runs:", [{k: round(v, 1) for k, v in r.items()} for r in sums])
    if args.checksums_only:
        return
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(f"store_bench  {time.strftime('%Y-%m-%d')}  {platform.node()}  {os.cpu_count()} cpus  "
          f"{args.views} views x {args.frames} frames of {W}x{H} rgb+depth+seg, median of {args.repeats} runs")
    print(f"{'figure':44s} {'store':>10s} {'baseline':>10s} {'ratio':>7s}")
    rows = [
        ("write MB/s (raw bytes in / s) vs raw disk write", med["write_MBps"], med["disk_write_MBps"]),
        ("read samples/s, 0 workers vs decode ceiling", med["read0"], med["ceiling"]),
        ("read samples/s, 1 worker vs decode ceiling", med["read1"], med["ceiling"]),
        ("read samples/s, 2 workers vs 2x decode ceiling", med["read2"], 2 * med["ceiling"]),
        ("read_frames samples/s, 0 workers vs ceiling", med["frames0"], med["ceiling"]),
        ("read_frames samples/s, 1 worker vs ceiling", med["frames1"], med["ceiling"]),
        ("read_frames samples/s, 2 workers vs 2x ceiling", med["frames2"], 2 * med["ceiling"]),
        (f"batches of {BATCH}, 0 workers vs ceiling", med["batch0"], med["ceiling"]),
        (f"batches of {BATCH}, 1 worker vs ceiling", med["batch1"], med["ceiling"]),
        (f"batches of {BATCH}, 2 workers vs 2x ceiling", med["batch2"], 2 * med["ceiling"]),
        (f"batches of {BATCH} in reused slots, 1 worker vs ceiling", med["slots1"], med["ceiling"]),
        (f"batches of {BATCH} in reused slots, 2 workers vs 2x ceiling", med["slots2"], 2 * med["ceiling"]),
        ("read MB/s, 2 workers vs raw disk cold read",
         med["read2"] * W * H * 9 / 1e6, med["disk_read_MBps"]),
    ]
    for name, value, base in rows:
        print(f"{name:44s} {value:10.1f} {base:10.1f} {value / base:7.2f}")
    print(f"compression ratio {med['compression']:.2f}x; files in store {med['files']:.0f}")
    print(f"without the sharding codec: {med['unsharded_files']:.0f} files, "
          f"0-worker reads {med['unsharded_read0']:.1f} samples/s "
          f"(sharded store reads at {med['read0'] / med['unsharded_read0']:.2f}x of that)")
    print("runs:", [{k: round(v, 1) for k, v in r.items()} for r in runs])


if __name__ == "__main__":
    main()
