"""Labelled partial point clouds per view and frame: part, NOCS and contact per point, GT in the camera frame."""

from __future__ import annotations

import numpy as np

from contactart_data.contact.distance import MeshIndex, point_mesh_distance
from contactart_data.conventions.camera import backproject_pixels
from contactart_data.conventions.frames import pose_from_pq
from contactart_data.conventions.labelsets import cloud_exact_within
from contactart_data.conventions.nocs import box_corners, part_pose, points_to_nocs
from contactart_data.conventions.slots import SEG_FIRST_PART, SEG_HAND


def crop_box(seg: np.ndarray, rng: np.random.Generator, margin=(0.05, 0.15), jitter: float = 0.05):
    """[x0, y0, x1, y1) around hand and object pixels, grown by a sampled margin and shifted by jitter, as a
    detector would give; None when neither is visible."""
    ys, xs = np.nonzero(seg >= SEG_HAND)
    if len(xs) == 0:
        return None
    h, w = seg.shape
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    bw, bh = x1 - x0, y1 - y0
    m = rng.uniform(*margin, size=4) * np.array([bw, bh, bw, bh])
    j = rng.uniform(-jitter, jitter, size=2) * np.array([bw, bh])
    box = np.array([x0 - m[0] + j[0], y0 - m[1] + j[1], x1 + m[2] + j[0], y1 + m[3] + j[1]])
    box = np.round(box).astype(np.int64)
    box[[0, 2]] = np.clip(box[[0, 2]], 0, w)
    box[[1, 3]] = np.clip(box[[1, 3]], 0, h)
    return box


