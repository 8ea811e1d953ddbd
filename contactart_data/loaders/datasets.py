"""Torch datasets over a versioned contactart store: point clouds, frames and temporal windows."""

from __future__ import annotations

import functools
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from contactart_data.conventions.slots import SEG_FIRST_PART, seg_to_slot, slot_names
from contactart_data.conventions.splits import SPLITS
from contactart_data.errors import ContactArtError
from contactart_data.loaders import setcache, shm
from contactart_data.loaders.index import (
    JOINT_NONE,
    StoreIndex,
    build_index_safely,
    icechunk_runtime_live,
    read_split_file,
    resolve_splits,
    set_name,
)
from contactart_data.loaders.targets import set_pose_targets
from contactart_data.store import read_frames_batch
from contactart_data.store.location import parse_location

# Label-set arrays a point-cloud sample reads, and the names it returns them under.
PC_ARRAYS = ("points", "seg", "nocs", "contact", "contact_dist", "pixel", "valid", "part_rot", "part_trans",
             "part_scale", "boxes", "part_valid", "qpos", "hand_pose", "hand_trans", "hand_keypoints", "crop")
GT_ARRAYS = ("part_rot", "part_trans", "part_scale", "boxes", "part_valid", "qpos", "hand_pose", "hand_trans",
             "hand_keypoints", "crop")
IMAGE_KEYS = ("rgb", "depth", "stereo_depth", "segmentation")
# Per-slot keys and the number of trailing (non-slot) dims of each, for padding mixed-category batches.
PER_PART = {"part_rot": 2, "part_rot6d": 1, "part_trans": 1, "part_scale": 0, "part_extents": 1, "box_center": 1,
            "nocs_center": 1, "boxes": 2, "slot_valid": 0, "slot_visible": 0, "part_nocs_scale": 0,
            "part_nocs_trans": 1, "part_center": 1, "nocs_box": 2, "joint_type": 0, "joint_axis": 1,
            "joint_pivot": 1, "joint_state": 0, "joint_limits": 1}
PER_JOINT = ("qpos", "joint_valid")
OPEN_TIMEOUT_S = 30.0
# The modules whose code decides a sample row's values: a set-cache file is keyed by their bytes, so a change to
# any of them reads the sets from the store again instead of serving rows the new code would not build.
_ROWS_CODE = ("loaders/datasets.py", "loaders/targets.py", "loaders/index.py", "conventions/slots.py",
              "conventions/nocs.py", "conventions/categories.py")


@functools.lru_cache(maxsize=1)
def _rows_code_hash() -> str:
    import hashlib

    root = Path(__file__).resolve().parent.parent
    h = hashlib.blake2b(digest_size=8)
    for rel in _ROWS_CODE:
        h.update((root / rel).read_bytes())
    return h.hexdigest()


def _open_store(path, snapshot_id: str):
    """Open the store in this process; in a forked child whose parent ran icechunk this would hang, so it runs
    in a thread with a timeout and fails with a clear message instead."""
    from contactart_data.store import Dataset

    out: dict[str, Any] = {}

    def go() -> None:
        try:
            out["ds"] = Dataset.open(path, at=snapshot_id)
        except BaseException as exc:  # re-raised in the caller
            out["err"] = exc

    th = threading.Thread(target=go, daemon=True)
    th.start()
    th.join(OPEN_TIMEOUT_S)
    if th.is_alive():
        raise ContactArtError(
            f"opening {path} hung for {OPEN_TIMEOUT_S:g} s: this is a forked DataLoader worker of a process that "
            "had used icechunk; use dataset.dataloader(...) or multiprocessing_context='spawn' / 'forkserver'"
        )
    if "err" in out:
        raise out["err"]
    return out["ds"]


