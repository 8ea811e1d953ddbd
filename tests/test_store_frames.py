"""`EpisodeReader.read_frames` (store/shards.py): frames of a rendered view's sharded arrays read without zarr's
per-chunk machinery must be exactly what `read` gives, fail exactly as `read` fails, and fall back to zarr for
every layout it does not handle."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from contactart_data.errors import StoreError
from contactart_data.store import Dataset

IMAGES = ("rgb", "depth", "segmentation", "stereo_depth")


def _reference(ep, name: str, frames):
    if isinstance(frames, int):
        return ep.read(name, frames)
    return np.stack([ep.read(name, t) for t in frames]) if len(frames) else ep.read(name, slice(0, 0))


def test_read_frames_equals_read_for_every_view_array_and_selection(small_dataset):
    ds = Dataset.open(small_dataset)
    for eid in ds.episode_ids():
        ep = ds.episode(eid)
        n = int(ep.attrs["n_frames"])
        for view in ep.view_ids():
            names = [f"views/{view}/{k}" for k in IMAGES]
            for frames in (0, n - 1, -1, -n, [n - 1, 0, 3], list(range(n)), range(2, n, 3), [4, 4], []):
                got = ep.read_frames(names, frames)
                assert list(got) == names
                for name in names:
                    ref = _reference(ep, name, list(frames) if isinstance(frames, range) else frames)
                    assert got[name].dtype == ref.dtype and got[name].shape == ref.shape, (name, frames)
                    assert got[name].tobytes() == ref.tobytes(), (name, frames)


def test_rendered_views_take_the_fast_path(small_dataset, monkeypatch):
    """No zarr read for a rendered view's frames: the speed of read_frames must not silently fall back."""
    ds = Dataset.open(small_dataset)
    ep = ds.episode(ds.episode_ids()[0])
    names = [f"views/0/{k}" for k in IMAGES]
    ref = {name: ep.read(name, 1) for name in names}

    def no_zarr(name, selection=Ellipsis):
        raise AssertionError(f"read_frames went through zarr for {name}")

    monkeypatch.setattr(ep, "read", no_zarr)
    got = ep.read_frames(names, 1)
    assert all(np.array_equal(got[n], ref[n]) for n in names)
    ep.read_frames(names, [0, 1, 2])


def test_read_frames_falls_back_to_zarr_for_other_layouts_and_bad_indices(small_dataset):
    """sim arrays (one chunk per array, not sharded) read through zarr; out-of-range frames raise read's error."""
    ds = Dataset.open(small_dataset)
    ep = ds.episode(ds.episode_ids()[0])
    n = int(ep.attrs["n_frames"])
    got = ep.read_frames(["sim/qpos", "sim/hand_pose", "views/0/depth"], [1, 2])
    for name in ("sim/qpos", "sim/hand_pose", "views/0/depth"):
        assert np.array_equal(got[name], np.stack([ep.read(name, 1), ep.read(name, 2)]))
    with pytest.raises(IndexError):
        ep.read("views/0/depth", n)
    with pytest.raises(IndexError):
        ep.read_frames(["views/0/depth"], n)
    with pytest.raises(StoreError, match="has no array views/0/nothing"):
        ep.read_frames(["views/0/nothing"], 0)


def test_read_frames_decodes_into_given_buffers(small_dataset):
    ds = Dataset.open(small_dataset)
    ep = ds.episode(ds.episode_ids()[0])
    ref = ep.read("views/0/rgb", 3)
    out = np.zeros_like(ref)
    got = ep.read_frames(["views/0/rgb"], 3, out={"views/0/rgb": out})
    assert got["views/0/rgb"] is out and np.array_equal(out, ref)
    block = np.zeros((2, *ref.shape), ref.dtype)
    ep.read_frames(["views/0/rgb"], [3, 5], out={"views/0/rgb": block})
    assert np.array_equal(block[0], ref) and np.array_equal(block[1], ep.read("views/0/rgb", 5))
    with pytest.raises(ValueError, match="out\\['views/0/rgb'\\] must be a writeable C-contiguous uint8"):
        ep.read_frames(["views/0/rgb"], 3, out={"views/0/rgb": np.zeros(ref.shape, np.float32)})
    with pytest.raises(ValueError, match="C-contiguous"):
        ep.read_frames(["views/0/rgb"], [3, 5], out={"views/0/rgb": np.zeros((*ref.shape, 2), ref.dtype)[..., 0]})


