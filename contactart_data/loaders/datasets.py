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


def _open_store(path: str, snapshot_id: str):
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
    ):
        if depth not in ("stereo", "clean"):
            raise ContactArtError(f"depth must be 'stereo' or 'clean', got {depth!r}")
        if split not in (*SPLITS, "all") and split_file is None:
            raise ContactArtError(f"unknown split {split!r}; use train, val, test or all")
        self.path = str(Path(path))
        self.depth, self.points, self.threshold = depth, int(points), float(threshold)
        self.transform, self.seed, self.epoch, self.cache_sets = transform, int(seed), 0, int(cache_sets)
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
        self._readers: dict[int, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without store handles or caches: the receiving process reopens at the same snapshot."""
        state = self.__dict__.copy()
        state["_ds"], state["_pid"], state["_cache"], state["_readers"] = None, None, OrderedDict(), {}
        return state

    def _store(self):
        if self._ds is None or self._pid != os.getpid():  # never reuse a handle across a fork
            self._readers = {}
            self._ds = _open_store(self.path, self.snapshot_id)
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

    def _label_set(self, k: int, view: str) -> dict[str, np.ndarray]:
        """All frames of one label set, decoded once per process and kept in an LRU of `cache_sets` sets."""
        key = (k, view)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        ep = self._episode(k)
        name = self.index.label_sets[key]
        arrays = {a: ep.array(f"labels/{name}/{a}")[...] for a in self._set_arrays}
        self._cache[key] = arrays
        while len(self._cache) > self.cache_sets:
            self._cache.popitem(last=False)
        return arrays

    _set_arrays: tuple[str, ...] = PC_ARRAYS

    def _frame(self, k: int, view: str, t: int, with_points: bool) -> dict[str, Any]:
        e = self.index.episodes[k]
        arrays = self._label_set(k, view)
        P, J = self.max_parts[e.category], self.max_joints[e.category]
        Jn = e.n_joints
        s: dict[str, Any] = {}
        if with_points:
            s["points"] = arrays["points"][t]
            s["seg"] = arrays["seg"][t].astype(np.int64)
            s["nocs"] = arrays["nocs"][t]
            s["contact"] = arrays["contact"][t]
            s["contact_dist"] = arrays["contact_dist"][t].astype(np.float32)
            s["pixel"] = arrays["pixel"][t].astype(np.int64)
            s["n_valid"] = np.int64(arrays["valid"][t])

        def pad(x: np.ndarray, n: int, axis_len: int) -> np.ndarray:
            out = np.zeros((n, *x.shape[1:]), dtype=x.dtype)
            out[:axis_len] = x
            return out

        # Per-part keys in slot order: link l fills slot e.link_slots[l]; empty slots stay zero, slot_valid False.
        slot, link = e.link_slots[e.link_slots >= 0], np.flatnonzero(e.link_slots >= 0)

        def by_slot(x: np.ndarray) -> np.ndarray:
            out = np.zeros((P, *x.shape[1:]), dtype=x.dtype)
            out[slot] = x[link]
            return out

        if with_points:
            s["seg_slot"] = seg_to_slot(s["seg"], e.link_slots)
            n = int(s["n_valid"])
            s["slot_visible"] = np.isin(np.arange(P) + SEG_FIRST_PART, s["seg_slot"][:n])
        s["part_rot"] = by_slot(arrays["part_rot"][t])
        s["part_trans"] = by_slot(arrays["part_trans"][t])
        s["part_scale"] = by_slot(arrays["part_scale"][t])
        s["part_extents"] = by_slot(e.box_extents.astype(np.float32))
        s["box_center"] = by_slot(e.box_center.astype(np.float32))
        s["nocs_center"] = by_slot(e.nocs_center.astype(np.float32))
        s["boxes"] = by_slot(arrays["boxes"][t])
        s["slot_valid"] = by_slot(arrays["part_valid"].astype(bool))
        set_pose_targets(s)
        s.update(_joint_keys(e, by_slot, arrays["part_rot"][t], arrays["part_trans"][t], arrays["qpos"][t],
                             e.extrinsics[view]))
        s["crop"] = arrays["crop"][t].astype(np.int64)
        s["qpos"] = pad(arrays["qpos"][t], J, Jn)
        s["joint_valid"] = pad(np.ones(Jn, bool), J, Jn)
        s["hand_pose"] = arrays["hand_pose"][t]
        s["hand_shape"] = e.hand_shape
        s["hand_trans"] = arrays["hand_trans"][t]
        s["hand_joints"] = arrays["hand_keypoints"][t]
        s["intrinsics"] = e.intrinsics[view].astype(np.float32)
        s["extrinsics"] = e.extrinsics[view].astype(np.float32)
        s["up"] = e.extrinsics[view][:3, 2].astype(np.float32)  # world +z in the camera frame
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
        run icechunk, else forkserver (a forked worker of an icechunk-using process hangs in icechunk)."""
        kw.setdefault("collate_fn", collate)
        if kw.get("num_workers", 0) > 0 and "multiprocessing_context" not in kw:
            kw["multiprocessing_context"] = "forkserver" if icechunk_runtime_live() else "fork"
        return torch.utils.data.DataLoader(self, **kw)


def _joint_keys(e, by_slot: Callable, link_rot: np.ndarray, link_trans: np.ndarray, qpos: np.ndarray,
                extrinsics: np.ndarray) -> dict[str, np.ndarray]:
    """Per slot, the joint that moves the part, in the camera frame of this frame: its axis turns with the
    parent part (`part_rot` of the parent link, or the camera extrinsics for the object root)."""
    j = e.joints
    R_parent = np.where((j.parent >= 0)[:, None, None], link_rot[np.maximum(j.parent, 0)].astype(np.float64),
                        extrinsics[:3, :3])
    t_parent = np.where((j.parent >= 0)[:, None], link_trans[np.maximum(j.parent, 0)].astype(np.float64),
                        extrinsics[:3, 3])
    moving = j.kind != JOINT_NONE
    axis = np.where(moving[:, None], (R_parent @ j.axis[..., None])[..., 0], 0.0)
    pivot = np.where(moving[:, None], (R_parent @ j.origin[..., None])[..., 0] + t_parent, 0.0)
    q = np.where(j.qpos_index >= 0, qpos[np.maximum(j.qpos_index, 0)].astype(np.float64) - j.rest, 0.0)
    return {"joint_type": by_slot(j.kind), "joint_axis": by_slot(axis.astype(np.float32)),
            "joint_pivot": by_slot(pivot.astype(np.float32)), "joint_state": by_slot(q.astype(np.float32)),
            "joint_limits": by_slot(j.limits.astype(np.float32))}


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
        s = self._frame(k, str(v), t, with_points=True)
        s.update(self._identity(k, str(v), t, idx))
        return s

    def __getitem__(self, idx: int) -> dict[str, Any]:
        s = self.sample_numpy(idx)
        if self.transform is not None:
            s = self.transform(s, self._rng(idx))
        return _to_tensors(s)


class FrameDataset(_StoreDataset):
    """One sample per (episode, view, frame): images of the view, its camera, and the GT of the label set."""

    def __init__(self, path: str | os.PathLike, split: str = "train", version: str | None = None,
                 categories: Sequence[str] | None = None,
                 keys: Sequence[str] = ("rgb", "depth", "stereo_depth", "segmentation"),
                 depth: str = "stereo", points: int = 1024, **kw: Any):
        super().__init__(path, split, version, categories, depth, points, **kw)
        self.keys = tuple(keys)
        self._set_arrays = GT_ARRAYS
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

    def _images(self, k: int, view: str, t: int) -> dict[str, np.ndarray]:
        ep = self._episode(k)
        out = {}
        for key in self.keys:
            img = ep.array(f"views/{view}/{key}")[t]
            out[key] = img.astype(np.int64) if key == "segmentation" else img
        return out

    def __getitem__(self, idx: int) -> dict[str, Any]:
        k, v, t = (int(x) for x in self.samples[idx])
        s = self._frame(k, str(v), t, with_points=False)
        s.update(self._images(k, str(v), t))
        s.update(self._identity(k, str(v), t, idx))
        return _to_tensors(s)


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
        steps = [self._frame(k, str(v), int(f), with_points=True) for f in frames]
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
            for f, st in zip(frames, steps, strict=True):
                for key in self._images_for:
                    st[key] = ep.array(f"views/{v}/{key}")[int(f)]
        names = [x for x in steps[0] if not x.startswith("_") and (self.keys is None or x in self.keys)]
        s: dict[str, Any] = {x: np.stack([st[x] for st in steps]) for x in names}
        s["window_frames"] = frames
        s["window_valid"] = (t + self.window >= 0) & (t + self.window <= n - 1)
        s.update(self._identity(k, str(v), t, idx))
        return _to_tensors(s)


def collate(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples of mixed categories: per-part keys padded to the batch's largest P (part_valid False),
    per-joint keys to its largest J (joint_valid False); strings become lists."""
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