class _StoreDataset(torch.utils.data.Dataset):
    """Common machinery: the index at one snapshot, the split, lazy per-process store handles and caches."""

    def __init__(
        self,
        path: str | os.PathLike,
        split: str = "train",
        version: str | None = None,
        categories: Sequence[str] | None = None,
        depth: str = "stereo",
        points: int = 1024,
        threshold: float = 0.005,
        transform: Callable | None = None,
        split_file: str | os.PathLike | None = None,
        split_fractions: tuple[float, float, float] | None = None,
        seed: int = 0,
        cache_sets: int = 64,
        cache_dir: str | os.PathLike | None = None,
    ):
        if depth not in ("stereo", "clean"):
            raise ContactArtError(f"depth must be 'stereo' or 'clean', got {depth!r}")
        if split not in (*SPLITS, "all") and split_file is None:
            raise ContactArtError(f"unknown split {split!r}; use train, val, test or all")
        # A folder, or an S3 location carrying the AWS_* environment of this process to the workers
        self.location = parse_location(path)
        self.path = str(self.location)
        self.depth, self.points, self.threshold = depth, int(points), float(threshold)
        self.transform, self.seed, self.epoch, self.cache_sets = transform, int(seed), 0, int(cache_sets)
        # A folder for the on-disk set cache (loaders/setcache.py), or None to read every set from the store.
        self.cache_dir = None if cache_dir is None else str(Path(cache_dir).expanduser())
        index = build_index_safely(self.path, version, functools.partial(set_name, depth, self.points,
                                                                         self.threshold))
        self.index: StoreIndex = index
        self.snapshot_id, self.version = index.snapshot_id, version
        self.categories = list(index.categories)
        present = sorted({e.category for e in index.episodes})
        if categories is not None:
            for c in categories:
                if c not in self.categories:
                    raise ContactArtError(f"unknown category {c!r}; {self.path} holds {', '.join(present) or 'none'}")
                if c not in present:
                    raise ContactArtError(f"no episodes of category {c!r} in {self.path} at {index.ref}: record "
                                          f"them with `contactart record {self.path} --category {c}`")
        wanted = set(categories) if categories is not None else set(self.categories)
        # P is the category's slot count (conventions.slots); J pads to the category's largest instance at this
        # snapshot (all splits).
        self.max_parts = {c: len(slot_names(c)) for c in present}
        self.max_joints = {c: max(e.n_joints for e in index.episodes if e.category == c) for c in present}
        # The split file if given, else the split stored with the dataset, else (older stores) the hash split.
        if split_file is not None and split not in (chosen := read_split_file(split_file)):
            raise ContactArtError(f"split file {split_file} has no split {split!r} (has {', '.join(chosen)})")
        self.split_of = resolve_splits(index, split_file=split_file, fractions=split_fractions)
        keep = lambda a: (split == "all" and split_file is None) or self.split_of[a] == split  # noqa: E731
        self.split = split
        self.episode_indices = [k for k, e in enumerate(index.episodes) if e.category in wanted and keep(e.asset_id)]
        self.instances = sorted({index.episodes[k].asset_id for k in self.episode_indices})
        self._reset_handles()

    # -- process-local state ----------------------------------------------------------------------------------
    def _reset_handles(self) -> None:
        self._ds = None
        self._pid: int | None = None
        self._cache: OrderedDict = OrderedDict()
        self._layout: list[tuple[str, np.dtype, tuple[int, ...], int, int]] | None = None
        self._readers: dict[int, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without store handles or caches: the receiving process reopens at the same snapshot."""
        state = self.__dict__.copy()
        state["_ds"], state["_pid"], state["_cache"], state["_readers"], state["_layout"] = (
            None, None, OrderedDict(), {}, None)
        return state

    def _store(self):
        if self._ds is None or self._pid != os.getpid():  # never reuse a handle across a fork
            self._readers = {}
            self._ds = _open_store(self.location, self.snapshot_id)
            self._pid = os.getpid()
        return self._ds

    def _episode(self, k: int):
        """This process's reader of episode k (zarr handles cached)."""
        ds = self._store()
        if k not in self._readers:
            self._readers[k] = ds.episode(self.index.episodes[k].episode_id)
        return self._readers[k]

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation seed per epoch (reaches workers created after the call)."""
        self.epoch = int(epoch)

    def _read_set(self, k: int, view: str) -> dict[str, np.ndarray]:
        """The stored arrays of one label set, from the store in one request."""
        name = self.index.label_sets[(k, view)]
        read = self._episode(k).read_arrays([f"labels/{name}/{a}" for a in self._set_arrays])
        return {a: read[f"labels/{name}/{a}"] for a in self._set_arrays}

    def _cache_file(self, k: int, view: str) -> Path:
        """The set cache's file of one label set in this dataset's row layout (loaders/setcache.py)."""
        tag = (*self._set_arrays, f"points={self._with_points}", f"P={max(self.max_parts.values())}",
               f"J={max(self.max_joints.values())}", f"code={_rows_code_hash()}")
        return setcache.set_path(self.cache_dir, self.snapshot_id, self.index.episodes[k].episode_id,
                                 self.index.label_sets[(k, view)], tag)

    _set_arrays: tuple[str, ...] = PC_ARRAYS
    _with_points = True  # whether samples carry the point cloud (PointCloudDataset) or only its GT

    def _set_rows(self, k: int, view: str) -> np.ndarray:
        """Every sample key of every frame of (episode k, view) as one uint8 matrix [T, row bytes], a row per
        frame laid out by `self._layout` (`_row_layout`), built once per read of the set and kept in an LRU of
        `cache_sets` sets. A batch is then one row gather per set it draws from, whatever its keys."""
        key = (k, view)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        rows, cached = None, None
        if self.cache_dir is not None:
            cached = self._cache_file(k, view)
            got = setcache.read_set(cached, ("rows",), with_meta=True)
            if got is not None:
                layout = [(key_, np.dtype(dt), tuple(shape), at, n) for key_, dt, shape, at, n in got[1]]
                if self._layout is None:
                    self._layout = layout
                if layout == self._layout:  # else a miss: read and rewrite
                    rows = got[0]["rows"]
        if rows is None:
            framed = _set_keys(self.index.episodes[k], view, self._read_set(k, view), self.max_parts,
                               self.max_joints, self._with_points)
            if self._layout is None:
                self._layout = _row_layout(framed, max(self.max_parts.values()), max(self.max_joints.values()))
            rows = _pack_rows(framed, self._layout)
            if cached is not None:
                setcache.write_set(cached, {"rows": rows},
                                   [[key_, dt.str, list(shape), at, n] for key_, dt, shape, at, n in self._layout])
        self._cache[key] = rows
        while len(self._cache) > self.cache_sets:
            self._cache.popitem(last=False)
        return rows

    def _frame(self, k: int, view: str, t: int) -> dict[str, Any]:
        """The keys of one frame (writable copies), per-part and per-joint keys at the category's P and J."""
        e = self.index.episodes[k]
        row = self._set_rows(k, view)[t]
        s: dict[str, Any] = {}
        for key, dtype, shape, at, nbytes in self._layout:
            x = _crop(row[at:at + nbytes].view(dtype).reshape(shape), key, self.max_parts[e.category],
                      self.max_joints[e.category])
            s[key] = x[()] if x.ndim == 0 else np.array(x)
        # For transforms that pose the hand (RotateUp needs its rest wrist); "_" keys never reach the tensors.
        s["_hand_model"] = self.index.hand_model
        return s

    def _identity(self, k: int, view: str, t: int, idx: int) -> dict[str, Any]:
        e = self.index.episodes[k]
        return {"category": self.categories.index(e.category), "category_name": e.category,
                "instance_id": e.asset_id, "episode_id": e.episode_id, "frame": t, "view": int(view), "index": idx}

    def _rng(self, idx: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, idx])

    def dataloader(self, **kw: Any) -> torch.utils.data.DataLoader:
        """A DataLoader with this dataset's `collate` and a safe start method: fork while this process has not
        run icechunk, else forkserver (a forked worker of an icechunk-using process hangs in icechunk).

        With workers, each batch crosses to this process as one packed buffer (`PackedBatch`) and is viewed
        back into its tensors: torch sends every tensor through its own shared-memory segment, which cost
        ~0.5 ms a tensor here, ~27 ms for a batch of ~45 keys (docs/benchmarks.md, "Loaders")."""
        workers = kw.get("num_workers", 0)
        if workers > 0 and "multiprocessing_context" not in kw:
            kw["multiprocessing_context"] = "forkserver" if icechunk_runtime_live() else "fork"
        if "collate_fn" in kw:
            return torch.utils.data.DataLoader(self, **kw)
        kw["collate_fn"] = collate_packed if workers > 0 else collate
        return _UnpackingLoader(self, **kw)


