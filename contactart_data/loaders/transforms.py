"""Opt-in, seeded augmentations of point-cloud samples: jitter, rotation about the up axis, dropout.

A transform is called as `t(sample, rng)` on the numpy sample (before conversion to tensors), with a
`numpy.random.Generator` seeded from (dataset seed, epoch, sample index): the same sample gets the same
augmentation in every worker layout.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Sample = dict[str, Any]


def _axis_angle_to_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    return np.eye(3) if angle < 1e-12 else _axis_angle_to_matrix(v, angle)


def _matrix_to_rotvec(m: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(m).as_rotvec()


@functools.lru_cache(maxsize=256)
def _rest_wrist_cached(shape_bytes: bytes) -> tuple[float, float, float]:
    import torch

    from contactart_data.hand import HandLayer, load_hand_model

    shape = np.frombuffer(shape_bytes, dtype=np.float32).astype(np.float64)
    with torch.no_grad():
        out = HandLayer(load_hand_model(), dtype=torch.float64)(torch.zeros(1, 48, dtype=torch.float64),
                                                                torch.as_tensor(shape[None]))
    return tuple(float(x) for x in out.joints[0, 0])


def rest_wrist(hand_shape: np.ndarray) -> np.ndarray:
    """The MANO wrist joint J0 at zero pose for a shape (the centre MANO's global rotation turns about)."""
    return np.asarray(_rest_wrist_cached(np.asarray(hand_shape, np.float32).tobytes()), dtype=np.float64)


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
    """Rotate the scene about the world up axis (`up`, in the camera frame) through the cloud's centroid, by an
    angle uniform in [-max_angle, max_angle] rad: points, part poses, boxes and the hand move together. NOCS,
    scales and qpos are invariant; `intrinsics` and `pixel` no longer describe the rotated points."""

    def __init__(self, max_angle: float = np.pi):
        self.max_angle = max_angle

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """Rotate points and GT consistently."""
        angle = rng.uniform(-self.max_angle, self.max_angle)
        R = _axis_angle_to_matrix(np.asarray(sample["up"], np.float64), angle)
        c = sample["points"].astype(np.float64).mean(0)

        def move(p: np.ndarray) -> np.ndarray:
            return ((p.astype(np.float64) - c) @ R.T + c).astype(np.float32)

        sample["points"] = move(sample["points"])
        sample["part_rot"] = (R @ sample["part_rot"].astype(np.float64)).astype(np.float32)
        sample["part_trans"] = move(sample["part_trans"])
        sample["boxes"] = move(sample["boxes"])
        sample["hand_joints"] = move(sample["hand_joints"])
        # MANO: x = Rg (v - J0) + J0 + t, so rotating x gives Rg' = R Rg and t' = R (J0 + t - c) + c - J0.
        j0 = rest_wrist(sample["hand_shape"])
        pose = sample["hand_pose"].astype(np.float64).copy()
        pose[:3] = _matrix_to_rotvec(R @ _rotvec_to_matrix(pose[:3]))
        sample["hand_pose"] = pose.astype(np.float32)
        sample["hand_trans"] = (R @ (j0 + sample["hand_trans"] - c) + c - j0).astype(np.float32)
        return sample
