"""Fit hand parameters to 3D keypoints (e.g. lifted MediaPipe landmarks) with torch autograd and L-BFGS.

Per frame the unknowns are the global rotation (6D), translation, 15 x 3 finger Euler angles (the JOINT_LIMITS
chain) and, on the first frame only, the 10 shape values. The objective is

    mean_k |kp_k - target_k|^2 (mm^2)
    + w_limit  * sum(hinge(euler outside joint_limits(side))^2)        (rad^2)
    + w_prior  * sum(euler^2)                                    (keeps unobservable twists at rest)
    + w_shape  * |shape|^2
    + w_smooth * (mean_j |50 mm (euler_j - prev)|^2 + |trans - prev|^2 (mm^2) + |50 mm (R - R_prev)|_F^2)
                                                                 (sequences only; all terms in mm^2 like the data)

The root starts from a Kabsch fit of the palm keypoints (exact when the palm is rigid, as in MANO); each later
frame warm-starts from, and is smoothed toward, the constant-velocity prediction from the two previous solutions
(just the previous one for the second frame).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from contactart_data.errors import HandModelError
from contactart_data.hand.layer import HandLayer
from contactart_data.hand.limits import joint_limits
from contactart_data.hand.model import HandModel
from contactart_data.hand.rotations import (
    axis_angle_to_euler_xyz_np,
    axis_angle_to_matrix_np,
    euler_xyz_to_axis_angle_np,
    euler_xyz_to_matrix,
    matrix_to_axis_angle_np,
    rot6d_to_matrix,
)

PALM_KEYPOINTS = (0, 1, 5, 9, 13, 17)  # wrist, thumb1 and the four finger roots: rigid with the wrist


class FitResult(NamedTuple):
    """Fitted parameters: pose [48] or [T,48] axis-angle, shape [10], trans [3] or [T,3]."""

    pose: np.ndarray
    shape: np.ndarray
    trans: np.ndarray


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, b minimising |R src + b - dst|."""
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


def fit_to_keypoints(
    keypoints_3d: np.ndarray,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    shape: np.ndarray | None = None,
    *,
    model: HandModel | None = None,
    layer: HandLayer | None = None,
    w_limit: float = 1e3,
    w_prior: float = 1e-3,
    w_shape: float = 1e-2,
    w_smooth: float = 0.5,
    max_iter: int = 100,
    dtype: torch.dtype = torch.float64,
) -> FitResult:
    """Fit (pose, shape, trans) to keypoints [21,3] or a sequence [T,21,3] in metres; init = (pose[48], trans[3])."""
    kp = np.asarray(keypoints_3d, dtype=np.float64)
    single = kp.ndim == 2
    if single:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[1:] != (21, 3):
        raise HandModelError(f"keypoints must be [21, 3] or [T, 21, 3], got {tuple(np.shape(keypoints_3d))}")
    if not np.all(np.isfinite(kp)):
        raise HandModelError("keypoints hold NaN or inf")
    if layer is None or layer.v_template.dtype != dtype:
        # A new layer rather than layer.to(dtype), which would convert the caller's module in place.
        device = layer.v_template.device if layer is not None else "cpu"
        layer = HandLayer(layer.model if layer is not None else model, dtype=dtype).to(device)
    fixed_shape = shape is not None
    beta = np.zeros(10) if shape is None else np.asarray(shape, dtype=np.float64).reshape(10)

    poses, transes = [], []
    limits = joint_limits(layer.model.side)
    prev = prev2 = None
    if init is not None:
        pose0, trans0 = (np.asarray(x, dtype=np.float64) for x in init)
        prev_euler = axis_angle_to_euler_xyz_np(pose0.reshape(16, 3)[1:])
        prev = (axis_angle_to_matrix_np(pose0[:3]), trans0.reshape(3), prev_euler)
    for t in range(len(kp)):
        if prev is None:
            euler0 = np.zeros((15, 3))
            opts = {"dtype": dtype, "device": layer.v_template.device}
            rest = layer(
                rotmats=_rotmats(torch.eye(3, **opts), torch.zeros(15, 3, **opts)),
                shape=torch.tensor(beta[None], **opts),
                return_vertices=False,
            )
            rest_kp = rest.keypoints[0].detach().cpu().numpy()
            r0, b = _kabsch(rest_kp[list(PALM_KEYPOINTS)], kp[t][list(PALM_KEYPOINTS)])
            j0 = rest.joints[0, 0].detach().cpu().numpy()
            trans0 = b - j0 + r0 @ j0
        elif prev2 is None:
            r0, trans0, euler0 = prev
        else:
            # Constant-velocity prediction: both the warm start and the smoothness anchor, so motion does not lag.
            r0 = prev[0] @ prev2[0].T @ prev[0]
            trans0 = 2.0 * prev[1] - prev2[1]
            euler0 = np.clip(2.0 * prev[2] - prev2[2], limits[1:, :, 0], limits[1:, :, 1])
        smooth = (euler0, trans0) if prev is not None and len(kp) > 1 else None
        rot, trans_t, euler, beta = _fit_frame(
            layer, kp[t], r0, trans0, euler0, beta, not fixed_shape and t == 0, smooth,
            (w_limit, w_prior, w_shape, w_smooth), max_iter,
        )  # fmt: skip
        poses.append(
            np.concatenate([matrix_to_axis_angle_np(rot), euler_xyz_to_axis_angle_np(euler).ravel()])
        )
        transes.append(trans_t)
        prev2 = prev if t > 0 else None
        prev = (rot, transes[-1], euler)
    pose_out, trans_out = np.stack(poses), np.stack(transes)
    if single:
        return FitResult(pose_out[0], beta, trans_out[0])
    return FitResult(pose_out, beta, trans_out)


