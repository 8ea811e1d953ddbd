"""Test helpers for the render stage: analytic box scenes and small stored episodes written through the store API."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from contactart_data.render.stereo_eval import BOXES, EYE, TARGET, analytic_box_depth, box_scene, rgb_camera

__all__ = ["BOXES", "EYE", "TARGET", "analytic_box_depth", "box_scene", "rgb_camera", "write_asset_episode"]


def write_asset_episode(
    ds_path: Path,
    asset_root: Path,
    category: str = "drawer",
    seed: int = 1,
    n_frames: int = 3,
    episode_id: str = "ep0",
    with_hand: bool = True,
    copies: int = 1,
):
    """Create a dataset holding one procedural asset and one episode of link poses driven over its joint range.

    `copies` > 1 adds identical episodes named `{episode_id}_1`, `{episode_id}_2`, ... (multi-episode runs)."""
    import sapien

    from contactart_data.assets import generate_instance, load_articulation, load_asset_meta
    from contactart_data.store import Dataset

    folder = generate_instance(category, seed, asset_root)
    meta = load_asset_meta(folder)
    scene = sapien.Scene()
    art = load_articulation(scene, folder / meta["urdf"])
    links = art.get_links()
    joints = art.get_active_joints()
    limits = np.array(art.get_qlimits(), dtype=np.float64).reshape(-1, 2)
    limits = np.where(np.isfinite(limits), limits, np.array([0.0, np.pi]))
    fractions = np.linspace(0.0, 0.8, n_frames)
    qpos = limits[:, 0] + fractions[:, None] * (limits[:, 1] - limits[:, 0])
    link_pose = np.zeros((n_frames, len(links), 7))
    for t in range(n_frames):
        art.set_qpos(qpos[t].astype(np.float32))
        for j, link in enumerate(links):
            link_pose[t, j, :3] = link.entity_pose.p
            link_pose[t, j, 3:] = link.entity_pose.q
    hand_pose = np.zeros((n_frames, 48), dtype=np.float32)
    hand_trans = np.zeros((n_frames, 3), dtype=np.float32)
    top = np.asarray(meta["bbox"]["max"])
    for t in range(n_frames):
        # Palm down above the object's front, fingers flexing a little over time.
        hand_pose[t, :3] = [0.0, np.pi / 2, 0.0]
        hand_pose[t, 3:] = 0.15 * t / max(1, n_frames - 1)
        hand_trans[t] = [top[0] + 0.12, 0.0, top[2] * 0.7]
    if not with_hand:
        hand_trans[:] = [0.0, 0.0, -50.0]
    arrays = {
        "sim/time": np.arange(n_frames) / 30.0,
        "sim/link_pose": link_pose,
        "sim/qpos": qpos,
        "sim/hand_pose": hand_pose,
        "sim/hand_shape": np.zeros(10, dtype=np.float32),
        "sim/hand_trans": hand_trans,
        "sim/hand_keypoints": np.zeros((n_frames, 21, 3), dtype=np.float32),
    }
    attrs = {
        "category": category,
        "asset_id": meta["id"],
        "instance_index": int(seed),
        "seed": 0,
        "n_frames": n_frames,
        "fps": 30.0,
        "sim_hz": 240.0,
        "operator": {"type": "synthetic"},
        "target_part": meta["parts"][1]["link"] if len(meta["parts"]) > 1 else meta["parts"][0]["link"],
        "qa": {"passed": True, "reasons": []},
        "software": {"contactart_data": "test"},
        "link_names": [link.name for link in links],
        "joint_names": [j.name for j in joints],
    }
    ds = Dataset.create(ds_path, categories=[category])
    with ds.write("test episode") as batch:
        batch.add_asset(meta["id"], folder, meta)
        batch.add_episode(episode_id, attrs, arrays)
        for i in range(1, copies):
            batch.add_episode(f"{episode_id}_{i}", attrs, arrays)
    return Dataset.open(ds_path), meta


def link_meshes(asset_dir: Path, meta: dict, link_names: list[str]) -> list:
    """Per link (in link_names order): vertices [N, 3] in the link frame and faces [M, 3], or None without visuals."""
    import trimesh

    from contactart_data.assets import read_urdf

    robot = read_urdf(asset_dir / meta["urdf"])
    by_name = {link.name: link for link in robot.links}
    out = []
    for name in link_names:
        verts, faces, n = [], [], 0
        for geom in by_name[name].visuals:
            if geom.kind != "mesh":
                continue
            mesh = trimesh.load(asset_dir / geom.filename, force="mesh", process=False)
            v = np.asarray(mesh.vertices) * np.asarray(geom.size)
            v = v @ geom.origin[:3, :3].T + geom.origin[:3, 3]
            verts.append(v)
            faces.append(np.asarray(mesh.faces) + n)
            n += len(v)
        out.append((np.concatenate(verts), np.concatenate(faces)) if verts else None)
    return out


def pose_matrix(pose7: np.ndarray) -> np.ndarray:
    """4x4 from [x, y, z, qw, qx, qy, qz]."""
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(pose7[3:], scalar_first=True).as_matrix()
    m[:3, 3] = pose7[:3]
    return m


def rasterize(meshes, k: np.ndarray, extrinsics: np.ndarray, size: tuple[int, int]):
    """Z-buffered labels and depth of world-space triangle meshes [(vertices, faces, label)] at pixel centres."""
    width, height = size
    zbuf = np.full((height, width), np.inf)
    labels = np.zeros((height, width), dtype=np.int64)
    for verts, faces, label in meshes:
        cam = verts @ extrinsics[:3, :3].T + extrinsics[:3, 3]
        z = cam[:, 2]
        uv = cam[:, :2] / z[:, None] * [k[0, 0], k[1, 1]] + k[:2, 2]
        for tri in faces:
            if np.any(z[tri] <= 1e-3):
                continue
            p = uv[tri]
            lo = np.floor(p.min(axis=0) - 0.5).astype(int)
            hi = np.ceil(p.max(axis=0) - 0.5).astype(int)
            x0, y0 = max(lo[0], 0), max(lo[1], 0)
            x1, y1 = min(hi[0], width - 1), min(hi[1], height - 1)
            if x0 > x1 or y0 > y1:
                continue
            xs, ys = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
            (ax, ay), (bx, by), (cx, cy) = p
            area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            if abs(area) < 1e-12:
                continue
            w0 = ((bx - xs) * (cy - ys) - (by - ys) * (cx - xs)) / area
            w1 = ((cx - xs) * (ay - ys) - (cy - ys) * (ax - xs)) / area
            w2 = 1.0 - w0 - w1
            inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
            if not inside.any():
                continue
            inv_z = w0 / z[tri[0]] + w1 / z[tri[1]] + w2 / z[tri[2]]
            depth = 1.0 / inv_z
            region = zbuf[y0 : y1 + 1, x0 : x1 + 1]
            closer = inside & (depth < region)
            region[closer] = depth[closer]
            labels[y0 : y1 + 1, x0 : x1 + 1][closer] = label
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf, labels


def episode_meshes(asset_dir: Path, meta: dict, episode, t: int, hand_vertices=None, hand_faces=None):
    """World-space meshes of frame t with their segmentation labels (2+i link i, 1 hand)."""
    names = list(episode.attrs["link_names"])
    out = []
    for i, item in enumerate(link_meshes(asset_dir, meta, names)):
        if item is None:
            continue
        m = pose_matrix(episode["sim/link_pose"][t, i])
        out.append((item[0] @ m[:3, :3].T + m[:3, 3], item[1], 2 + i))
    if hand_vertices is not None:
        out.append((hand_vertices[t].astype(np.float64), hand_faces.astype(np.int64), 1))
    return out  # the table (label 0) hides nothing: every part lies above its top face
