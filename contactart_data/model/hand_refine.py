"""Hand refinement from predicted contacts (the paper's Sec 4.4, Eq 9), its initial hands and the hand metrics.

    L_CD = 1/V sum_{v in V} min_{c in C} |v - c|_2 + 1/K sum_{c in C} min_{v in V} |c - v|_2       (paper Eq 9)
    L    = w_chamfer L_CD
         + w_limit  sum hinge(euler outside hand.limits)^2                           (rad^2)
         + w_init   mean_k |kp_k - kp0_k|^2 / (5 cm)^2                               (stay near the initial hand)

V are the posed hand vertices (camera frame, m), C the K contact points. The unknowns are the global rotation
(6D), the translation and 15 x 3 finger Euler angles (hand.limits' chain); the shape stays at the initial
hand's. Frames are refined together in one batch, each with its own loss (their sum is minimised, so the
frames do not interact). A frame with fewer than `hand.min_contacts` contact points keeps its initial hand.

Shapes: B frames, V vertices, K contact points (padded, with a mask), 21 keypoints.
"""

from __future__ import annotations

import numpy as np
import torch

from contactart_data.conventions.seeds import stable_rng
from contactart_data.hand.layer import HandLayer
from contactart_data.hand.limits import joint_limits
from contactart_data.hand.rotations import (
    axis_angle_to_euler_xyz_np,
    axis_angle_to_matrix_np,
    euler_xyz_to_axis_angle_np,
    euler_xyz_to_matrix,
    matrix_to_axis_angle_np,
    rot6d_to_matrix,
)
from contactart_data.model.config import HandConfig

INIT_SIGMA = 0.05            # m: the keypoint displacement that costs w_init (our choice, ~ the init error)


def chamfer(verts: torch.Tensor, points: torch.Tensor, mask: torch.Tensor | None = None,
            terms: str = "two_way", margin: float = 0.0) -> torch.Tensor:
    """(B,) the paper's Eq 9 between verts (B, V, 3) and points (B, K, 3) with mask (B, K) (True = a point):
    unsquared distances, each direction averaged; 0 for a frame with no points. `terms`: `two_way` (Eq 9),
    `points_to_hand` (only 1/K sum_c min_v |c - v|). With `margin` > 0 a contact point costs only its distance
    beyond the margin, max(0, min_v |c - v| - margin): a point labelled in contact within r of the hand is
    satisfied by a hand that passes within r of it, as the true hand does."""
    if mask is None:
        mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    d = torch.cdist(verts, points)                                           # (B, V, K)
    big = torch.finfo(d.dtype).max
    k = mask.sum(-1)
    to_hand = ((d.amin(1) - margin).clamp_min(0) * mask).sum(-1) / k.clamp_min(1)      # c -> nearest v
    if terms == "points_to_hand":
        out = to_hand
    else:
        to_points = torch.where(mask[:, None, :], d, big).amin(2).mean(-1)  # v -> nearest c
        out = to_points + to_hand
    return torch.where(k > 0, out, torch.zeros_like(out))


def free_space(verts: torch.Tensor, points: torch.Tensor, mask: torch.Tensor, margin: float) -> torch.Tensor:
    """(B,) mean over the masked points (B, M, 3) of max(0, margin - min_v |p - v|): how far the hand reaches
    into the `margin` band around object points that are not in contact (0 for a frame without such points)."""
    d = torch.cdist(points, verts).amin(-1)                                   # (B, M)
    k = mask.sum(-1)
    return ((margin - d).clamp_min(0) * mask).sum(-1) / k.clamp_min(1)


def _rotmats(root: torch.Tensor, euler: torch.Tensor) -> torch.Tensor:
    """root (B, 3, 3), euler (B, 15, 3) -> (B, 16, 3, 3)."""
    return torch.cat([root[:, None], euler_xyz_to_matrix(euler)], dim=1)


