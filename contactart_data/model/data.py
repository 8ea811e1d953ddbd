"""The samples a model trains and evaluates on, held in memory as stacked tensors.

One category's split of `train5` is ~1100 point clouds of 1024 points (~40 MB as float32): read once through
`PointCloudDataset` (~3 s at the loaders' ~370 samples/s here), then batches are index gathers, so data loading
costs nothing next to a ~1 s training step on 2 cores (benchmarks/model_bench.py measures the ratio).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from contactart_data.conventions.labelsets import pointcloud_set_name
from contactart_data.conventions.seeds import stable_rng
from contactart_data.conventions.slots import SEG_FIRST_PART, slot_names
from contactart_data.errors import ContactArtError
from contactart_data.loaders import PointCloudDataset
from contactart_data.model.geometry import box_from_extents

# The sample keys a model uses (docs/loaders.md gives shapes, frames and units), and those `RotateUp` needs
# besides them to move a sample consistently.
KEYS = ("points", "seg_slot", "nocs", "part_rot", "part_rot6d", "slot_valid", "slot_visible", "part_nocs_scale",
        "part_nocs_trans", "nocs_box", "part_center", "boxes", "n_valid", "contact", "contact_dist", "contact_exact")
AUGMENT_KEYS = ("up", "part_trans", "part_scale", "part_extents", "box_center", "nocs_center", "joint_type",
                "joint_axis", "joint_pivot", "hand_joints", "hand_pose", "hand_shape", "hand_trans")
IDS = ("episode_id", "instance_id", "view", "frame")


@dataclass
class Samples:
    """Stacked samples of one category: `tensors[key]` has a leading axis S; `ids` the identity columns."""

    category: str
    tensors: dict[str, torch.Tensor]
    ids: dict[str, list[Any]]
    dataset: dict[str, Any]           # path, snapshot_id, version, split, label set, hand_model, instances
    _wrists: dict[bytes, np.ndarray] = field(default_factory=dict, repr=False, compare=False)  # rest wrist by shape

    def __len__(self) -> int:
        return len(self.tensors["points"])

    def batch(self, idx: torch.Tensor | np.ndarray | list[int], rotate_up: float = 0.0,
              seed: tuple[int | str, ...] = ()) -> dict[str, torch.Tensor]:
        """The samples at idx, stacked. With `rotate_up` > 0 (radians), each is turned about the world up axis
        by the loaders' `RotateUp(rotate_up)` (points, poses, boxes and targets together), its generator seeded
        by `stable_rng(*seed, position in the batch)`."""
        idx = torch.as_tensor(idx, dtype=torch.long)
        out = {k: v[idx] for k, v in self.tensors.items()}
        if rotate_up > 0:
            from contactart_data.loaders import RotateUp
            from contactart_data.loaders.transforms import TURNED_KEYS, turn_about_up

            # One vectorised turn of the whole batch (the per-sample RotateUp loop cost ~49 ms of a ~400 ms
            # step here: docs/benchmarks.md, "Model"); the angles are RotateUp's draws, sample by sample.
            turn = RotateUp(rotate_up)
            angles = np.array([turn.angle(stable_rng(*seed, i)) for i in range(len(idx))])
            moved = {k: out[k].numpy().copy() for k in TURNED_KEYS if k in out}
            centers = moved["points"].astype(np.float64).mean(1)
            turn_about_up(moved, angles, centers, self._rest_wrists(out["hand_shape"]))
            for k, v in moved.items():
                out[k] = torch.from_numpy(np.ascontiguousarray(v))
        return out

    def _rest_wrists(self, shapes: torch.Tensor) -> np.ndarray:
        """The rest wrist J0 [B, 3] of each hand shape [B, 10], from the dataset's hand model (one per shape)."""
        from contactart_data.loaders.transforms import rest_wrist

        out = []
        for shape in shapes.numpy():
            key = shape.tobytes()
            if key not in self._wrists:
                self._wrists[key] = rest_wrist({"_hand_model": self.dataset["hand_model"], "hand_shape": shape})
            out.append(self._wrists[key])
        return np.stack(out)

    def subset(self, n: int) -> Samples:
        """n samples evenly strided over the split (all when n >= len)."""
        if n >= len(self):
            return self
        idx = torch.from_numpy(np.linspace(0, len(self) - 1, n).round().astype(np.int64))
        return Samples(self.category, {k: v[idx] for k, v in self.tensors.items()},
                       {k: [v[i] for i in idx.tolist()] for k, v in self.ids.items()}, self.dataset)


