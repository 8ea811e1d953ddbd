"""Rotation conversions shared by the layer, the fitter and SimHand (torch for gradients, scipy for read-back)."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle [..., 3] -> rotation matrices [..., 3, 3], smooth (and differentiable) at zero."""
    theta2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = theta2 < 1e-12
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(safe2)
    # Taylor series below ~1e-6 rad keeps the gradient finite where |aa| = 0.
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def euler_xyz_to_matrix(e: torch.Tensor) -> torch.Tensor:
    """Intrinsic XYZ Euler angles [..., 3] -> R = Rx(e0) @ Ry(e1) @ Rz(e2), the SimHand joint chain order."""
    cx, cy, cz = torch.cos(e).unbind(-1)
    sx, sy, sz = torch.sin(e).unbind(-1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1)
    shape = (*e.shape[:-1], 3, 3)
    return rx.reshape(shape) @ ry.reshape(shape) @ rz.reshape(shape)


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """Continuous 6D rotation (two columns, Gram-Schmidt) [..., 6] -> [..., 3, 3]."""
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], -1)


def matrix_to_axis_angle_np(r: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> axis-angle [..., 3] (float64, robust near 0 and pi)."""
    r = np.asarray(r, dtype=np.float64)
    return Rotation.from_matrix(r.reshape(-1, 3, 3)).as_rotvec().reshape(*r.shape[:-2], 3)


def axis_angle_to_matrix_np(aa: np.ndarray) -> np.ndarray:
    """Axis-angle [..., 3] -> rotation matrices [..., 3, 3] (float64)."""
    aa = np.asarray(aa, dtype=np.float64)
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(*aa.shape[:-1], 3, 3)


def axis_angle_to_euler_xyz_np(aa: np.ndarray) -> np.ndarray:
    """Axis-angle [..., 3] -> intrinsic XYZ Euler angles [..., 3] with the middle angle in [-pi/2, pi/2]."""
    aa = np.asarray(aa, dtype=np.float64)
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_euler("XYZ").reshape(aa.shape)


def euler_xyz_to_axis_angle_np(e: np.ndarray) -> np.ndarray:
    """Intrinsic XYZ Euler angles [..., 3] -> axis-angle [..., 3]."""
    e = np.asarray(e, dtype=np.float64)
    return Rotation.from_euler("XYZ", e.reshape(-1, 3)).as_rotvec().reshape(e.shape)
