"""Load assets in SAPIEN and drive every joint through its range (physics only, no rendering needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from contactart_data.conventions.frames import pose_from_pq
from contactart_data.errors import AssetError


def load_articulation(scene, urdf: str | Path):
    """Load a URDF as a fixed-base articulation into a `sapien.Scene`."""
    urdf = Path(urdf)
    if not urdf.is_file():
        raise AssetError(f"missing URDF {urdf}")
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    try:
        return loader.load(str(urdf))
    except Exception as exc:  # SAPIEN raises RuntimeError/Exception with a message for bad URDFs
        raise AssetError(f"SAPIEN cannot load {urdf}: {exc}") from None


def sapien_link_poses(articulation, qpos=None) -> dict[str, np.ndarray]:
    """4x4 pose of every link after `set_qpos(qpos)` (current qpos when None)."""
    if qpos is not None:
        articulation.set_qpos(np.asarray(qpos, dtype=np.float32))
    return {
        link.name: pose_from_pq(link.entity_pose.p, link.entity_pose.q) for link in articulation.get_links()
    }


def drive_joints(
    urdf: str | Path, seconds: float = 1.5, stiffness: float = 2e3, damping: float = 2e2
) -> dict:
    """Drive each joint alone, with PD drives, from its lower limit to its upper one and back; others stay closed.

    Returns {joint: {"open": fraction of the range reached, "close": fraction reached on the way back}};
    both near 1.0 mean no collision jams the joint. Continuous joints are driven through 2 pi. Passive
    forces (gravity) are compensated, so only contacts can stop a joint short."""
    import sapien

    scene = sapien.Scene()
    scene.set_timestep(1 / 200)
    art = load_articulation(scene, urdf)
    joints = art.get_active_joints()
    limits = np.array(art.get_qlimits(), dtype=np.float64).reshape(-1, 2)
    limits = np.where(np.isfinite(limits), limits, np.array([0.0, 2 * np.pi]))
    span = limits[:, 1] - limits[:, 0]
    for joint in joints:
        joint.set_drive_property(stiffness, damping)
        joint.set_friction(0.0)
    steps = int(seconds / scene.get_timestep())

    def settle() -> np.ndarray:
        for _ in range(steps):
            art.set_qf(art.compute_passive_force(gravity=True, coriolis_and_centrifugal=True))
            scene.step()
        return np.asarray(art.get_qpos(), dtype=np.float64)

    result = {}
    for i, joint in enumerate(joints):
        art.set_qpos(limits[:, 0].astype(np.float32))
        art.set_qvel(np.zeros(len(joints), dtype=np.float32))
        for other, lim in zip(joints, limits, strict=True):
            other.set_drive_target(float(lim[0]))
        joint.set_drive_target(float(limits[i, 1]))
        opened = (settle()[i] - limits[i, 0]) / span[i]
        joint.set_drive_target(float(limits[i, 0]))
        closed = (limits[i, 1] - settle()[i]) / span[i]
        result[joint.name] = {"open": float(opened), "close": float(closed)}
    return result
