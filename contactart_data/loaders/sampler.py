"""A block-shuffle sampler: shuffled training epochs that read every (episode, view) label set once per worker.

A point-cloud sample is one frame of an (episode, view) label set, and the datasets decode a whole set on its
first sample and keep the last `cache_sets` sets of each process in memory (docs/loaders.md, "Workers"). A
uniformly random order over a dataset of many more sets than that misses the cache on almost every sample, and
even in order, or with few sets, a DataLoader deals consecutive batches round-robin to its workers, so every
worker ends up decoding (nearly) every set. `BlockShuffleSampler` orders an epoch for that cache:

1. the sets are shuffled and dealt to `num_workers` streams, each to the stream with the fewest samples so
   far; with `fixed_shares=True` (the default) the deal is seeded by `seed` alone, so a worker serves the same
   sets in every epoch and a share that fits its cache is never read again; else by `(seed, epoch)`;
2. each stream's sets are shuffled (seeded by `(seed, epoch)`), cut into windows of `window` consecutive sets,
   and the frames of a window are shuffled;
3. the streams are interleaved `batch_size` indices at a time, so that batch i holds samples of stream
   i % num_workers, the stream that DataLoader worker i % num_workers serves (map-style DataLoaders hand
   batches to their workers strictly round-robin, starting each epoch at worker 0).

Every index appears exactly once per epoch, whatever the batch size and worker count; they only decide how
often a set is decoded. A worker then decodes each of its sets once and holds at most `window` of them at a
time (keep `window <= cache_sets`). A batch mixes about `min(window, batch_size)` sets, and each set's frames
are spread over about `window * frames_per_set / batch_size` batches of its worker's stream. With fixed shares,
two sets of different shares never meet in one batch (a mild restriction with 2 workers; pass
`fixed_shares=False` to lift it, at the price of re-reading sets each epoch when the data exceed the caches).

    sampler = BlockShuffleSampler.from_dataset(ds, batch_size=32, num_workers=2, window=16, seed=0)
    loader = ds.dataloader(batch_size=32, num_workers=2, sampler=sampler)
    for epoch in range(epochs):
        sampler.set_epoch(epoch)
        ...

The order depends only on the sets, `seed`, the epoch and the arguments, so it is the same in every process.
With `shuffle=False` each stream is a contiguous run of sets in order. Sharding across ranks
(DistributedSampler) is not provided.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch


def _group_ids(groups: Any) -> np.ndarray:
    """One int64 id per sample: equal rows of `groups` ([n] or [n, k]) get equal ids, numbered by first use."""
    arr = np.asarray(groups)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"groups must be [n] or [n, k], got shape {arr.shape}")
    if len(arr) == 0:
        return np.zeros(0, np.int64)
    _, first, inverse = np.unique(arr, axis=0, return_index=True, return_inverse=True)
    # np.unique numbers groups in sorted order; renumber them by first appearance.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[inverse.reshape(-1)].astype(np.int64)


class BlockShuffleSampler(torch.utils.data.Sampler[int]):
    """Shuffle sets, deal them to worker streams, shuffle frames within windows of `window` sets (module doc).

    `groups`: the set of each sample index, [n] or [n, k] (e.g. `dataset.samples[:, :2]`, episode and view);
    `batch_size` and `num_workers` should be the DataLoader's (0 workers = one stream); other values change
    only how often sets are decoded, never which indices an epoch yields. `shuffle=False` keeps sets and frames
    in order (each stream a contiguous run of sets) but still deals them to worker streams."""

    def __init__(self, groups: Any, *, window: int = 16, batch_size: int = 1, num_workers: int = 0,
                 shuffle: bool = True, seed: int = 0, fixed_shares: bool = True):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        ids = _group_ids(groups)
        self.n = len(ids)
        order = np.argsort(ids, kind="stable")  # indices grouped by set, each set in index order
        bounds = np.flatnonzero(np.diff(ids[order])) + 1
        self.sets: list[np.ndarray] = np.split(order, bounds) if self.n else []
        self.window, self.batch_size, self.streams = int(window), int(batch_size), max(1, int(num_workers))
        self.shuffle, self.seed, self.epoch, self.fixed_shares = bool(shuffle), int(seed), 0, bool(fixed_shares)

    @classmethod
    def from_dataset(cls, dataset: Any, **kw: Any) -> BlockShuffleSampler:
        """For a contactart dataset: its samples grouped by (episode, view)."""
        return cls(np.asarray(dataset.samples)[:, :2], **kw)

    def set_epoch(self, epoch: int) -> None:
        """Use the order of epoch `epoch` from the next iteration on."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def stream_sets(self) -> list[list[int]]:
        """The set numbers (by first appearance) each stream serves this epoch, in reading order."""
        return self._plan()[0]

    def _plan(self) -> tuple[list[list[int]], np.random.Generator]:
        rng = np.random.default_rng([self.seed, self.epoch])
        n = len(self.sets)
        if not self.shuffle:
            # Contiguous runs of sets, balanced by samples: stream w takes the sets up to its share.
            sizes = np.cumsum([len(x) for x in self.sets]) if n else np.zeros(0)
            cut = np.searchsorted(sizes, np.arange(1, self.streams) * (sizes[-1] if n else 0) / self.streams)
            bounds = [0, *cut.tolist(), n]
            return [list(range(bounds[w], bounds[w + 1])) for w in range(self.streams)], rng
        deal = np.random.default_rng([self.seed]) if self.fixed_shares else rng
        streams: list[list[int]] = [[] for _ in range(self.streams)]
        load = [0] * self.streams
        for s in deal.permutation(n):
            w = min(range(self.streams), key=lambda i: (load[i], i))
            streams[w].append(int(s))
            load[w] += len(self.sets[s])
        if self.fixed_shares:
            streams = [[int(x) for x in rng.permutation(st)] for st in streams]
        return streams, rng

    def indices(self) -> np.ndarray:
        """This epoch's order of all sample indices."""
        plan, rng = self._plan()
        streams = []
        for sets in plan:
            parts = []
            for i in range(0, len(sets), self.window):
                block = np.concatenate([self.sets[s] for s in sets[i:i + self.window]])
                parts.append(rng.permutation(block) if self.shuffle else block)
            streams.append(np.concatenate(parts) if parts else np.zeros(0, np.int64))
        out, pos = [], [0] * len(streams)
        while any(p < len(s) for p, s in zip(pos, streams, strict=True)):
            for w, s in enumerate(streams):
                if pos[w] < len(s):
                    out.append(s[pos[w]:pos[w] + self.batch_size])
                    pos[w] += self.batch_size
        return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices().tolist())
