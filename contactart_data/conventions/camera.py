"""Camera convention: OpenCV axes (x right, y down, z forward); SAPIEN cameras look along their +x."""

from __future__ import annotations

import numpy as np

# Columns: the OpenCV camera axes expressed in SAPIEN's camera frame (x forward, y left, z up).
# p_sapien = SAPIEN_FROM_OPENCV @ p_opencv
SAPIEN_FROM_OPENCV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# Clipping planes of every camera we render with (colour, depth and the stereo IR pair), metres: 5 cm is closer
# than any camera preset places a camera, 20 m farther than any scene reaches.
NEAR, FAR = 0.05, 20.0


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 world-from-camera pose of a SAPIEN camera at `eye` looking at `target` (its +x toward it)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    left = np.cross(up, forward)
    if np.linalg.norm(left) < 1e-9:  # looking straight up or down: any left will do
        left = np.cross([0.0, 1.0, 0.0] if abs(forward[1]) < 0.9 else [1.0, 0.0, 0.0], forward)
    left /= np.linalg.norm(left)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([forward, left, np.cross(forward, left)], axis=1)
    pose[:3, 3] = eye
    return pose


def extrinsics_from_sapien_pose(world_from_camera: np.ndarray) -> np.ndarray:
    """World-to-camera 4x4 in OpenCV axes from a SAPIEN camera's 4x4 world pose."""
    world_from_cv = np.eye(4)
    world_from_cv[:3, :3] = world_from_camera[:3, :3] @ SAPIEN_FROM_OPENCV
    world_from_cv[:3, 3] = world_from_camera[:3, 3]
    return np.linalg.inv(world_from_cv)


def sapien_pose_from_extrinsics(extrinsics: np.ndarray) -> np.ndarray:
    """A SAPIEN camera's 4x4 world pose from OpenCV world-to-camera extrinsics."""
    world_from_cv = np.linalg.inv(extrinsics)
    pose = np.eye(4)
    pose[:3, :3] = world_from_cv[:3, :3] @ SAPIEN_FROM_OPENCV.T
    pose[:3, 3] = world_from_cv[:3, 3]
    return pose


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole intrinsics in pixels (pixel centres at integer + 0.5 follow OpenCV)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def backproject(
    depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray | None = None
) -> np.ndarray:
    """Points [H, W, 3] of a z-depth image, in the camera frame or, given extrinsics, in the world."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - intrinsics[0, 2]) / intrinsics[0, 0] * depth
    y = (v - intrinsics[1, 2]) / intrinsics[1, 1] * depth
    points = np.stack([x, y, depth], axis=-1)
    if extrinsics is None:
        return points
    world_from_cv = np.linalg.inv(extrinsics)
    return points @ world_from_cv[:3, :3].T + world_from_cv[:3, 3]


def backproject_pixels(
    depth: np.ndarray, v: np.ndarray, u: np.ndarray, intrinsics: np.ndarray
) -> np.ndarray:
    """Camera-frame points [N, 3] at pixels (row v [N], column u [N]) of a z-depth image [H, W]: bit for bit
    `backproject(depth, intrinsics)[v, u]`, the same float64 operations on N pixels instead of H x W (the label
    stage keeps 1024 of 76800 pixels at 320 x 240)."""
    d = depth[v, u]
    x = (u + 0.5 - intrinsics[0, 2]) / intrinsics[0, 0] * d
    y = (v + 0.5 - intrinsics[1, 2]) / intrinsics[1, 1] * d
    return np.stack([x, y, d], axis=-1)


def project(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] (continuous, OpenCV) and z-depth [N] of world points."""
    cam = points @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(intrinsics)[:2] + intrinsics[:2, 2]
    return uv, cam[:, 2]
