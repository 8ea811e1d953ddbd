"""Object-level contact maps: fixed surface samples per instance, their distance to the hand surface per frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from contactart_data.assets import read_urdf
from contactart_data.assets.mesh import link_mesh
from contactart_data.contact.distance import point_mesh_distance, points_within_frames
from contactart_data.conventions.frames import pose_from_pq
from contactart_data.conventions.seeds import stable_seed
from contactart_data.hand import HandModel
from contactart_data.hand.layer import posed_vertices

# Distances are exact up to this far from the hand; beyond it they are lower bounds (distance to the hand's box).
EXACT_WITHIN = 0.01
# "auto" sample count: one sample per (6 mm)^2 of surface, at least 4096. A fixed count would leave a large
# cabinet with 2.5 cm between samples, too coarse for fingertip contacts (measured: 14% of PhysX contacts
# had a labelled sample within 1 cm at 4096 samples, 100% at 65536).
AUTO_SPACING = 0.006
AUTO_MIN, AUTO_MAX = 4096, 262144


def surface_sample_seed(asset_id: str, schema_version: int) -> int:
    """The seed of an instance's surface samples: it depends on the instance only, so every episode of an
    instance shares them.

    Schema 1 took the first 8 bytes of the asset id, so every `microwave-NNNN` (and every id sharing its first
    8 characters) got the same seed: kept for schema-1 stores, so that labelling more episodes of an old store
    matches its existing label sets. Schema 2 hashes the whole id (docs/format.md)."""
    if schema_version < 2:
        return int.from_bytes(asset_id.encode()[:8].ljust(8, b"\0"), "little") % (2**31)
    return stable_seed("surface_samples", asset_id)


def link_meshes(asset_dir: str | Path, meta: dict, link_names: list[str]) -> list[tuple[int, object]]:
    """(link index, trimesh in the link frame) of every link with a visual mesh."""
    robot = read_urdf(Path(asset_dir) / meta["urdf"])
    out = []
    for index, name in enumerate(link_names):
        mesh = link_mesh(robot, name, asset_dir)
        if mesh is not None and len(mesh.faces):
            out.append((index, mesh))
    return out


def auto_sample_count(asset_dir: str | Path, meta: dict, link_names: list[str]) -> int:
    """Samples for about AUTO_SPACING between neighbours over the instance's whole surface."""
    return _auto_count(link_meshes(asset_dir, meta, link_names))


def _auto_count(meshes: list[tuple[int, object]]) -> int:
    area = sum(float(m.area) for _, m in meshes)
    return int(np.clip(np.ceil(area / AUTO_SPACING**2), AUTO_MIN, AUTO_MAX))


