"""Opt-in, seeded augmentations of point-cloud samples: jitter, rotation about the up axis, dropout.

A transform is called as `t(sample, rng)` on the numpy sample (before conversion to tensors), with a
`numpy.random.Generator` seeded from (dataset seed, epoch, sample index): the same sample gets the same
augmentation in every worker layout.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from contactart_data.conventions.frames import axis_angle_to_matrix
from contactart_data.errors import ContactArtError
from contactart_data.hand.rotations import axis_angle_to_matrix_np, matrix_to_axis_angle_np
from contactart_data.loaders.targets import set_pose_targets

Sample = dict[str, Any]


def rest_wrist(sample: Sample) -> np.ndarray:
    """The rest wrist J0 [3] of the sample's hand shape, posed with the hand model its dataset was recorded with
    (`_hand_model`, set by the contactart datasets): the centre MANO's global rotation turns about."""
    from contactart_data.hand import load_hand_model_for
    from contactart_data.hand import rest_wrist as model_rest_wrist

    if "_hand_model" not in sample:
        raise ContactArtError("this transform needs the sample's hand model (key _hand_model, set by the "
                              "contactart datasets); apply it through PointCloudDataset(transform=...)")
    model = load_hand_model_for(sample["_hand_model"], where="this sample's dataset")
    return model_rest_wrist(model, sample["hand_shape"])


class Compose:
    """Apply transforms in order."""

    def __init__(self, transforms: Sequence[Callable[[Sample, np.random.Generator], Sample]]):
        self.transforms = list(transforms)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """Apply every transform with the same generator."""
        for t in self.transforms:
            sample = t(sample, rng)
        return sample


class Jitter:
    """Gaussian noise on `points` (sigma, clipped at `clip`, metres); labels and GT unchanged."""

    def __init__(self, sigma: float = 0.002, clip: float = 0.01):
        self.sigma, self.clip = sigma, clip

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """Jitter the points."""
        noise = np.clip(rng.normal(0.0, self.sigma, sample["points"].shape), -self.clip, self.clip)
        sample["points"] = (sample["points"] + noise).astype(np.float32)
        return sample


class Dropout:
    """Replace a random share (up to `max_ratio`) of the points by copies of the first kept point (N stays)."""

    def __init__(self, max_ratio: float = 0.2):
        self.max_ratio = max_ratio

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """Drop points; every per-point key is replaced consistently."""
        n = sample["points"].shape[0]
        drop = rng.random(n) < rng.uniform(0.0, self.max_ratio)
        if drop.all() or not drop.any():
            return sample
        keep = np.flatnonzero(~drop)[0]
        for key in ("points", "seg", "nocs", "contact", "contact_dist", "pixel"):
            if key in sample:
                sample[key] = sample[key].copy()
                sample[key][drop] = sample[key][keep]
        return sample


class RotateUp:
    """Rotate the scene about the world up axis (`up`, in the camera frame) through the cloud's centroid (or the
    sample's `_center`, which SequenceDataset sets to its anchor frame's centroid so a window turns as one), by an
    angle uniform in [-max_angle, max_angle] rad: points, part poses, boxes, joint axes and pivots and the hand
    move together, and the pose targets (`part_rot6d`, `part_nocs_trans`, `part_center`) are recomputed from the
    moved poses. NOCS, scales, `nocs_box`, joint states and qpos are invariant; `intrinsics`, `extrinsics`,
    `pixel` and `crop` no longer describe the rotated points. The math is `turn_about_up`'s, which a model's
    batch assembly calls on a whole batch at once."""

    def __init__(self, max_angle: float = np.pi):
        self.max_angle = max_angle

    def angle(self, rng: np.random.Generator) -> float:
        """The draw of one sample's angle (rad)."""
        return rng.uniform(-self.max_angle, self.max_angle)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """Rotate points and GT consistently."""
        angle = self.angle(rng)
        c = np.asarray(sample.get("_center", sample["points"].astype(np.float64).mean(0)), dtype=np.float64)
        keys = [k for k in TURNED_KEYS if k in sample]
        batch = {k: np.asarray(sample[k])[None] for k in keys}
        turn_about_up(batch, np.array([angle]), c[None], rest_wrist(sample)[None])
        for k in keys:
            sample[k] = batch[k][0]
        return sample


# The keys `turn_about_up` reads or writes.
TURNED_KEYS = ("up", "points", "part_rot", "part_trans", "boxes", "slot_valid", "joint_type", "joint_axis",
               "joint_pivot", "hand_joints", "hand_pose", "hand_trans", "part_scale", "box_center", "part_extents",
               "nocs_center", "part_rot6d", "part_nocs_scale", "part_nocs_trans", "nocs_box", "part_center")


def turn_about_up(s: Sample, angles: np.ndarray, centers: np.ndarray, wrists: np.ndarray) -> Sample:
    """Samples with a leading batch axis B (numpy: `points` [B, N, 3], `part_rot` [B, P, 3, 3], ...), sample b
    turned by `angles[b]` rad about its `up` [B, 3] through `centers[b]` [B, 3] (camera frame, m); `wrists`
    [B, 3] is the rest wrist J0 of each sample's hand shape (`rest_wrist`). In place; returns `s`.

    Every moved point x becomes R (x - c) + c, every rotation R_part becomes R R_part; padded slots stay zero.
    MANO: x = Rg (v - J0) + J0 + t, so rotating x gives Rg' = R Rg and t' = R (J0 + t - c) + c - J0."""
    R = axis_angle_to_matrix(s["up"], angles)  # [B, 3, 3]
    Rt = R.transpose(0, 2, 1)
    c = np.asarray(centers, dtype=np.float64)
    valid = s["slot_valid"]

    def move(p: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        flat = p.astype(np.float64).reshape(len(p), -1, 3)
        out = ((flat - c[:, None]) @ Rt + c[:, None]).reshape(p.shape)
        if keep is not None:  # padded slots stay zero
            out = np.where(keep.reshape(keep.shape + (1,) * (out.ndim - keep.ndim)), out, 0.0)
        return out.astype(np.float32)

    s["points"] = move(s["points"])
    s["part_rot"] = np.where(valid[..., None, None], R[:, None] @ s["part_rot"].astype(np.float64), 0.0
                             ).astype(np.float32)
    s["part_trans"] = move(s["part_trans"], valid)
    s["boxes"] = move(s["boxes"], valid)
    moving = s["joint_type"] != 0
    s["joint_axis"] = (s["joint_axis"].astype(np.float64) @ Rt).astype(np.float32)
    s["joint_pivot"] = move(s["joint_pivot"], moving)
    s["hand_joints"] = move(s["hand_joints"])
    set_pose_targets(s)
    j0 = np.asarray(wrists, dtype=np.float64)
    pose = s["hand_pose"].astype(np.float64).copy()
    pose[:, :3] = matrix_to_axis_angle_np(R @ axis_angle_to_matrix_np(pose[:, :3]))
    s["hand_pose"] = pose.astype(np.float32)
    s["hand_trans"] = ((R @ (j0 + s["hand_trans"] - c)[..., None])[..., 0] + c - j0).astype(np.float32)
    return s