# Sample keys that no frame of an (episode, view) changes: stored once per set, without the frame axis.
CONSTANT_KEYS = frozenset({"part_extents", "box_center", "nocs_center", "slot_valid", "joint_type", "joint_limits",
                           "joint_valid", "hand_shape", "intrinsics", "extrinsics", "up", "contact_exact"})


def _set_keys(e, view: str, arrays: dict[str, np.ndarray], max_parts: dict[str, int], max_joints: dict[str, int],
              with_points: bool) -> dict[str, np.ndarray]:
    """The sample keys (docs/loaders.md) of every frame of one label set of episode `e` (an index entry), from
    the set's stored `arrays` ([T, ...], per link L): per-frame keys [T, ...] in slot order, the CONSTANT_KEYS
    without T. Per-part keys are padded to the category's P slots, per-joint keys to its J joints."""
    P, J, Jn = max_parts[e.category], max_joints[e.category], e.n_joints
    T = len(arrays["part_rot"])
    # Link l fills slot e.link_slots[l]; empty slots stay zero with slot_valid False.
    slot, link = e.link_slots[e.link_slots >= 0], np.flatnonzero(e.link_slots >= 0)

    def by_slot(x: np.ndarray, axis: int = 1) -> np.ndarray:  # [T, L, ...] -> [T, P, ...] (axis 0: [L] -> [P])
        out = np.zeros((*x.shape[:axis], P, *x.shape[axis + 1:]), dtype=x.dtype)
        out[(slice(None),) * axis + (slot,)] = x[(slice(None),) * axis + (link,)]
        return out

    s: dict[str, np.ndarray] = {}
    if with_points:
        s["points"] = arrays["points"]
        s["seg"] = arrays["seg"].astype(np.int64)
        s["nocs"] = arrays["nocs"]
        s["contact"] = arrays["contact"]
        s["contact_dist"] = arrays["contact_dist"].astype(np.float32)
        s["contact_exact"] = np.float32(e.contact_exact[view])
        s["pixel"] = arrays["pixel"].astype(np.int64)
        s["n_valid"] = arrays["valid"].astype(np.int64)
        s["seg_slot"] = seg_to_slot(s["seg"], e.link_slots)
        inside = np.arange(s["seg_slot"].shape[1]) < s["n_valid"][:, None]  # padding points never count
        s["slot_visible"] = (np.stack([((s["seg_slot"] == p + SEG_FIRST_PART) & inside).any(1) for p in range(P)],
                                      axis=1) if P else np.zeros((T, 0), bool))
    link_rot, link_trans, qpos = arrays["part_rot"], arrays["part_trans"], arrays["qpos"]
    s["part_rot"] = by_slot(link_rot)
    s["part_trans"] = by_slot(link_trans)
    s["part_scale"] = by_slot(arrays["part_scale"])
    s["part_extents"] = by_slot(e.box_extents.astype(np.float32), 0)
    s["box_center"] = by_slot(e.box_center.astype(np.float32), 0)
    s["nocs_center"] = by_slot(e.nocs_center.astype(np.float32), 0)
    s["boxes"] = by_slot(arrays["boxes"])
    s["slot_valid"] = by_slot(arrays["part_valid"].astype(bool), 0)
    set_pose_targets(s)
    s["joint_type"] = by_slot(e.joints.kind, 0)
    s.update(_joint_keys(e, by_slot, link_rot, link_trans, qpos, e.extrinsics[view]))
    s["joint_limits"] = by_slot(e.joints.limits.astype(np.float32), 0)
    s["crop"] = arrays["crop"].astype(np.int64)
    s["qpos"] = np.zeros((T, J), dtype=qpos.dtype)
    s["qpos"][:, :Jn] = qpos
    s["joint_valid"] = np.arange(J) < Jn
    s["hand_pose"] = arrays["hand_pose"]
    s["hand_shape"] = np.array(e.hand_shape)
    s["hand_trans"] = arrays["hand_trans"]
    s["hand_joints"] = arrays["hand_keypoints"]
    s["intrinsics"] = e.intrinsics[view].astype(np.float32)
    s["extrinsics"] = e.extrinsics[view].astype(np.float32)
    s["up"] = e.extrinsics[view][:3, 2].astype(np.float32)  # world +z in the camera frame
    return s