def _fit_frame(
    layer: HandLayer,
    target_np: np.ndarray,
    r0: np.ndarray,
    trans0: np.ndarray,
    euler0: np.ndarray,
    beta: np.ndarray,
    fit_beta: bool,
    smooth: tuple[np.ndarray, np.ndarray] | None,
    weights: tuple[float, float, float, float],
    max_iter: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One frame's L-BFGS solve from (r0, trans0, euler0); returns (rotation, trans, euler, shape)."""
    w_limit, w_prior, w_shape, w_smooth = weights
    opts = {"dtype": layer.v_template.dtype, "device": layer.v_template.device}
    limits = joint_limits(layer.model.side)
    target = torch.tensor(target_np, **opts)
    lo = torch.tensor(limits[1:, :, 0], **opts)
    hi = torch.tensor(limits[1:, :, 1], **opts)
    r6 = torch.tensor(np.concatenate([r0[:, 0], r0[:, 1]]), **opts, requires_grad=True)
    tr0 = torch.tensor(trans0, **opts)
    tr_cm = torch.zeros(3, **opts, requires_grad=True)  # offset in cm: keeps the problem well scaled
    eu = torch.tensor(euler0, **opts, requires_grad=True)
    be = torch.tensor(beta, **opts, requires_grad=fit_beta)
    params = [r6, tr_cm, eu] + ([be] if fit_beta else [])
    eu_prev = torch.tensor(smooth[0], **opts) if smooth is not None else None
    tr_prev = torch.tensor(smooth[1], **opts) if smooth is not None else None
    rot_prev = torch.tensor(r0, **opts)
    opt = torch.optim.LBFGS(
        params,
        lr=1.0,
        max_iter=max_iter,
        tolerance_grad=1e-7,
        tolerance_change=1e-10,
        history_size=20,
        line_search_fn="strong_wolfe",
    )

    def closure() -> torch.Tensor:
        opt.zero_grad()
        tr = tr0 + 0.01 * tr_cm
        out = layer(
            rotmats=_rotmats(rot6d_to_matrix(r6), eu), shape=be[None], trans=tr[None], return_vertices=False
        )
        loss = ((out.keypoints[0] - target) * 1e3).pow(2).sum(-1).mean()  # mm^2
        loss = loss + w_limit * (torch.relu(lo - eu).pow(2).sum() + torch.relu(eu - hi).pow(2).sum())
        loss = loss + w_prior * eu.pow(2).sum() + w_shape * be.pow(2).sum()
        if eu_prev is not None:
            # In mm^2 like the data term: angles through a 50 mm lever, the root rotation likewise, trans in mm.
            step = (50.0 * (eu - eu_prev)).pow(2).sum(-1).mean() + ((tr - tr_prev) * 1e3).pow(2).sum()
            step = step + (50.0 * (rot6d_to_matrix(r6) - rot_prev)).pow(2).sum()
            loss = loss + w_smooth * step
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return (
            rot6d_to_matrix(r6).cpu().numpy(),
            (tr0 + 0.01 * tr_cm).cpu().numpy().copy(),
            eu.cpu().numpy().copy(),
            be.cpu().numpy().copy(),
        )


def _rotmats(root: torch.Tensor, euler: torch.Tensor) -> torch.Tensor:
    """[1, 16, 3, 3] from a root rotation and 15 finger Euler triples."""
    return torch.cat([root[None], euler_xyz_to_matrix(euler)], dim=0)[None]