def _file_holding(store: Path, key: str) -> Path:
    """The chunk file under store/chunks whose bytes are those of `key` (icechunk stores native chunks as is)."""
    import icechunk
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    session = icechunk.Repository.open(icechunk.local_filesystem_storage(str(store))).readonly_session(branch="main")
    raw = sync(session.store.get(key, default_buffer_prototype())).to_bytes()
    hits = [f for f in (store / "chunks").iterdir() if f.stat().st_size == len(raw) and f.read_bytes() == raw]
    assert len(hits) == 1, (key, len(hits))
    return hits[0]


def test_damaged_frame_fails_read_frames_with_reads_one_line_error(small_dataset, tmp_path):
    """One byte flipped in one stored depth frame: read_frames of that frame raises the one-line StoreError that
    `read` raises (naming dataset, episode, array and chunk); every other frame, and the shard index kept from
    before, still read."""
    store = tmp_path / "store"
    shutil.copytree(small_dataset, store)
    ds = Dataset.open(store)
    episode = ds.episode_ids()[0]
    n = int(ds.episode(episode).attrs["n_frames"])
    shard = _file_holding(store, f"episodes/{episode}/views/1/depth/c/0/0/0")
    data = bytearray(shard.read_bytes())
    index = np.frombuffer(bytes(data[-(16 * n + 4):-4]), dtype="<u8").reshape(n, 2)
    frame = 2
    data[int(index[frame, 0]) + int(index[frame, 1]) // 2] ^= 0x5A
    shard.write_bytes(bytes(data))
    ep = Dataset.open(store).episode(episode)
    with pytest.raises(StoreError) as from_read:
        ep.read("views/1/depth", frame)
    assert f"chunk ({frame}, 0, 0): checksum mismatch" in str(from_read.value)
    with pytest.raises(StoreError) as from_frames:
        ep.read_frames(["views/1/rgb", "views/1/depth"], frame)
    assert str(from_frames.value) == str(from_read.value) and "\n" not in str(from_frames.value)
    with pytest.raises(StoreError, match=rf"chunk \({frame}, 0, 0\): checksum mismatch$"):
        ep.read_frames(["views/1/depth"], range(n))
    fine = ep.read_frames(["views/1/depth"], [frame + 1, 0])["views/1/depth"]
    assert np.array_equal(fine[0], ep.read("views/1/depth", frame + 1))


def test_damaged_shard_index_falls_back_to_reads_error(small_dataset, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_dataset, store)
    ds = Dataset.open(store)
    episode = ds.episode_ids()[0]
    shard = _file_holding(store, f"episodes/{episode}/views/0/segmentation/c/0/0/0")
    data = bytearray(shard.read_bytes())
    data[-10] ^= 0x5A  # inside the index
    shard.write_bytes(bytes(data))
    ep = Dataset.open(store).episode(episode)
    with pytest.raises(StoreError) as from_read:
        ep.read("views/0/segmentation", 0)
    with pytest.raises(StoreError) as from_frames:
        ep.read_frames(["views/0/segmentation"], 0)
    assert str(from_frames.value) == str(from_read.value)


def _count_store_calls(monkeypatch, ds) -> list[int]:
    """Wrap the dataset's store so that each get_partial_values call appends its number of ranges."""
    store = ds.episode(ds.episode_ids()[0])._group.store_path.store
    calls: list[int] = []
    real = type(store).get_partial_values

    async def counted(self, prototype, key_ranges):
        key_ranges = list(key_ranges)
        calls.append(len(key_ranges))
        return await real(self, prototype, key_ranges)

    monkeypatch.setattr(type(store), "get_partial_values", counted)
    return calls


def test_read_frames_batch_equals_read_frames_in_one_store_call(small_dataset, monkeypatch):
    """A batch of reads over two episodes, both views, single frames and frame lists, a non-sharded array and
    decoding into given buffers: each result byte for byte what read_frames gives alone, fetched with one
    store call for the shard indexes and one for every chunk of the batch (then one, indexes kept)."""
    from contactart_data.store import read_frames_batch

    ds = Dataset.open(small_dataset)
    eids = ds.episode_ids()
    assert len(eids) == 2
    reads = []
    for eid in eids:
        ep = ds.episode(eid)
        n = int(ep.attrs["n_frames"])
        for view in ep.view_ids():
            names = [f"views/{view}/{k}" for k in IMAGES]
            reads += [(ep, names, 1), (ep, names, [n - 1, 0, 5]), (ep, names[:2], -1)]
    reads.append((reads[0][0], ["sim/qpos", "views/0/depth"], [2, 3]))  # zarr for the sim array
    ref_ds = Dataset.open(small_dataset)
    refs = [ref_ds.episode(ep.episode_id).read_frames(names, frames) for ep, names, frames in reads]
    rgb = np.zeros_like(refs[0]["views/0/rgb"])
    reads.append((reads[0][0], ["views/0/rgb"], 1, {"views/0/rgb": rgb}))
    refs.append({"views/0/rgb": refs[0]["views/0/rgb"]})

    calls = _count_store_calls(monkeypatch, ds)
    got = read_frames_batch(reads)
    assert len(calls) == 2, calls  # the indexes, then the chunks of the whole batch
    assert got[-1]["views/0/rgb"] is rgb
    for result, ref in zip(got, refs, strict=True):
        assert list(result) == list(ref)
        for name in ref:
            assert result[name].dtype == ref[name].dtype and result[name].shape == ref[name].shape, name
            assert result[name].tobytes() == ref[name].tobytes(), name
    calls.clear()
    again = read_frames_batch(reads[:-2])
    assert len(calls) == 1, calls  # read-only snapshot: the shard indexes were kept
    assert all(a[n].tobytes() == b[n].tobytes() for a, b in zip(again, got, strict=False) for n in a)


def test_frame_dataset_batch_equals_its_samples(small_dataset, monkeypatch):
    """FrameDataset.__getitems__ (what a DataLoader with a batch size calls) gives exactly the samples that
    indexing one by one gives, and reads the batch's images in one store call."""

    from contactart_data.loaders import FrameDataset

    fd = FrameDataset(small_dataset, split="all", keys=("rgb", "depth", "segmentation"), points=256)
    idx = [len(fd) - 1, 0, 7, 3, 7]
    one = [fd[i] for i in idx]
    calls = _count_store_calls(monkeypatch, fd._store())
    batch = fd.__getitems__(idx)
    assert len([c for c in calls if c >= 3 * len(idx)]) == 1, calls  # one call for every image of the batch
    assert len(batch) == len(one)
    _same_samples(batch, one)


def _same_samples(got, want):
    """Samples (or batches) equal key by key: the same keys in the same order, dtypes and values."""
    import torch

    for a, b in zip(got, want, strict=True):
        assert list(a) == list(b)
        for key in b:
            if isinstance(b[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key


def _frames_of(samples):
    return [s["frame"] for s in samples]


def test_frame_dataset_workers_decode_into_reused_slots(small_dataset):
    """With DataLoader workers, a FrameDataset batch's images are decoded straight into a shared-memory slot
    (loaders/shm.py) beside its other keys: the batches equal 0 workers' key by key (segmentation int64, the
    same key order), the workers reuse a few slots for many batches, and a custom collate_fn still gets the
    list of samples. A batch's tensors are views of its slot (no copy), so a slot comes back when its batch is
    gone: batches a user keeps are never overwritten, and past 8 kept a worker sends fresh buffers."""
    import torch

    from contactart_data.loaders import FrameDataset, shm

    if not shm.available():
        pytest.skip("no writable /dev/shm on this machine")
    fd = FrameDataset(small_dataset, split="all", keys=("rgb", "depth", "segmentation"), points=256)
    order = np.random.default_rng(0).permutation(len(fd)).tolist() * 2
    zero = list(fd.dataloader(batch_size=3, sampler=order, num_workers=0))
    before = set(shm._attached)
    two = []
    for b in fd.dataloader(batch_size=3, sampler=order, num_workers=2):
        assert b["rgb"].untyped_storage().data_ptr() != 0
        two.append({k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in b.items()})  # b's slot goes back
    used = set(shm._attached) - before
    assert len(two) == len(zero) >= 12 and 2 <= len(used) <= 6, (len(two), len(used))
    _same_samples(two, zero)
    # every batch kept alive: 2 x 18+ batches of one, more than a worker's 8 slots; each stays as it arrived
    zero_1 = list(fd.dataloader(batch_size=1, sampler=order, num_workers=0))
    before = set(shm._attached)
    kept = list(fd.dataloader(batch_size=1, sampler=order, num_workers=2))
    used = set(shm._attached) - before
    assert len(kept) >= 36 and len(used) == 16, (len(kept), len(used))
    _same_samples(kept, zero_1)
    del kept
    again = [{k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in b.items()}
             for b in fd.dataloader(batch_size=3, sampler=order, num_workers=2)]
    _same_samples(again, zero)
    custom = list(fd.dataloader(batch_size=3, sampler=order[:6], num_workers=1, collate_fn=_frames_of))
    assert [int(f) for b in custom for f in b] == [int(f) for b in zero[:2] for f in b["frame"]]