def _joint_keys(e, by_slot: Callable, link_rot: np.ndarray, link_trans: np.ndarray,
                qpos: np.ndarray, extrinsics: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame [F] and slot, the joint that moves the part, in the camera frame of that frame: its axis turns
    with the parent part (`part_rot` [F, L, 3, 3] of the parent link, or the camera extrinsics for the object
    root)."""
    j = e.joints
    parent = np.maximum(j.parent, 0)
    R_parent = np.where((j.parent >= 0)[:, None, None], link_rot[:, parent].astype(np.float64), extrinsics[:3, :3])
    t_parent = np.where((j.parent >= 0)[:, None], link_trans[:, parent].astype(np.float64), extrinsics[:3, 3])
    moving = j.kind != JOINT_NONE
    axis = np.where(moving[:, None], (R_parent @ j.axis[..., None])[..., 0], 0.0)
    pivot = np.where(moving[:, None], (R_parent @ j.origin[..., None])[..., 0] + t_parent, 0.0)
    q = np.where(j.qpos_index >= 0, qpos[:, np.maximum(j.qpos_index, 0)].astype(np.float64) - j.rest, 0.0)
    return {"joint_axis": by_slot(axis.astype(np.float32)), "joint_pivot": by_slot(pivot.astype(np.float32)),
            "joint_state": by_slot(q.astype(np.float32))}


def _to_tensors(s: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in s.items():
        if k.startswith("_"):
            continue
        if isinstance(v, np.ndarray):
            out[k] = torch.from_numpy(np.ascontiguousarray(v))
        elif isinstance(v, np.generic):
            out[k] = torch.tensor(v.item())
        elif isinstance(v, bool | int) and not isinstance(v, str):
            out[k] = torch.tensor(v, dtype=torch.int64)
        else:
            out[k] = v
    return out


class PointCloudDataset(_StoreDataset):
    """One sample per (episode, view, frame) of a split: a labelled partial point cloud and its GT (docs/loaders.md)."""

    def __init__(self, path: str | os.PathLike, split: str = "train", version: str | None = None,
                 categories: Sequence[str] | None = None, depth: str = "stereo", points: int = 1024,
                 transform: Callable | None = None, **kw: Any):
        super().__init__(path, split, version, categories, depth, points, transform=transform, **kw)
        self.samples = np.array([(k, int(v), t) for k in self.episode_indices
                                 for v in self.index.episodes[k].views
                                 for t in range(self.index.episodes[k].n_frames)], dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.samples)

    def sample_numpy(self, idx: int) -> dict[str, Any]:
        """The sample as numpy arrays, before the transform."""
        k, v, t = (int(x) for x in self.samples[idx])
        s = self._frame(k, str(v), t)
        s.update(self._identity(k, str(v), t, idx))
        return s

    def __getitem__(self, idx: int) -> dict[str, Any]:
        s = self.sample_numpy(idx)
        if self.transform is not None:
            s = self.transform(s, self._rng(idx))
        return _to_tensors(s)

    def __getitems__(self, indices: Sequence[int]) -> SampleBatch | list[dict[str, Any]]:
        """A batch at once (the DataLoader calls this with a batch's indices): one row gather per (episode,
        view) from its set's row matrix (`_set_rows`) into the batch's rows; equal to `collate` of
        `[self[i] for i in indices]`. With a transform, sample by sample."""
        if self.transform is not None:
            return [self[int(i)] for i in indices]
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        sample_rows = self.samples[idx]
        groups: dict[tuple[int, int], list[int]] = {}
        for pos, (k, v) in enumerate(sample_rows[:, :2].tolist()):
            groups.setdefault((k, v), []).append(pos)
        sets = {kv: self._set_rows(kv[0], str(kv[1])) for kv in groups}  # builds self._layout on first use
        width = sets[next(iter(sets))].shape[1]
        # The rows are gathered when first needed: into plain memory here, or in a DataLoader worker by
        # `collate_packed` into a shared-memory slot the main process hands back (loaders/shm.py).
        sources = [(sets[kv], sample_rows[pos, 2], np.asarray(pos)) for kv, pos in groups.items()]
        episodes = [self.index.episodes[k] for k in sample_rows[:, 0].tolist()]
        # numpy, not tensors: a worker sends each tensor through its own shared-memory segment (~0.5 ms each)
        extra: dict[str, Any] = {
            "category": np.array([self.categories.index(e.category) for e in episodes], dtype=np.int64),
            "category_name": [e.category for e in episodes], "instance_id": [e.asset_id for e in episodes],
            "episode_id": [e.episode_id for e in episodes], "frame": sample_rows[:, 2].copy(),
            "view": sample_rows[:, 1].copy(), "index": idx.copy()}
        P = max(self.max_parts[e.category] for e in episodes)
        J = max(self.max_joints[e.category] for e in episodes)
        return SampleBatch(None, self._layout, P, J, extra, shape=(len(idx), width), sources=sources)


def _row_layout(framed: dict[str, np.ndarray], P: int, J: int) -> list[tuple[str, np.dtype, tuple[int, ...], int, int]]:
    """(key, dtype, per-frame shape, byte offset, bytes) of each key of `_set_keys` in a frame's row, per-part
    keys padded to P slots and per-joint keys to J joints (the dataset's largest); offsets 8-byte aligned."""
    layout, offset = [], 0
    for key, v in framed.items():
        shape = list(v.shape if key in CONSTANT_KEYS else v.shape[1:])
        if key in PER_PART or key in PER_JOINT:
            shape[len(shape) - 1 - PER_PART.get(key, 0)] = P if key in PER_PART else J
        nbytes = int(np.prod(shape, dtype=np.int64)) * v.dtype.itemsize
        layout.append((key, v.dtype, tuple(shape), offset, nbytes))
        offset += -(-nbytes // 8) * 8
    return layout


def _pack_rows(framed: dict[str, np.ndarray], layout: list) -> np.ndarray:
    """The keys of one set's frames written into a zeroed uint8 matrix [T, row bytes] by `layout` (padding
    stays zero, as `collate` pads)."""
    T = len(framed["part_rot"])
    width = layout[-1][3] + -(-layout[-1][4] // 8) * 8
    rows = np.zeros((T, width), dtype=np.uint8)
    for key, dtype, shape, at, nbytes in layout:
        v = framed[key]
        have = v.shape if key in CONSTANT_KEYS else v.shape[1:]
        dest = rows[:, at:at + nbytes].view(dtype).reshape(T, *shape)
        dest[(slice(None), *(slice(0, m) for m in have))] = v
    return rows


def _crop(x, key: str, P: int, J: int):
    """A per-part key to P slots, a per-joint key to J joints (numpy or torch, leading batch axes allowed)."""
    if key in PER_PART:
        axis = x.ndim - 1 - PER_PART[key]
        return x[(slice(None),) * axis + (slice(0, P),)]
    if key in PER_JOINT:
        return x[..., :J]
    return x


def _rows_to_batch(rows: np.ndarray, layout: list, P: int, J: int, extra: dict[str, Any]) -> dict[str, Any]:
    """A collated batch from its rows [B, row bytes]: each key viewed out of the rows, cropped to the batch's
    largest P and J, and copied (always: the rows may be a shared-memory slot that is handed back next); then
    the identity keys."""
    B = rows.shape[0]
    out: dict[str, Any] = {}
    for key, dtype, shape, at, nbytes in layout:
        # numpy copies single-threaded: torch's copy of these strided views runs OpenMP threads, which spin
        # against the workers on a small machine (main-process CPU 1.9 s instead of 0.3 s a pass here)
        x = rows[:, at:at + nbytes].view(dtype).reshape(B, *shape)
        out[key] = torch.from_numpy(np.array(_crop(x, key, P, J), order="C"))
    for key in ("category", "category_name", "instance_id", "episode_id", "frame", "view", "index"):
        out[key] = torch.from_numpy(extra[key]) if isinstance(extra[key], np.ndarray) else extra[key]
    return out


class SampleBatch(Sequence):
    """What `PointCloudDataset.__getitems__` returns: a batch as its rows [B, row bytes] (`_rows_to_batch`
    makes the dict that `collate` returns, `.collated`), which still reads as the list of samples a custom
    `collate_fn` expects.

    The rows are gathered from the sets' row matrices (`sources`) when first needed. In a DataLoader worker
    `collate_packed` gathers them into a shared-memory slot (loaders/shm.py) and the batch crosses to the main
    process as the slot's name; there `.collated` copies the keys out and hands the slot back."""

    def __init__(self, rows: np.ndarray | None, layout: list, P: int, J: int, extra: dict[str, Any], *,
                 shape: tuple[int, int] | None = None, sources: list | None = None, slot: shm.SlotRef | None = None):
        self._rows, self.layout, self.P, self.J, self.extra = rows, layout, P, J, extra
        self.shape = tuple(rows.shape) if rows is not None else shape
        self._sources, self._slot = sources, slot  # slot: set in the receiving process, released there
        self._slot_out: shm.SlotRef | None = None  # set in the sending worker (to_shared)
        self._shared: torch.Tensor | None = None  # to_shared's torch buffer when no slot could be had
        self._collated: dict[str, Any] | None = None

    def _gather(self, dest: np.ndarray) -> np.ndarray:
        for set_rows, frames, pos in self._sources:
            dest[pos] = set_rows[frames]
        self._sources = None
        return dest

    @property
    def rows(self) -> np.ndarray:
        """The batch's rows [B, row bytes] (uint8)."""
        if self._rows is None:
            if self._sources is None:
                raise RuntimeError("this batch's rows were handed back to its worker once it was collated")
            self._rows = self._gather(np.empty(self.shape, dtype=np.uint8))
        return self._rows

    def to_shared(self) -> None:
        """In a worker, before the batch is sent: gather the rows into a shared-memory slot (or, with none to
        have, a fresh torch shared-memory buffer), so that they cross without being pickled."""
        if self._rows is not None:
            return
        n = self.shape[0] * self.shape[1]
        got = shm.take(n)
        if got is not None:
            self._slot_out, view = got
        else:
            t = torch.empty(0, dtype=torch.uint8)
            self._shared = t.new(t._typed_storage()._new_shared(max(1, n)))[:n]
            view = self._shared.numpy()
        self._rows = self._gather(view.reshape(self.shape))

    def __reduce__(self):
        if self._slot_out is not None:
            return (_batch_from_slot, (self._slot_out, self.shape, self.layout, self.P, self.J, self.extra))
        shared = self._shared.view(self.shape) if self._shared is not None else torch.from_numpy(self.rows)
        return (_batch_from_tensor, (shared, self.layout, self.P, self.J, self.extra))

    @property
    def collated(self) -> dict[str, Any]:
        """The collated batch (built on first access; a shared-memory slot is handed back then)."""
        if self._collated is None:
            self._collated = _rows_to_batch(self.rows, self.layout, self.P, self.J, self.extra)
            self._hand_back()
        return self._collated

    def _hand_back(self) -> None:
        if self._slot is not None:
            self._rows, ref, self._slot = None, self._slot, None
            shm.release(ref)

    def __del__(self) -> None:
        self._hand_back()  # a batch dropped unread still frees its slot

    def __len__(self) -> int:
        return self.shape[0]

    def pin_memory(self) -> dict[str, Any]:
        """For DataLoader(pin_memory=True): the collated batch, pinned."""
        from torch.utils.data._utils.pin_memory import pin_memory

        return pin_memory(self.collated)

    def __getitem__(self, i: int) -> dict[str, Any]:  # type: ignore[override]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return {k: v[i] for k, v in self.collated.items()}


def _batch_from_slot(ref: shm.SlotRef, shape: tuple[int, int], layout: list, P: int, J: int,
                     extra: dict[str, Any]) -> SampleBatch:
    return SampleBatch(shm.attach(ref).reshape(shape), layout, P, J, extra, slot=ref)


def _batch_from_tensor(rows: torch.Tensor, layout: list, P: int, J: int, extra: dict[str, Any]) -> SampleBatch:
    return SampleBatch(rows.numpy(), layout, P, J, extra)


class FrameDataset(_StoreDataset):
    """One sample per (episode, view, frame): images of the view, its camera, and the GT of the label set."""

    def __init__(self, path: str | os.PathLike, split: str = "train", version: str | None = None,
                 categories: Sequence[str] | None = None,
                 keys: Sequence[str] = ("rgb", "depth", "stereo_depth", "segmentation"),
                 depth: str = "stereo", points: int = 1024, **kw: Any):
        super().__init__(path, split, version, categories, depth, points, **kw)
        self.keys = tuple(keys)
        self._set_arrays, self._with_points = GT_ARRAYS, False
        bad = [k for k in self.keys if k not in IMAGE_KEYS]
        if bad:
            raise ContactArtError(f"unknown image key {bad[0]!r}; known: {', '.join(IMAGE_KEYS)}")
        for k in self.episode_indices:
            e = self.index.episodes[k]
            for v in e.views:
                missing = [x for x in self.keys if x not in e.image_keys[v]]
                if missing:
                    raise ContactArtError(f"episode {e.episode_id} view {v} has no {missing[0]}: render with "
                                          f"`contactart render {self.path} --stereo d415`, or drop it from keys")
        self.samples = np.array([(k, int(v), t) for k in self.episode_indices
                                 for v in self.index.episodes[k].views
                                 for t in range(self.index.episodes[k].n_frames)], dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        return self.__getitems__([idx])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]] | _FrameBatch:
        """A batch's samples (the DataLoader calls this with a batch's indices), equal to `[self[i] for i in
        indices]`, with the images of all of them read in one store call (`store.read_frames_batch`: byte-range
        reads without zarr's per-chunk machinery, store/shards.py). In a DataLoader worker, a `_FrameBatch`:
        the same samples, read when first needed, or by `collate_packed` straight into a shared-memory slot."""
        rows = [tuple(int(x) for x in self.samples[int(i)]) for i in indices]
        if torch.utils.data.get_worker_info() is not None:
            return _FrameBatch(self, [int(i) for i in indices], rows)
        return self._samples([int(i) for i in indices], rows)

    def _samples(self, indices: list[int], rows: list[tuple[int, int, int]]) -> list[dict[str, Any]]:
        images = read_frames_batch([(self._episode(k), [f"views/{v}/{key}" for key in self.keys], t)
                                    for k, v, t in rows])
        batch = []
        for i, (k, v, t), got in zip(indices, rows, images, strict=True):
            s = self._frame(k, str(v), t)
            s.update({key: (img.astype(np.int64) if key == "segmentation" else img)
                      for key, img in zip(self.keys, got.values(), strict=True)})
            s.update(self._identity(k, str(v), t, i))
            batch.append(_to_tensors(s))
        return batch


class _FrameBatch(Sequence):
    """A FrameDataset batch in a DataLoader worker: reads as the list of samples (read when first needed), and
    `pack` decodes its images straight into a shared-memory slot (loaders/shm.py) beside the batch's other
    keys, so a frame-view's 2.8 MB are written once in the worker instead of decoded, stacked and packed."""

    def __init__(self, ds: FrameDataset, indices: list[int], rows: list[tuple[int, int, int]]):
        self.ds, self.indices, self.rows = ds, indices, rows
        self._list: list[dict[str, Any]] | None = None

    def _samples(self) -> list[dict[str, Any]]:
        if self._list is None:
            self._list = self.ds._samples(self.indices, self.rows)
        return self._list

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, Any]:  # type: ignore[override]
        return self._samples()[i]

    def pack(self) -> PackedBatch | None:
        """The collated batch in one shared-memory slot, images decoded in place (segmentation widened to
        int64 as the samples have it); None when no slot can be had or the views' image shapes differ."""
        ds = self.ds
        names = {key: [f"views/{v}/{key}" for _, v, _ in self.rows] for key in ds.keys}
        shapes = {}
        for key in ds.keys:
            arrs = [ds._episode(k).array(n) for (k, _, _), n in zip(self.rows, names[key], strict=True)]
            if len({(a.shape[1:], a.dtype) for a in arrs}) != 1:
                return None
            shapes[key] = (arrs[0].shape[1:], np.dtype(np.int64) if key == "segmentation" else arrs[0].dtype,
                           arrs[0].dtype)
        head, ident = [], []
        for i, (k, v, t) in zip(self.indices, self.rows, strict=True):
            head.append(_to_tensors(ds._frame(k, str(v), t)))
            ident.append(_to_tensors(ds._identity(k, str(v), t, i)))
        head_c, ident_c = collate(head), collate(ident)
        B = len(self.rows)
        tensors = {k: v.contiguous() for k, v in (*head_c.items(), *ident_c.items()) if isinstance(v, torch.Tensor)}
        layout, offset = _packed_layout(tensors)
        image_at = {}
        for key, (shape, out_dtype, _) in shapes.items():
            n = int(np.prod(shape, dtype=np.int64)) * out_dtype.itemsize
            image_at[key] = (offset, n)
            layout.append((key, torch.from_numpy(np.empty(0, out_dtype)).dtype, (B, *shape), offset))
            offset += -(-n * B // 8) * 8
        got = shm.take(offset)
        if got is None:
            return None
        ref, buffer = got
        _write_packed(buffer, layout[:len(tensors)], tensors)
        reads = []
        for b, (k, _, t) in enumerate(self.rows):
            out = {}
            for key, (shape, out_dtype, stored) in shapes.items():
                at, n = image_at[key]
                if out_dtype == stored:
                    out[names[key][b]] = buffer[at + b * n:at + (b + 1) * n].view(stored).reshape(shape)
            reads.append((ds._episode(k), [names[key][b] for key in ds.keys], t, out))
        for b, got_b in enumerate(read_frames_batch(reads)):
            for key, (shape, out_dtype, stored) in shapes.items():
                if out_dtype != stored:  # segmentation: int16 in the store, int64 in the sample
                    at, n = image_at[key]
                    buffer[at + b * n:at + (b + 1) * n].view(out_dtype).reshape(shape)[...] = got_b[names[key][b]]
        other = {k: v for d in (head_c, ident_c) for k, v in d.items() if k not in tensors}
        order = [*head_c, *ds.keys, *ident_c]
        packed = PackedBatch(buffer, layout, other, order)
        packed._slot_out = ref
        return packed


class SequenceDataset(PointCloudDataset):
    """Windows of frames around every (episode, view, frame): frame offsets `window` like LeRobot's
    delta_timestamps, clamped at the episode's edges, with `window_valid [W]` False where clamped."""

    def __init__(self, path: str | os.PathLike, split: str = "train", version: str | None = None,
                 categories: Sequence[str] | None = None, window: Sequence[int] = (-8, 0, 8),
                 keys: Sequence[str] | None = None, depth: str = "stereo", points: int = 1024, **kw: Any):
        super().__init__(path, split, version, categories, depth, points, **kw)
        self.window = np.asarray(window, dtype=np.int64)
        self.keys = tuple(keys) if keys is not None else None
        self._images_for = tuple(k for k in (self.keys or ()) if k in IMAGE_KEYS)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        k, v, t = (int(x) for x in self.samples[idx])
        n = self.index.episodes[k].n_frames
        frames = np.clip(t + self.window, 0, n - 1)
        steps = [self._frame(k, str(v), int(f)) for f in frames]
        if self.transform is not None:
            # One augmentation for the whole window: every step gets a generator in the same state, and turns
            # about the anchor frame's centroid, so the window moves as one rigid scene.
            anchor = int(np.flatnonzero(self.window == 0)[0]) if (self.window == 0).any() else 0
            center = steps[anchor]["points"].astype(np.float64).mean(0)
            for st in steps:
                st["_center"] = center
            steps = [self.transform(st, self._rng(idx)) for st in steps]
        if self._images_for:
            ep = self._episode(k)
            images = ep.read_frames([f"views/{v}/{key}" for key in self._images_for], [int(f) for f in frames])
            for i, st in enumerate(steps):
                for key, stack in zip(self._images_for, images.values(), strict=True):
                    st[key] = stack[i]
        names = [x for x in steps[0] if not x.startswith("_") and (self.keys is None or x in self.keys)]
        s: dict[str, Any] = {x: np.stack([st[x] for st in steps]) for x in names}
        s["window_frames"] = frames
        s["window_valid"] = (t + self.window >= 0) & (t + self.window <= n - 1)
        s.update(self._identity(k, str(v), t, idx))
        return _to_tensors(s)


def collate(batch: Sequence[dict[str, Any]] | SampleBatch) -> dict[str, Any]:
    """Stack samples of mixed categories: per-part keys padded to the batch's largest P (part_valid False),
    per-joint keys to its largest J (joint_valid False); strings become lists. A `SampleBatch` is already
    collated."""
    if isinstance(batch, SampleBatch):
        return batch.collated
    out: dict[str, Any] = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if not isinstance(vals[0], torch.Tensor):
            out[key] = vals
            continue
        axis = None
        if key in PER_PART or key in PER_JOINT:
            axis = vals[0].dim() - 1 - PER_PART.get(key, 0)
        if axis is not None and len({v.shape[axis] for v in vals}) > 1:
            n = max(v.shape[axis] for v in vals)
            padded = []
            for v in vals:
                shape = list(v.shape)
                shape[axis] = n - v.shape[axis]
                padded.append(torch.cat([v, torch.zeros(shape, dtype=v.dtype)], dim=axis))
            vals = padded
        out[key] = torch.stack(vals)
    return out


def _packed_layout(tensors: dict[str, torch.Tensor], offset: int = 0) -> tuple[list, int]:
    """(key, dtype, shape, byte offset) of each tensor in one buffer, 8-byte aligned from `offset`; and the
    offset after the last."""
    layout = []
    for k, v in tensors.items():
        layout.append((k, v.dtype, tuple(v.shape), offset))
        offset += -(-v.numel() * v.element_size() // 8) * 8
    return layout, offset


def _write_packed(buffer: np.ndarray, layout: list, tensors: dict[str, torch.Tensor]) -> None:
    """Copy each tensor into `buffer` (uint8) at its layout offset."""
    for (_, _, _, at), v in zip(layout, tensors.values(), strict=True):
        n = v.numel() * v.element_size()
        if n:
            buffer[at:at + n] = v.reshape(-1).view(torch.uint8).numpy()


class PackedBatch:
    """A collated batch as one uint8 buffer plus its layout, so that a worker sends one buffer per batch: a
    shared-memory slot that the receiving process hands back after `unpack` (loaders/shm.py), or, with none
    to have, a torch buffer."""

    def __init__(self, buffer: np.ndarray, layout: list[tuple[str, torch.dtype, tuple[int, ...], int]],
                 other: dict[str, Any], order: list[str], slot: shm.SlotRef | None = None):
        self.buffer, self.layout, self.other, self.order = buffer, layout, other, order
        self._slot = slot  # set in the receiving process, released there
        self._slot_out: shm.SlotRef | None = None  # set in the sending worker

    @classmethod
    def pack(cls, batch: dict[str, Any]) -> PackedBatch:
        """Copy the batch's tensors into one buffer, each at an 8-byte aligned offset."""
        tensors = {k: v.contiguous() for k, v in batch.items() if isinstance(v, torch.Tensor)}
        layout, offset = _packed_layout(tensors)
        got = shm.take(offset) if torch.utils.data.get_worker_info() is not None else None
        buffer = got[1] if got is not None else np.empty(offset, dtype=np.uint8)
        _write_packed(buffer, layout, tensors)
        packed = cls(buffer, layout, {k: v for k, v in batch.items() if k not in tensors}, list(batch))
        packed._slot_out = got[0] if got is not None else None
        return packed

    def __reduce__(self):
        if self._slot_out is not None:
            return (_packed_from_slot, (self._slot_out, self.layout, self.other, self.order))
        return (_packed_from_tensor, (torch.from_numpy(self.buffer), self.layout, self.other, self.order))

    def unpack(self) -> dict[str, Any]:
        """The batch again, without a copy: each tensor is a numpy view of the buffer, with a storage of its own
        (`torch.from_numpy`; views of one torch buffer as different dtypes could not be saved with torch.save).
        A slot's buffer is leased (`shm.lease`): the slot goes back to its worker when the batch's last tensor
        is gone. (The copy this replaces cost ~0.64 ms of the main process's time a 2.8 MB frame-view,
        docs/benchmarks.md "Store".) Unpack once: the batch owns the buffer from then on."""
        if self.buffer is None:
            raise RuntimeError("this batch was unpacked already (its buffer belongs to the first unpack)")
        out = dict(self.other)
        if self._slot is not None:
            ref, self._slot = self._slot, None
            flat = shm.lease(ref)
        else:
            flat = self.buffer
        self.buffer = None
        for k, dtype, shape, at in self.layout:
            np_dtype = torch.empty((), dtype=dtype).numpy().dtype
            n = int(np.prod(shape, dtype=np.int64)) * np_dtype.itemsize
            out[k] = torch.from_numpy(flat[at:at + n].view(np_dtype).reshape(shape))
        return {k: out[k] for k in self.order}

    def _hand_back(self) -> None:
        if self._slot is not None:
            ref, self._slot, self.buffer = self._slot, None, None
            shm.release(ref)

    def __del__(self) -> None:
        self._hand_back()

    def pin_memory(self) -> dict[str, Any]:
        """For DataLoader(pin_memory=True): the batch, pinned."""
        from torch.utils.data._utils.pin_memory import pin_memory

        return pin_memory(self.unpack())


def _packed_from_slot(ref: shm.SlotRef, layout: list, other: dict[str, Any], order: list[str]) -> PackedBatch:
    return PackedBatch(shm.attach(ref), layout, other, order, slot=ref)


def _packed_from_tensor(buffer: torch.Tensor, layout: list, other: dict[str, Any], order: list[str]) -> PackedBatch:
    return PackedBatch(buffer.numpy(), layout, other, order)


def collate_packed(batch: list[dict[str, Any]] | SampleBatch) -> dict[str, Any] | PackedBatch | SampleBatch:
    """`collate`, but in a DataLoader worker the batch leaves as one buffer: a `SampleBatch` as its rows (the
    receiving process views its keys out), a list of samples packed by `PackedBatch`."""
    if torch.utils.data.get_worker_info() is None:
        return collate(batch)
    if isinstance(batch, SampleBatch):
        batch.to_shared()
        return batch
    if isinstance(batch, _FrameBatch):
        packed = batch.pack()
        if packed is not None:
            return packed
    return PackedBatch.pack(collate(batch))


class _UnpackingLoader(torch.utils.data.DataLoader):
    """A DataLoader whose iterator unpacks `PackedBatch`es from its workers."""

    def __iter__(self):
        for batch in super().__iter__():
            if isinstance(batch, PackedBatch):
                yield batch.unpack()
            elif isinstance(batch, SampleBatch):
                yield batch.collated
            else:
                yield batch