def surface_samples(
    asset_dir: str | Path, meta: dict, link_names: list[str], count: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples spread evenly by area over all parts: (points [S,3] and normals [S,3] in their link's frame,
    link index [S] into `link_names`)."""
    return _samples_of(link_meshes(asset_dir, meta, link_names), count, seed)


def _samples_of(meshes: list[tuple[int, object]], count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """surface_samples of already loaded `link_meshes`."""
    tri = np.concatenate([np.asarray(m.triangles) for _, m in meshes])
    normals = np.concatenate([np.asarray(m.face_normals) for _, m in meshes])
    owner = np.concatenate([np.full(len(m.faces), i) for i, m in meshes])
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    # Stratified by area: each sample owns an equal slice of the cumulative area, so parts get their share.
    cum = np.cumsum(area)
    u = (np.arange(count) + rng.uniform(size=count)) / count * cum[-1]
    face = np.minimum(np.searchsorted(cum, u), len(area) - 1)
    r1, r2 = rng.uniform(size=count), rng.uniform(size=count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = (tri[face] * bary[:, :, None]).sum(axis=1)
    return points.astype(np.float32), normals[face].astype(np.float32), owner[face].astype(np.int16)


def posed_samples(link_pose: np.ndarray, points: np.ndarray, links: np.ndarray) -> np.ndarray:
    """World positions [T,S,3] of link-frame samples, given link poses [T,L,7] (x, y, z, qw, qx, qy, qz)."""
    out = np.empty((len(link_pose), len(points), 3))
    for t, frame in enumerate(link_pose):
        poses = np.stack([pose_from_pq(p[:3], p[3:]) for p in frame])
        rot, trans = poses[links, :3, :3], poses[links, :3, 3]
        out[t] = np.einsum("sij,sj->si", rot, points) + trans
    return out


def hand_vertices(model: HandModel, pose: np.ndarray, shape: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Hand mesh vertices [T,V,3] (world) of recorded MANO parameters (`contactart_data.hand.posed_vertices`)."""
    return posed_vertices(model, pose, shape, trans)


def contact_distances(samples_world: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance [T,S] from each posed sample to the hand surface (point to triangle) in every frame."""
    out = np.empty(samples_world.shape[:2])
    for t in range(len(samples_world)):
        out[t], _ = point_mesh_distance(samples_world[t], verts[t], faces, EXACT_WITHIN)
    return out


def physics_agreement(
    contact_position: np.ndarray, contact_offsets: np.ndarray, samples_world: np.ndarray, contact: np.ndarray,
    radius: float = 0.01,
) -> dict[str, float]:
    """How well labelled contacts match PhysX contacts.

    physics_matched: share of PhysX contact points with a labelled contact sample within `radius`;
    label_only_frames: share of frames without any PhysX contact that still have labelled contacts."""
    matched = total = 0
    label_only = no_physics = 0
    for t in range(len(samples_world)):
        pts = contact_position[contact_offsets[t] : contact_offsets[t + 1]]
        labelled = samples_world[t][contact[t]]
        if len(pts) == 0:
            no_physics += 1
            label_only += bool(len(labelled))
            continue
        total += len(pts)
        if len(labelled):
            d = np.linalg.norm(pts[:, None, :] - labelled[None, :, :], axis=-1).min(axis=1)
            matched += int((d <= radius).sum())
    return {
        "physics_contacts": int(total),
        "physics_matched": matched / total if total else float("nan"),
        "frames_without_physics": int(no_physics),
        "label_only_frames": label_only / no_physics if no_physics else 0.0,
    }


def label_precision(
    contact_position: np.ndarray, contact_offsets: np.ndarray, samples_world: np.ndarray, contact: np.ndarray,
    radius: float = 0.01,
) -> dict[str, float]:
    """The precision side of `physics_agreement`: labelled_without_physics, the share of labelled contact
    samples (over all frames) with no PhysX contact point within `radius` in their frame."""
    labelled = unmatched = 0
    for t in range(len(samples_world)):
        pts = contact_position[contact_offsets[t] : contact_offsets[t + 1]]
        lab = samples_world[t][contact[t]]
        labelled += len(lab)
        if not len(lab):
            continue
        if not len(pts):
            unmatched += len(lab)
            continue
        d = np.linalg.norm(lab[:, None, :] - pts[None, :, :], axis=-1).min(axis=1)
        unmatched += int((d > radius).sum())
    return {"labelled_samples": int(labelled),
            "labelled_without_physics": unmatched / labelled if labelled else float("nan")}


# The last instances' agreement samples and their per-link KD-trees: a record run gates every episode of an
# instance (2 a recipe's instance, more with retries) on the same samples, which cost ~0.2-0.3 s to make (drawer).
_AGREEMENT_CACHE: dict[tuple, tuple[np.ndarray, dict]] = {}
_AGREEMENT_CACHE_SIZE = 2


def _agreement_samples(asset_dir: str | Path, meta: dict, link_names: list[str], count: int | str,
                       seed: int) -> tuple[np.ndarray, dict]:
    """Surface samples [S,3] (link frames) and {link index: (KD-tree of its samples, their indices)}, cached on
    the instance's folder and URDF file (path, size, mtime), the link names, the count and the seed."""
    from scipy.spatial import cKDTree

    urdf = Path(asset_dir).resolve() / meta["urdf"]
    st = urdf.stat()
    key = (str(urdf), st.st_size, st.st_mtime_ns, tuple(link_names), count, int(seed))
    hit = _AGREEMENT_CACHE.get(key)
    if hit is not None:
        return hit
    meshes = link_meshes(asset_dir, meta, link_names)  # read once for the count and the samples
    points, _, links = _samples_of(meshes, _auto_count(meshes) if count == "auto" else int(count), seed)
    # Unbalanced trees build faster; a ball query returns the same set of samples whatever the tree's shape.
    trees = {int(k): (cKDTree(points[links == k], balanced_tree=False, compact_nodes=False), np.flatnonzero(links == k))
             for k in np.unique(links)}
    while len(_AGREEMENT_CACHE) >= _AGREEMENT_CACHE_SIZE:
        _AGREEMENT_CACHE.pop(next(iter(_AGREEMENT_CACHE)))
    _AGREEMENT_CACHE[key] = (points, trees)
    return points, trees


def episode_agreement(
    asset_dir: str | Path, meta: dict, link_names: list[str], link_pose: np.ndarray, contact_position: np.ndarray,
    contact_offsets: np.ndarray, model: HandModel, hand_pose: np.ndarray, hand_shape: np.ndarray,
    hand_trans: np.ndarray, threshold: float, seed: int, radius: float = 0.01, count: int | str = "auto",
) -> float:
    """`physics_agreement`'s physics_matched for a recorded episode, as the label stage would compute it (the
    same surface samples and seed, the same hand-mesh distance and threshold), without labelling every
    sample: only the samples within `radius` of a PhysX contact point can match one, so only their distance
    to the hand is computed. NaN when the episode has no PhysX contact.

    link_pose [T,L,7]; contact_position [C,3] with offsets [T+1]; hand_pose [T,48], hand_shape [10],
    hand_trans [T,3]; seed: the instance's `surface_sample_seed` in the store the episode goes to."""
    points, trees = _agreement_samples(asset_dir, meta, link_names, count, seed)
    faces = np.asarray(model.f)
    verts_all = posed_vertices(model, hand_pose, hand_shape, hand_trans)
    # Only `dist < threshold` is read. Up to EXACT_WITHIN the label stage's distances are exact, and
    # points_within_frames decides `dist < threshold` exactly as they would, by brute force over the few samples near a
    # PhysX contact (~60 a frame), all frames' hand geometry in one pass, instead of building KD-trees on every
    # frame's hand (docs/benchmarks.md, "Record"). Beyond EXACT_WITHIN: the label stage's lower bounds, as they are.
    exact = threshold <= EXACT_WITHIN
    matched = total = 0
    frames: list[tuple[int, np.ndarray, np.ndarray]] = []  # (frame, PhysX points, samples near them)
    for t in range(len(link_pose)):
        pts = contact_position[contact_offsets[t] : contact_offsets[t + 1]].astype(np.float64)
        if not len(pts):
            continue
        total += len(pts)
        poses = [pose_from_pq(p[:3], p[3:]) for p in link_pose[t]]
        near: dict[int, np.ndarray] = {}  # sample index -> world position, for samples within radius of a point
        for k, (tree, index) in trees.items():
            rot, trans = poses[k][:3, :3], poses[k][:3, 3]
            local = (pts - trans) @ rot  # contact points in link k's frame
            hits = sorted({j for row in tree.query_ball_point(local, radius) for j in row})
            for j in hits:
                near[int(index[j])] = rot @ points[index[j]] + trans
        if near:
            ids = np.fromiter(near, dtype=np.int64)
            frames.append((t, pts, np.stack([near[i] for i in ids])))
    if not frames:
        return matched / total if total else float("nan")
    if exact:
        within = points_within_frames([w for _, _, w in frames], verts_all[[t for t, _, _ in frames]], faces,
                                      threshold)
    else:
        within = [point_mesh_distance(w, verts_all[t], faces, EXACT_WITHIN)[0] < threshold for t, _, w in frames]
    for (_, pts, world), inside in zip(frames, within, strict=True):
        labelled = world[inside]
        if len(labelled):
            d = np.linalg.norm(pts[:, None, :] - labelled[None, :, :], axis=-1).min(axis=1)
            matched += int((d <= radius).sum())
    return matched / total if total else float("nan")
