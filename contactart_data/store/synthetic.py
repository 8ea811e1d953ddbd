"""Small generated episodes that follow the schema: for tests and the store benchmarks.

`benchmarks/synthetic_store.py` writes a small dataset of them, to try the store commands without simulating.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def synthetic_episode(
    seed: int, category: str = "laptop", n_frames: int = 8, n_links: int = 3, n_joints: int = 1
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Attributes and sim arrays of a random but well-formed episode (not physics: placeholders for I/O)."""
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=(n_frames, n_links, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    link_pose = np.concatenate([rng.uniform(-0.5, 0.5, (n_frames, n_links, 3)), quat], axis=-1)
    n_contacts = rng.integers(0, 5, n_frames)
    offsets = np.concatenate([[0], np.cumsum(n_contacts)]).astype(np.int64)
    c = int(offsets[-1])
    attrs = {
        "category": category,
        "asset_id": f"synthetic-{category}",
        "instance_index": None,
        "seed": int(seed),
        "n_frames": int(n_frames),
        "fps": 15.0,
        "sim_hz": 240.0,
        "operator": {"type": "synthetic"},
        "target_part": None,
        "qa": {"passed": True, "reasons": []},
        "link_names": [f"link_{i}" for i in range(n_links)],
        "joint_names": [f"joint_{i}" for i in range(n_joints)],
    }
    arrays = {
        "sim/time": np.arange(n_frames, dtype=np.float64) / 15.0,
        "sim/link_pose": link_pose,
        "sim/qpos": np.cumsum(rng.uniform(0, 0.05, (n_frames, n_joints)), axis=0),
        "sim/qvel": rng.normal(size=(n_frames, n_joints)),
        "sim/hand_pose": rng.normal(scale=0.2, size=(n_frames, 48)).astype(np.float32),
        "sim/hand_shape": rng.normal(scale=0.5, size=10).astype(np.float32),
        "sim/hand_trans": rng.uniform(-0.3, 0.3, (n_frames, 3)).astype(np.float32),
        "sim/hand_keypoints": rng.uniform(-0.3, 0.3, (n_frames, 21, 3)).astype(np.float32),
        "sim/contact_offsets": offsets,
        "sim/contact_position": rng.uniform(-0.3, 0.3, (c, 3)).astype(np.float32),
        "sim/contact_normal": rng.normal(size=(c, 3)).astype(np.float32),
        "sim/contact_impulse": rng.normal(size=(c, 3)).astype(np.float32),
        "sim/contact_separation": rng.uniform(-1e-3, 1e-3, c).astype(np.float32),
        "sim/contact_links": rng.integers(0, n_links, (c, 2)).astype(np.int16),
    }
    return attrs, arrays


def synthetic_view(
    seed: int, n_frames: int = 8, width: int = 64, height: int = 48
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Camera attributes and image arrays of a random but well-formed view."""
    rng = np.random.default_rng(seed)
    f = 0.8 * width
    attrs = {
        "intrinsics": [[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]],
        "extrinsics": np.eye(4).tolist(),
        "width": width,
        "height": height,
        "near": 0.05,
        "far": 10.0,
        "sensor": {"model": "synthetic"},
    }
    depth = rng.uniform(0.4, 1.5, (n_frames, height, width)).astype(np.float32)
    arrays = {
        "rgb": rng.integers(0, 256, (n_frames, height, width, 3), dtype=np.uint8),
        "depth": depth,
        "segmentation": rng.integers(0, 4, (n_frames, height, width)).astype(np.int16),
        "stereo_depth": depth + rng.normal(scale=0.003, size=depth.shape).astype(np.float32),
    }
    return attrs, arrays