def part_poses_world(link_pose_t: np.ndarray, meta: dict, link_names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Part poses P_k [L,4,4] (rest frame -> world) and which links are parts with a box [L]."""
    parts = {p["link"]: p for p in meta["parts"]}
    poses = np.tile(np.eye(4), (len(link_names), 1, 1))
    valid = np.zeros(len(link_names), dtype=bool)
    for i, name in enumerate(link_names):
        if name in parts:
            link = pose_from_pq(link_pose_t[i, :3], link_pose_t[i, 3:])
            poses[i] = part_pose(link, np.asarray(parts[name]["rest_pose"], dtype=np.float64))
            valid[i] = True
    return poses, valid


def label_frame(
    *,
    seg: np.ndarray,
    clean_depth: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    link_pose_t: np.ndarray,
    meta: dict,
    link_names: list[str],
    hand_verts: np.ndarray,
    hand_faces: np.ndarray,
    n_points: int,
    threshold: float,
    rng: np.random.Generator,
    hand_mesh: MeshIndex | None = None,
) -> dict[str, np.ndarray]:
    """One labelled point cloud. Points come from `depth` (clean or stereo); every label comes from the clean
    geometry at the same pixel, so labels stay exact while the points carry the sensor's noise. `hand_mesh`: the
    hand's MeshIndex of this frame, kept across views (else built from hand_verts and hand_faces)."""
    h, w = seg.shape
    box = crop_box(seg, rng)
    out = {
        "points": np.zeros((n_points, 3), np.float32),
        "seg": np.zeros(n_points, np.int16),
        "nocs": np.zeros((n_points, 3), np.float32),
        "contact": np.zeros(n_points, bool),
        "contact_dist": np.zeros(n_points, np.float16),
        "pixel": np.full(n_points, -1, np.int32),
        "valid": np.int32(0),
        "crop": np.zeros(4, np.int32) if box is None else box.astype(np.int32),
    }
    if box is None:
        return out
    x0, y0, x1, y1 = box
    window = np.zeros((h, w), bool)
    window[y0:y1, x0:x1] = True
    # A pixel counts when the sensor gave a depth there and the clean geometry hit something.
    usable = window & (depth > 0) & (clean_depth > 0)
    pix = np.flatnonzero(usable)
    out["valid"] = np.int32(len(pix))
    if len(pix) == 0:
        return out
    chosen = rng.choice(pix, size=n_points, replace=len(pix) < n_points)
    if len(pix) >= n_points:
        chosen = np.sort(chosen)
    v, u = np.divmod(chosen, w)
    cam_points = backproject_pixels(depth, v, u, intrinsics)
    clean_cam = backproject_pixels(clean_depth, v, u, intrinsics)
    world_from_cam = np.linalg.inv(extrinsics)
    clean_world = clean_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    labels = seg[v, u].astype(np.int16)
    nocs = np.zeros((n_points, 3))
    poses, valid_parts = part_poses_world(link_pose_t, meta, link_names)
    parts = {p["link"]: p for p in meta["parts"]}
    for i, name in enumerate(link_names):
        mask = labels == SEG_FIRST_PART + i
        if mask.any() and valid_parts[i]:
            part = parts[name]
            nocs[mask] = points_to_nocs(clean_world[mask], np.asarray(part["nocs"]["center"]),
                                        np.float64(part["nocs"]["scale"]), pose=poses[i])
    dist, _ = point_mesh_distance(clean_world, hand_verts, hand_faces, exact_within=cloud_exact_within(threshold),
                                  mesh=hand_mesh)
    on_object = labels >= SEG_FIRST_PART
    out.update(
        points=cam_points.astype(np.float32),
        seg=labels,
        nocs=nocs.astype(np.float32),
        contact=on_object & (dist < threshold),
        contact_dist=np.where(on_object, dist, 0.0).astype(np.float16),
        pixel=chosen.astype(np.int32),
    )
    return out


def frame_ground_truth(
    *, extrinsics: np.ndarray, link_pose_t: np.ndarray, meta: dict, link_names: list[str], qpos_t: np.ndarray,
    hand_pose_t: np.ndarray, hand_trans_t: np.ndarray, hand_keypoints_t: np.ndarray, rest_wrist: np.ndarray,
) -> dict[str, np.ndarray]:
    """Per-part pose, scale and box, joints and the hand, in the camera frame (OpenCV axes)."""
    from contactart_data.hand.rotations import axis_angle_to_matrix_np, matrix_to_axis_angle_np

    poses, valid = part_poses_world(link_pose_t, meta, link_names)
    cam_poses = extrinsics @ poses
    parts = {p["link"]: p for p in meta["parts"]}
    L = len(link_names)
    scale = np.zeros(L)
    boxes = np.zeros((L, 8, 3))
    for i, name in enumerate(link_names):
        if valid[i]:
            part = parts[name]
            scale[i] = part["nocs"]["scale"]
            corners = box_corners(np.asarray(part["box"]["center"]), np.asarray(part["box"]["extents"]))
            boxes[i] = corners @ cam_poses[i, :3, :3].T + cam_poses[i, :3, 3]
    # MANO in the camera: rotate the global orientation, and move the translation so that the rotation still
    # turns about the wrist joint (x = R (v - J0) + J0 + t).
    rot_c, t_c = extrinsics[:3, :3], extrinsics[:3, 3]
    global_rot = rot_c @ axis_angle_to_matrix_np(hand_pose_t[None, :3].astype(np.float64))[0]
    hand_pose = hand_pose_t.astype(np.float64).copy()
    hand_pose[:3] = matrix_to_axis_angle_np(global_rot[None])[0]
    hand_trans = rot_c @ (rest_wrist + hand_trans_t) + t_c - rest_wrist
    return {
        "part_rot": cam_poses[:, :3, :3].astype(np.float32),
        "part_trans": cam_poses[:, :3, 3].astype(np.float32),
        "part_scale": scale.astype(np.float32),
        "boxes": boxes.astype(np.float32),
        "part_valid": valid,
        "qpos": qpos_t.astype(np.float32),
        "hand_pose": hand_pose.astype(np.float32),
        "hand_trans": hand_trans.astype(np.float32),
        "hand_keypoints": (hand_keypoints_t @ rot_c.T + t_c).astype(np.float32),
    }