def load_samples(path: str, category: str, split: str, *, version: str | None, depth: str = "stereo",
                 points: int = 1024, threshold: float = 0.005, progress: bool = False) -> Samples:
    """Read every (episode, view, frame) of `category` in `split` of the store at `path` into memory."""
    ds = PointCloudDataset(path, split=split, version=version, categories=[category], depth=depth,
                           points=points, threshold=threshold)
    if len(ds) == 0:
        raise ContactArtError(f"{path} at {version or 'main'} has no {category} samples in split {split!r} "
                              f"(instances per split: `contactart info {path}`)")
    cols: dict[str, list] = {k: [] for k in KEYS + AUGMENT_KEYS}
    ids: dict[str, list] = {k: [] for k in IDS}
    loader = ds.dataloader(batch_size=64, shuffle=False, num_workers=0)
    it = loader
    if progress:
        from rich.progress import track

        it = track(loader, description=f"reading {category} {split}", total=len(loader), transient=True)
    for batch in it:
        for k in cols:
            cols[k].append(batch[k])
        for k in IDS:
            v = batch[k]
            ids[k].extend(v.tolist() if torch.is_tensor(v) else list(v))
    tensors = {k: torch.cat(v) for k, v in cols.items()}
    meta = {"path": str(path), "snapshot_id": ds.snapshot_id, "version": version, "split": split,
            "label_set": pointcloud_set_name("*", depth, points, threshold), "depth": depth, "points": points, "threshold": threshold,
            "hand_model": ds.index.hand_model, "instances": list(ds.instances),
            "slots": list(slot_names(category))}
    return Samples(category, tensors, ids, meta)


def valid_points(tensors: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, N) bool: the first n_valid points of each cloud (the rest repeat them)."""
    n = tensors["points"].shape[1]
    return torch.arange(n, device=tensors["points"].device)[None] < tensors["n_valid"][:, None]


def true_contacts(tensors: dict[str, torch.Tensor], radius: float | None) -> torch.Tensor:
    """(B, N) bool: the ground-truth contact map of the valid points. radius None: the label set's `contact`
    (object points within its threshold of the hand surface); else the object points (`seg_slot` >= 2) whose
    clean point lies within `radius` m of the hand surface (`contact_dist`), a wider contact region than the
    label set's without relabelling. `contact_dist` is exact only up to the set's `contact_exact` (a lower bound
    beyond it), so a radius past that is refused: it would call points far from the hand in contact."""
    valid = valid_points(tensors)
    if radius is None:
        return tensors["contact"] & valid
    check_contact_radius(tensors, radius)
    on_object = tensors["seg_slot"] >= SEG_FIRST_PART
    return on_object & (tensors["contact_dist"].float() < radius) & valid


def check_contact_radius(tensors: dict[str, torch.Tensor], radius: float | None) -> None:
    """Refuse (one-line ContactArtError) a contact radius beyond the range within which the samples' label sets
    give exact `contact_dist` (`contact_exact`, (B,) m); radius None (the stored `contact` labels) always passes."""
    exact = tensors.get("contact_exact")
    if radius is not None and exact is not None and len(exact) and radius > float(exact.min()) + 1e-6:
        raise ContactArtError(
            f"contact.radius {radius:g} m is beyond the {float(exact.min()):g} m within which this label set's "
            f"contact_dist is exact (a lower bound beyond): relabel the dataset with this version of contactart_data "
            f"(`contactart run RECIPE --out NEW_FOLDER`), or set contact.radius <= {float(exact.min()):g}")


def mean_nocs_box(samples: Samples) -> torch.Tensor:
    """(P, 8, 3): the mean NOCS box corners of each slot over the distinct instances of the samples (the
    canonical box given to unseen instances; model-spec §1.4 option c). A slot no instance has: the unit cube."""
    boxes, valid = samples.tensors["nocs_box"], samples.tensors["slot_valid"]
    inst = np.array(samples.ids["instance_id"])
    _, first = np.unique(inst, return_index=True)
    b, v = boxes[first].double(), valid[first].double()                 # one row per instance
    n = v.sum(0)                                                         # (P,)
    mean = (b * v[..., None, None]).sum(0) / n.clamp_min(1)[..., None, None]
    unit = box_from_extents(torch.ones(3, dtype=torch.float64))
    return torch.where((n > 0)[:, None, None], mean, unit).float()
