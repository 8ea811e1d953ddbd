"""BlockShuffleSampler: a permutation per epoch, deterministic, epoch-aware, worker-aligned (proposed tests)."""

import numpy as np
import pytest

from contactart_data.loaders.sampler import BlockShuffleSampler
from contactart_data.store.dataset import chunk_layout


def _groups(n_sets=37, seed=0):
    lens = np.random.default_rng(seed).integers(15, 40, size=n_sets)
    return np.array([(k, 0) for k in range(n_sets) for _ in range(lens[k])]), lens


@pytest.mark.parametrize("workers", [0, 1, 2, 3])
@pytest.mark.parametrize("batch", [1, 7, 32])
@pytest.mark.parametrize("shuffle", [True, False])
def test_permutation_and_determinism(workers, batch, shuffle):
    groups, _ = _groups()
    kw = dict(window=5, batch_size=batch, num_workers=workers, shuffle=shuffle, seed=3)
    s = BlockShuffleSampler(groups, **kw)
    idx = s.indices()
    assert sorted(idx.tolist()) == list(range(len(groups))) and len(s) == len(groups)
    assert (BlockShuffleSampler(groups, **kw).indices() == idx).all()
    s.set_epoch(1)
    assert (s.indices() != idx).any() == shuffle


def test_in_order_single_stream_is_identity():
    groups, _ = _groups()
    s = BlockShuffleSampler(groups, batch_size=32, num_workers=0, shuffle=False)
    assert (s.indices() == np.arange(len(groups))).all()


def test_each_worker_reads_its_own_sets():
    groups, _ = _groups()
    for epoch in range(3):
        s = BlockShuffleSampler(groups, window=8, batch_size=32, num_workers=2, seed=0)
        s.set_epoch(epoch)
        idx = s.indices()
        seen = [set(), set()]
        for j in range(0, len(idx), 32):
            seen[(j // 32) % 2].update(groups[idx[j:j + 32], 0].tolist())
        assert len(seen[0]) + len(seen[1]) <= 37 + 4  # only the tail of the longer stream is shared


def test_window_bounds_sets_in_flight():
    groups, lens = _groups()
    s = BlockShuffleSampler(groups, window=4, batch_size=32, num_workers=0, seed=1)
    sets = groups[s.indices(), 0]
    starts = np.cumsum([0] + [sum(lens[x] for x in w) for w in
                              [s.stream_sets()[0][i:i + 4] for i in range(0, 37, 4)]])
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        assert len(set(sets[a:b].tolist())) <= 4


def test_fixed_shares_keep_sets_per_worker():
    groups, _ = _groups()
    s = BlockShuffleSampler(groups, batch_size=32, num_workers=2, seed=0)
    shares = [sorted(x) for x in s.stream_sets()]
    s.set_epoch(5)
    assert [sorted(x) for x in s.stream_sets()] == shares
    s = BlockShuffleSampler(groups, batch_size=32, num_workers=2, seed=0, fixed_shares=False)
    a = [sorted(x) for x in s.stream_sets()]
    s.set_epoch(5)
    assert [sorted(x) for x in s.stream_sets()] != a


def test_pointcloud_sets_are_one_chunk_per_array():
    assert chunk_layout((24, 1024, 3), per_set=True) == ((24, 1024, 3), None)
    assert chunk_layout((24, 4096, 3), per_set=True) == ((24, 4096, 3), None)  # would be an image per frame
    assert chunk_layout((600, 4096, 3), per_set=True) == ((341, 4096, 3), None)  # capped at SET_CHUNK_VALUES
    assert chunk_layout((24, 1024, 3), per_frame=True) == ((1, 1024, 3), (24, 1024, 3))  # the old layout
