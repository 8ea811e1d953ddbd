"""Rigid poses as 4x4 matrices, quaternions in SAPIEN's (w, x, y, z) order, URDF roll-pitch-yaw.

Every function accepts numpy arrays; the point/pose functions also accept torch tensors.
"""

from __future__ import annotations

import numpy as np


def array_lib(x):
    """numpy, or torch when `x` is a torch tensor (so helpers serve both without importing torch)."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return np


def as_like(value, ref):
    """`value` as a float array of the same library (and torch device/dtype) as `ref`."""
    if array_lib(ref) is np:
        return np.asarray(value, dtype=np.float64)
    import torch

    dtype = ref.dtype if ref.is_floating_point() else torch.float64
    return torch.as_tensor(value, dtype=dtype, device=ref.device)


def transform_points(points, pose):
    """Apply 4x4 pose(s) (..., 4, 4) to points (..., N, 3): R p + t."""
    pose = as_like(pose, points)
    return points @ pose[..., :3, :3].mT + pose[..., None, :3, 3]


def invert_pose(pose):
    """Inverse of rigid 4x4 pose(s) (..., 4, 4)."""
    rot_t = pose[..., :3, :3].mT
    out = array_lib(pose).zeros_like(pose)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ pose[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def make_pose(rotation=None, translation=None) -> np.ndarray:
    """4x4 pose from a 3x3 rotation and a translation (either may be None)."""
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    if translation is not None:
        pose[:3, 3] = translation
    return pose


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a 3x3 rotation: Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_rpy(rot) -> np.ndarray:
    """Inverse of `rpy_to_matrix` (yaw, pitch in the principal range)."""
    rot = np.asarray(rot, dtype=np.float64)
    pitch = np.arcsin(-np.clip(rot[2, 0], -1.0, 1.0))
    if abs(rot[2, 0]) < 1 - 1e-9:
        roll = np.arctan2(rot[2, 1], rot[2, 2])
        yaw = np.arctan2(rot[1, 0], rot[0, 0])
    else:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = np.arctan2(-rot[0, 1], rot[1, 1])
    return np.array([roll, pitch, yaw])


def axis_angle_to_matrix(axis, angle) -> np.ndarray:
    """Rotation by `angle` radians about `axis` (normalised here), Rodrigues' formula: axis [3] and a scalar
    angle give [3, 3]; axes [..., 3] and angles [...] give [..., 3, 3]."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def quat_to_matrix(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z), SAPIEN's order, to a 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_pq(p, q) -> np.ndarray:
    """4x4 pose from position p and quaternion q (w, x, y, z), e.g. a `sapien.Pose`'s `.p`, `.q`."""
    return make_pose(quat_to_matrix(q), p)