def pose_to_euler(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pose (B, 48) axis-angle -> root rotations (B, 3, 3) and finger Euler angles (B, 15, 3)."""
    pose = np.asarray(pose, dtype=np.float64).reshape(-1, 16, 3)
    return axis_angle_to_matrix_np(pose[:, 0]), axis_angle_to_euler_xyz_np(pose[:, 1:])


def euler_to_pose(root: np.ndarray, euler: np.ndarray) -> np.ndarray:
    """Inverse of `pose_to_euler`: (B, 3, 3), (B, 15, 3) -> (B, 48) axis-angle."""
    b = len(root)
    return np.concatenate([matrix_to_axis_angle_np(root)[:, None], euler_xyz_to_axis_angle_np(euler)],
                          axis=1).reshape(b, 48)


def pose_hands(layer: HandLayer, pose: torch.Tensor, shape: torch.Tensor, trans: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Vertices (B, V, 3) and 21 keypoints (B, 21, 3) of hands given as pose (B, 48), shape (B, 10), trans (B, 3)."""
    dt = layer.v_template.dtype
    out = layer(pose=pose.to(dt), shape=shape.to(dt), trans=trans.to(dt))
    return out.vertices, out.keypoints


def _finger_limits(layer: HandLayer) -> tuple[torch.Tensor, torch.Tensor]:
    """The 15 finger joints' Euler-angle limits (lo, hi), each (15, 3), in the layer's dtype."""
    lim = joint_limits(layer.model.side)
    return tuple(torch.tensor(lim[1:, :, j], dtype=layer.v_template.dtype) for j in (0, 1))


def _objective(verts: torch.Tensor, keypoints: torch.Tensor, euler: torch.Tensor, kp0: torch.Tensor,
               contacts: torch.Tensor, mask: torch.Tensor, config: HandConfig, lo: torch.Tensor, hi: torch.Tensor,
               free: torch.Tensor | None, free_mask: torch.Tensor | None) -> torch.Tensor:
    """(B,) the module docstring's L for posed hands (verts (B, V, 3), keypoints (B, 21, 3), finger Euler angles
    (B, 15, 3)) against the initial keypoints kp0 (B, 21, 3) and the joint limits lo, hi (15, 3)."""
    l_cd = chamfer(verts, contacts, mask, config.chamfer, config.margin)
    l_lim = (torch.relu(lo - euler).pow(2) + torch.relu(euler - hi).pow(2)).sum((1, 2))
    l_init = (keypoints - kp0).pow(2).sum(-1).mean(-1) / INIT_SIGMA ** 2
    per_frame = config.w_chamfer * l_cd + config.w_limit * l_lim + config.w_init * l_init
    if free is not None and config.w_free > 0:
        per_frame = per_frame + config.w_free * free_space(verts, free.to(verts.dtype), free_mask, config.margin)
    return per_frame


def refinement_objective(layer: HandLayer, pose: torch.Tensor, trans: torch.Tensor, shape: torch.Tensor,
                         pose0: torch.Tensor, trans0: torch.Tensor, contacts: torch.Tensor, mask: torch.Tensor,
                         config: HandConfig, free: torch.Tensor | None = None,
                         free_mask: torch.Tensor | None = None) -> np.ndarray:
    """(B,) the objective `refine_hands` minimises, evaluated at given hands pose (B, 48), trans (B, 3) with
    shape (B, 10), for the initial hands pose0, trans0 and contacts (B, K, 3) with mask (B, K): the optimisation
    landscape's value at any hand (the refined one, the initial one, the truth)."""
    dt = layer.v_template.dtype
    lo, hi = _finger_limits(layer)
    _, euler = pose_to_euler(pose.double().numpy())
    with torch.no_grad():
        sh = shape.to(dt)
        kp0 = layer(pose=pose0.to(dt), shape=sh, trans=trans0.to(dt), return_vertices=False).keypoints
        out = layer(pose=pose.to(dt), shape=sh, trans=trans.to(dt))
        per_frame = _objective(out.vertices, out.keypoints, torch.tensor(euler, dtype=dt), kp0, contacts.to(dt),
                               mask, config, lo, hi, free, free_mask)
    return per_frame.double().numpy()


def refine_hands(layer: HandLayer, pose0: torch.Tensor, shape: torch.Tensor, trans0: torch.Tensor,
                 contacts: torch.Tensor, mask: torch.Tensor, config: HandConfig,
                 free: torch.Tensor | None = None, free_mask: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Refined (pose (B, 48), trans (B, 3)) from initial hands pose0 (B, 48), shape (B, 10), trans0 (B, 3) and
    contact points (B, K, 3) with mask (B, K). Frames with fewer than `min_contacts` points keep the initial
    hand, bit for bit. `free` (B, M, 3) with `free_mask`: object points the contact map says are not in
    contact, which the hand should stay `hand.margin` away from (`hand.w_free`; 0 = the paper's objective)."""
    dt = layer.v_template.dtype
    b = pose0.shape[0]
    keep = mask.sum(-1) < config.min_contacts
    if b == 0 or bool(keep.all()) or config.iters == 0:
        return pose0.clone(), trans0.clone()
    root_np, euler_np = pose_to_euler(pose0.double().numpy())
    lo, hi = _finger_limits(layer)
    r6 = torch.tensor(np.concatenate([root_np[..., 0], root_np[..., 1]], -1), dtype=dt, requires_grad=True)
    fingers = config.refine == "all"     # "global": the fingers stay as initialised
    eu = torch.tensor(euler_np, dtype=dt, requires_grad=fingers)
    # Adam moves each parameter by about its lr a step: the translation offset is in units of
    # lr_trans / lr metres, so that one step moves the hand by about lr_trans.
    unit = config.lr_trans / config.lr
    d_t = torch.zeros(b, 3, dtype=dt, requires_grad=True)
    t0, sh = trans0.to(dt), shape.to(dt)
    pts, msk = contacts.to(dt), mask
    with torch.no_grad():
        kp0 = layer(pose=pose0.to(dt), shape=sh, trans=t0, return_vertices=False).keypoints
    opt = torch.optim.Adam([r6, eu, d_t] if fingers else [r6, d_t], lr=config.lr)
    active = (~keep).to(dt)
    for _ in range(config.iters):
        out = layer(rotmats=_rotmats(rot6d_to_matrix(r6), eu), shape=sh, trans=t0 + unit * d_t)
        per_frame = _objective(out.vertices, out.keypoints, eu, kp0, pts, msk, config, lo, hi, free, free_mask)
        loss = (per_frame * active).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        root = rot6d_to_matrix(r6).double().numpy()
        pose = torch.from_numpy(euler_to_pose(root, eu.double().numpy())).to(pose0.dtype)
        trans = (t0 + unit * d_t).to(trans0.dtype)
    pose = torch.where(keep[:, None], pose0, pose)
    trans = torch.where(keep[:, None], trans0, trans)
    return pose, trans


def noisy_hands(pose: np.ndarray, trans: np.ndarray, keys: list[tuple], config: HandConfig, scale: float,
                side: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth hands (pose (B, 48), trans (B, 3)) with the seeded noise of `hand.noise_*` times `scale`:
    translation N(0, noise_trans^2) per axis, the global rotation turned by an axis-angle N(0, noise_rot^2) per
    component, finger Euler angles + N(0, noise_fingers^2) clipped to the joint limits. keys[i] seeds frame i
    (the same frame gets the same draw in every run and at every scale)."""
    root, euler = pose_to_euler(pose)
    lim = joint_limits(side)[1:]
    out_pose, out_trans = [], []
    for i, key in enumerate(keys):
        g = stable_rng("hand-init-noise", *key)
        dt, dr, de = g.standard_normal(3), g.standard_normal(3), g.standard_normal((15, 3))
        r = axis_angle_to_matrix_np(scale * config.noise_rot * dr) @ root[i]
        e = np.clip(euler[i] + scale * config.noise_fingers * de, lim[..., 0], lim[..., 1])
        out_pose.append(euler_to_pose(r[None], e[None])[0])
        out_trans.append(np.asarray(trans[i], dtype=np.float64) + scale * config.noise_trans * dt)
    return np.stack(out_pose), np.stack(out_trans)


def calibrate_noise(layer: HandLayer, pose: np.ndarray, shape: np.ndarray, trans: np.ndarray, keys: list[tuple],
                    config: HandConfig, iters: int = 30) -> float:
    """The noise scale whose `noisy_hands` give a mean MPJPE of `hand.init_mpjpe` mm over these frames
    (bisection; the MPJPE grows with the scale)."""
    gt = pose_hands(layer, torch.from_numpy(pose), torch.from_numpy(shape), torch.from_numpy(trans))[1]

    def mpjpe(s: float) -> float:
        p, t = noisy_hands(pose, trans, keys, config, s, layer.model.side)
        kp = pose_hands(layer, torch.from_numpy(p), torch.from_numpy(shape), torch.from_numpy(t))[1]
        return float(1000 * (kp - gt).norm(dim=-1).mean())

    lo, hi = 0.0, 1.0
    while mpjpe(hi) < config.init_mpjpe and hi < 64:
        hi *= 2
    for _ in range(iters):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if mpjpe(mid) < config.init_mpjpe else (lo, mid)
    return (lo + hi) / 2


def hand_errors(layer: HandLayer, pose: torch.Tensor, trans: torch.Tensor, shape: torch.Tensor,
                gt_pose: torch.Tensor, gt_trans: torch.Tensor, gt_shape: torch.Tensor) -> dict[str, np.ndarray]:
    """Per-frame errors in mm, camera frame: MPJPE over the 21 keypoints, MPVPE over all vertices, and PA-MPJPE
    (keypoints after the similarity transform that best aligns them with the truth)."""
    with torch.no_grad():
        v, kp = pose_hands(layer, pose, shape, trans)
        gv, gkp = pose_hands(layer, gt_pose, gt_shape, gt_trans)
    mpjpe = 1000 * (kp - gkp).norm(dim=-1).mean(-1)
    mpvpe = 1000 * (v - gv).norm(dim=-1).mean(-1)
    pa = 1000 * (procrustes_align(kp.double(), gkp.double()) - gkp.double()).norm(dim=-1).mean(-1)
    return {"MPJPE": mpjpe.double().numpy(), "MPVPE": mpvpe.double().numpy(), "PA-MPJPE": pa.numpy()}


def procrustes_align(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """x (B, J, 3) moved by the scale, rotation and translation that best fit it to y (Umeyama 1991)."""
    mx, my = x.mean(1, keepdim=True), y.mean(1, keepdim=True)
    xc, yc = x - mx, y - my
    u, s, vt = torch.linalg.svd(xc.transpose(1, 2) @ yc)
    d = torch.sign(torch.det(u @ vt))
    diag = torch.ones_like(s)
    diag[:, -1] = d
    r = (u * diag[:, None]) @ vt                                               # x R = y
    scale = (s * diag).sum(-1) / xc.pow(2).sum((1, 2))
    return scale[:, None, None] * xc @ r + my


def closest_points(verts: torch.Tensor, points: torch.Tensor, is_object: torch.Tensor, k: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The Closest baseline's C: the k points with is_object (B, N) nearest to the hand vertices (B, V, 3) ->
    points (B, k, 3) and mask (B, k) (False where a cloud has fewer object points)."""
    d = torch.cdist(points, verts).amin(-1)                                   # (B, N): point -> nearest vertex
    d = torch.where(is_object, d, torch.full_like(d, float("inf")))
    k = min(k, points.shape[1])
    dist, idx = d.topk(k, dim=1, largest=False)
    return points.gather(1, idx[..., None].expand(-1, -1, 3)), torch.isfinite(dist)


__all__ = ["calibrate_noise", "chamfer", "closest_points", "hand_errors", "noisy_hands", "pose_hands",
           "procrustes_align", "refine_hands", "refinement_objective"]
