"""Import PartNet-Mobility objects into the same asset layout, canonical frame and metadata as the generators.

PartNet-Mobility meshes are y-up with the front toward +z; their mobility.urdf roots the object with a fixed
joint that makes it z-up with the front toward -x. The importer turns that root frame by 180 degrees about z
(front toward +x), scales it to metres (PartNet units are arbitrary) and puts the origin at the bottom centre of
the rest-state box. The rest state is every joint at its lower limit, which is closed in PartNet-Mobility.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import trimesh

from contactart_data.assets.decompose import CACHE_DIR, COACD_PARAMS, cache_key, coacd_version, decompose
from contactart_data.assets.fidelity import asset_fidelity, surface_samples
from contactart_data.assets.mesh import geom_mesh, link_mesh, load_mesh_file
from contactart_data.assets.meta import (
    META_FILE,
    URDF_FILE,
    describe,
    meta_text,
    staged_dir,
    target_dict,
)
from contactart_data.assets.urdf import Geom, Robot, link_poses, read_urdf, urdf_text
from contactart_data.conventions.categories import CATEGORIES, check_category
from contactart_data.conventions.frames import axis_angle_to_matrix, make_pose
from contactart_data.errors import AssetError

# meta.json model_cat -> category.
CATEGORY_MAP = {
    "Laptop": "laptop",
    "StorageFurniture": "drawer",
    "Microwave": "microwave",
    "Safe": "safe",
    "TrashCan": "trashcan",
}
# Default size: the largest side of the rest-state box, in metres, per category.
TARGET_SIZE = {"laptop": 0.36, "drawer": 0.8, "safe": 0.5, "microwave": 0.5, "trashcan": 0.5}
# From the mobility.urdf root frame (front -x) to the canonical frame (front +x).
ROOT_TO_CANONICAL = axis_angle_to_matrix([0.0, 0.0, 1.0], np.pi)
REQUIRED = ("mobility.urdf", "semantics.txt")


def read_semantics(path: Path) -> dict[str, str]:
    """semantics.txt as {link name: semantic label}; lines are 'link_name joint_kind label'."""
    if not path.is_file():
        raise AssetError(f"missing {path}")
    labels = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        words = line.split()
        if not words:
            continue
        if len(words) < 3:
            raise AssetError(f"{path}:{number}: expected 'link_name joint_kind label', got {line!r}")
        labels[words[0]] = words[2]
    return labels


def role_for(label: str | None, joint_type: str | None, category: str) -> str | None:
    """Role of a link from its semantics.txt label, else from its joint type; None for fixed links (inherit)."""
    text = (label or "").lower()
    for word, role in (
        ("handle", "handle"),
        ("knob", "handle"),
        ("drawer", "drawer"),
        ("door", "door"),
        ("lid", "lid"),
        ("screen", "lid"),
        ("cover", "lid"),
        ("pedal", "pedal"),
    ):
        if word in text:
            return role
    if joint_type == "prismatic":
        return "drawer"
    if joint_type in ("revolute", "continuous"):
        return "lid" if category in ("laptop", "trashcan") else "door"
    return None if joint_type == "fixed" else "base"


def resolve_category(folder: Path, category: str | None) -> tuple[str, str | None]:
    """(category, meta.json model_cat) of a PartNet-Mobility folder; `category` overrides."""
    model_cat = None
    meta_path = folder / "meta.json"
    if meta_path.is_file():
        try:
            model_cat = json.loads(meta_path.read_text()).get("model_cat")
        except json.JSONDecodeError as exc:
            raise AssetError(f"cannot parse {meta_path}: {exc}") from None
    if category is not None:
        return check_category(category, AssetError), model_cat
    if model_cat is None:
        raise AssetError(f"missing {meta_path} (its model_cat names the category); pass --category")
    if model_cat not in CATEGORY_MAP:
        raise AssetError(
            f"unknown category {model_cat!r} in {meta_path}; pass --category (one of: {', '.join(CATEGORIES)})"
        )
    return CATEGORY_MAP[model_cat], model_cat


def check_files(robot: Robot, folder: Path) -> None:
    """Raise AssetError naming the first mesh file the URDF references but the folder lacks."""
    for link in robot.links:
        for kind, geoms in (("visual", link.visuals), ("collision", link.collisions)):
            for geom in geoms:
                if geom.kind == "mesh" and not (folder / geom.filename).is_file():
                    raise AssetError(f"missing mesh {folder / geom.filename} (link {link.name} {kind})")


def canonical_transform(
    robot: Robot, folder: Path, category: str, scale: float | None
) -> tuple[float, np.ndarray]:
    """(scale, 4x4 transform) taking the scaled URDF root frame to the canonical frame."""
    rest = link_poses(robot)
    points = []
    for link in robot.links:
        mesh = link_mesh(robot, link.name, folder)
        if mesh is not None:
            points.append(np.asarray(mesh.vertices) @ rest[link.name][:3, :3].T + rest[link.name][:3, 3])
    if not points:
        raise AssetError(f"{folder / 'mobility.urdf'}: no link has a visual mesh")
    points = np.concatenate(points) @ ROOT_TO_CANONICAL.T
    lo, hi = points.min(axis=0), points.max(axis=0)
    if scale is None:
        scale = TARGET_SIZE[category] / float(np.max(hi - lo))
    if not scale > 0:
        raise AssetError(f"scale must be positive, got {scale}")
    shift = -scale * np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return float(scale), make_pose(ROOT_TO_CANONICAL, shift)


def place(robot: Robot, scale: float, transform: np.ndarray) -> Robot:
    """A copy of `robot` scaled by `scale` about its root, then moved by `transform` (at the root)."""
    robot = copy.deepcopy(robot)
    for link in robot.links:
        for geom in link.visuals + link.collisions:
            geom.origin = geom.origin.copy()
            geom.origin[:3, 3] *= scale
            geom.size = geom.size * scale
    for joint in robot.joints:
        joint.origin = joint.origin.copy()
        joint.origin[:3, 3] *= scale
        if joint.type == "prismatic":
            joint.lower, joint.upper = joint.lower * scale, joint.upper * scale
    root = robot.root
    for joint in robot.joints:
        if joint.parent == root:
            joint.origin = transform @ joint.origin
    for geom in robot.link(root).visuals + robot.link(root).collisions:
        geom.origin = transform @ geom.origin
    return robot


def _copy_mesh(src_dir: Path, rel: str, dst_dir: Path, done: set[str]) -> None:
    """Copy a mesh file with the .mtl files it names and the textures those name."""
    if rel in done:
        return
    done.add(rel)
    src, dst = src_dir / rel, dst_dir / rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    if src.suffix.lower() != ".obj":
        return
    text = src.read_text(errors="replace")
    for mtl in re.findall(r"^mtllib\s+(.+?)\s*$", text, flags=re.M):
        mtl_rel = str(Path(rel).parent / mtl)
        if (src_dir / mtl_rel).is_file() and mtl_rel not in done:
            done.add(mtl_rel)
            shutil.copyfile(src_dir / mtl_rel, dst_dir / mtl_rel)
            mtl_text = (src_dir / mtl_rel).read_text(errors="replace")
            for tex in re.findall(r"^\s*map_\w+\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtl_text, flags=re.M):
                tex_rel = str(Path(mtl_rel).parent / tex)
                if (src_dir / tex_rel).is_file() and tex_rel not in done:
                    done.add(tex_rel)
                    (dst_dir / tex_rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(src_dir / tex_rel, dst_dir / tex_rel)


def _rest_points(robot: Robot, link_name: str, folder: Path, rest: dict, only=None) -> np.ndarray | None:
    """Visual-mesh vertices of a link in the rest frame, optionally only of visuals whose name passes `only`."""
    pts = []
    for geom in robot.link(link_name).visuals:
        if geom.kind != "mesh" or (only is not None and not only(geom.name or "")):
            continue
        mesh = load_mesh_file(folder / geom.filename)
        v = np.asarray(mesh.vertices) * geom.size
        pose = rest[link_name] @ geom.origin
        pts.append(v @ pose[:3, :3].T + pose[:3, 3])
    return np.concatenate(pts) if pts else None


def _moving_joint(robot: Robot, link_name: str):
    """The nearest movable joint between a link and the root, or None."""
    joint = robot.parent_joint(link_name)
    while joint is not None and not joint.movable:
        joint = robot.parent_joint(joint.parent)
    return joint


def interaction_targets(robot: Robot, folder: Path, roles: dict[str, str]) -> dict[str, dict]:
    """Grasp regions of the movable parts: handle visuals if named so, else the part's far edge or front."""
    rest = link_poses(robot)
    targets = {}
    for link in robot.links:
        role = roles.get(link.name)
        joint = _moving_joint(robot, link.name)
        if role != "handle" and (role not in ("door", "drawer", "lid", "pedal") or joint is None):
            continue
        pts = _rest_points(robot, link.name, folder, rest)
        if pts is None:
            continue
        handle = _rest_points(
            robot, link.name, folder, rest, lambda n: "handle" in n.lower() or "knob" in n.lower()
        )
        approach = (0.0, 0.0, -1.0) if role == "pedal" else (-1.0, 0.0, 0.0)
        if role == "handle" or handle is not None:
            region, kind = (pts if role == "handle" else handle), "handle"
        elif joint is None:
            region, kind = pts, "handle"
        elif joint.type == "prismatic":
            frame = rest[joint.parent] @ joint.origin
            along = pts @ (frame[:3, :3] @ joint.axis)
            region, kind = pts[along >= along.max() - 0.1 * np.ptp(along)], "drawer_front"
        else:
            frame = rest[joint.parent] @ joint.origin
            axis = frame[:3, :3] @ joint.axis
            rel = pts - frame[:3, 3]
            dist = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
            region = pts[dist >= 0.9 * dist.max()]
            kind = {"lid": "lid_edge", "pedal": "pedal"}.get(role, "door_edge")
        lo, hi = region.min(axis=0), region.max(axis=0)
        targets[link.name] = target_dict(kind, (lo + hi) / 2, hi - lo, approach)
    return targets


COLLISIONS = ("coacd", "original")
# A collision element whose convex hull stays within this of its mesh (p95, m) is collided as it is; any other is
# decomposed. Of the 150 collision files of the three shared PartNet objects, 17 exceed it: open boxes, bowed
# handles, L-shaped panels (hull p95 2.3-111 mm); the rest are convex to within 2 mm.
HULL_TOLERANCE = 0.002
# A folder of decompositions shared by every import on this machine (keyed like the asset folder's own cache),
# for example the test suite's, so that re-importing the same meshes elsewhere does not run CoACD again.
SHARED_CACHE_ENV = "CONTACTART_COACD_CACHE"
# CoACD runs one busy thread most of the time (~1.0 core per run measured on this project's VM, 2026-12-22), so an
# import runs its meshes' decompositions side by side, one per CPU: the three shared objects' 30 runs took 330 s
# one at a time. Capped because each run holds up to ~1.8 GB (RSS of the largest, microwave 7310's body).
DEFAULT_JOBS_MAX = 8


def hull_deviation(mesh: trimesh.Trimesh, samples: int = 1000) -> float:
    """p95 distance (m) from the surface of the mesh's convex hull (what SAPIEN collides) to the mesh."""
    points, _ = trimesh.sample.sample_surface(mesh.convex_hull, samples, seed=0)
    _, dist, _ = trimesh.proximity.closest_point(mesh, points)
    return float(np.percentile(dist, 95))


def _decomposed(mesh: trimesh.Trimesh, tmp: Path, previous: Path, what: str) -> Path:
    """The folder (relative to the asset) of CoACD's pieces of `mesh`: from the previous import's folder or
    the shared cache when either holds its key, else computed (and added to the shared cache)."""
    key = cache_key(mesh.vertices, mesh.faces, COACD_PARAMS)
    rel = Path(CACHE_DIR) / key
    dest = tmp / rel
    shared = Path(os.environ[SHARED_CACHE_ENV]) / key if os.environ.get(SHARED_CACHE_ENV) else None
    if (dest / "done").is_file():
        return rel
    if (previous / rel / "done").is_file():
        shutil.copytree(previous / rel, dest)
        return rel
    if shared is not None and (shared / "done").is_file():
        shutil.copytree(shared, dest)
        return rel
    pieces = decompose(mesh.vertices, mesh.faces, COACD_PARAMS, what=what)
    dest.mkdir(parents=True)
    for j, (v, f) in enumerate(pieces):
        trimesh.Trimesh(v, f, process=False).export(dest / f"piece_{j:03d}.obj", file_type="obj")
    (dest / "done").write_text(json.dumps({"pieces": len(pieces), "params": COACD_PARAMS}) + "\n")
    if shared is not None:
        # Named per thread too: two imports in one process (threads) may finish the same key together.
        tmp_shared = shared.with_name(f".{key}.{os.getpid()}.{threading.get_ident()}.tmp")
        shutil.copytree(dest, tmp_shared, dirs_exist_ok=True)
        with contextlib.suppress(OSError):  # another process got there first: the same pieces
            os.replace(tmp_shared, shared)
        shutil.rmtree(tmp_shared, ignore_errors=True)
    return rel


def default_jobs() -> int:
    """CoACD runs at once by default: one per CPU this process may use, at most DEFAULT_JOBS_MAX."""
    return max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1,
                      DEFAULT_JOBS_MAX))


def _decompose_all(meshes: list[tuple[trimesh.Trimesh, str, str]], tmp: Path, previous: Path, jobs: int,
                   on_link=None) -> list[Path]:
    """CoACD's pieces of every (mesh, what, link) into tmp (`_decomposed`), `jobs` subprocesses at a time; each
    mesh's pieces are seeded and its own, so the order they finish in changes nothing. `on_link(done, total,
    link)` after each. Returns each mesh's pieces folder (relative to the asset), in the order given."""
    from concurrent.futures import ThreadPoolExecutor, as_completed

    keys = [cache_key(mesh.vertices, mesh.faces, COACD_PARAMS) for mesh, _, _ in meshes]
    todo: dict[str, tuple[trimesh.Trimesh, str, str]] = {}
    for key, item in zip(keys, meshes, strict=True):  # one run per distinct mesh: two visuals may be the same file
        todo.setdefault(key, item)
    if not todo:
        return []
    rels: dict[str, Path] = {}
    pool = ThreadPoolExecutor(max_workers=max(1, min(jobs, len(todo))), thread_name_prefix="coacd")
    try:
        futures = {pool.submit(_decomposed, mesh, tmp, previous, what): (key, link)
                   for key, (mesh, what, link) in todo.items()}
        for done, future in enumerate(as_completed(futures), 1):
            key, link = futures[future]
            rels[key] = future.result()  # or an AssetError of CoACD's, naming the mesh
            if on_link is not None:
                on_link(done, len(todo), link)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # after a failure, start no more runs
    return [rels[key] for key in keys]


def _decompose_links(robot: Robot, tmp: Path, previous: Path, on_link=None,
                     jobs: int = 1) -> tuple[dict, dict]:
    """Per link (that has collisions), the collision elements physics should use, made from its visual meshes:
    each mesh whose convex hull stays within HULL_TOLERANCE of it (p95) as it is, every other one as CoACD's
    convex pieces of it (written to tmp/collision/<key>/piece_<i>.obj; `jobs` CoACD runs at once) unless those
    lie no closer to it (p95) than its hull. Returns ({link: [Geom]}, {link: summed volume of those convex
    pieces, the volume-ratio reference})."""
    names = [link.name for link in robot.links if link.collisions and link.visuals]
    # The visual meshes, not PartNet's collision files: the labels see the visual surface, and collision
    # files can depart from it (microwave 7310's body: its eight collision parts lie 12-17 mm (p95) off
    # its visual shell, each convex to within 2 mm).
    plan = []  # (link, geom, mesh, hull p95, what)
    for name in names:
        for k, visual in enumerate(robot.link(name).visuals):
            geom = Geom(visual.kind, visual.origin, visual.size, visual.filename)
            mesh = geom_mesh(geom, tmp)
            mesh.merge_vertices()
            plan.append((name, geom, mesh, hull_deviation(mesh), f"visual {k} of link {name} ({geom.filename})"))
    rels = iter(_decompose_all([(mesh, what, name) for name, _, mesh, hull, what in plan if hull > HULL_TOLERANCE],
                               tmp, previous, jobs, on_link))
    geoms: dict[str, list[Geom]] = {name: [] for name in names}
    volumes = {name: 0.0 for name in names}
    for name, geom, mesh, hull, _ in plan:
        keep = hull <= HULL_TOLERANCE
        if not keep:
            rel = next(rels)  # this mesh's pieces, decomposed above
            files = sorted((tmp / rel).glob("piece_*.obj"))
            pieces = [load_mesh_file(f).convex_hull for f in files]
            _, dist, _ = trimesh.proximity.closest_point(mesh, surface_samples(pieces, 1000))
            # CoACD's manifold preprocessing offsets its pieces by up to half a voxel (1/100 of the mesh's
            # size): on a shallow recess the offset pieces lie farther from the mesh than its hull does
            # (laptop 10211's base plate: hull p95 5.4 mm, pieces 7 mm). Keep the better of the two.
            keep = float(np.percentile(dist, 95)) >= hull
        if keep:
            geoms[name].append(geom)
            volumes[name] += float(mesh.convex_hull.volume)
            continue
        for f, piece in zip(files, pieces, strict=True):
            geoms[name].append(Geom("mesh", np.eye(4), np.ones(3), str(rel / f.name)))
            volumes[name] += float(piece.volume)
    return geoms, volumes


def import_partnet(
    path: str | Path, out_dir: str | Path, category: str | None = None, scale: float | None = None,
    collision: str = "coacd", on_link=None, jobs: int | None = None,
) -> Path:
    """Import one PartNet-Mobility folder into out_dir/<category>-pm<id>/ and return that folder.

    `collision`: "coacd" collides each link's visual meshes, the ones whose convex hull departs from them by
    more than HULL_TOLERANCE as CoACD's convex pieces (computed once, kept in the asset folder under
    collision/<hash of mesh and parameters>/ and reused by a later import); "original" keeps PartNet's
    collision meshes (each collided as its convex hull). Both store the collision-to-visual
    fidelity in the metadata. `on_link(done, total, link)` reports decomposition progress: after each mesh
    decomposed, its link. `jobs`: CoACD runs at once (default `default_jobs()`); the pieces do not depend on it."""
    if collision not in COLLISIONS:
        raise AssetError(f"unknown collision method {collision!r}; use {' or '.join(COLLISIONS)}")
    folder = Path(path)
    if not folder.is_dir():
        raise AssetError(f"no such PartNet-Mobility folder {folder}")
    for name in REQUIRED:
        if not (folder / name).is_file():
            raise AssetError(f"missing {folder / name}")
    category, model_cat = resolve_category(folder, category)
    robot = read_urdf(folder / "mobility.urdf")
    check_files(robot, folder)
    if not robot.movable_joints():
        raise AssetError(f"{folder / 'mobility.urdf'}: no movable joint (revolute, continuous or prismatic)")
    semantics = read_semantics(folder / "semantics.txt")
    scale, transform = canonical_transform(robot, folder, category, scale)
    placed = place(robot, scale, transform)
    roles: dict[str, str] = {}
    for name in link_poses(placed):  # parents before children
        joint = placed.parent_joint(name)
        role = role_for(semantics.get(name), joint.type if joint else None, category)
        # A fixed link without its own label moves with its parent, so it shares the parent's role.
        roles[name] = role or (roles.get(joint.parent) if joint else None) or "base"
    partnet_id = str(folder.resolve().name)
    asset_id = f"{category}-pm{partnet_id}"
    placed.name = asset_id
    with staged_dir(Path(out_dir) / asset_id) as tmp:
        done: set[str] = set()
        for link in placed.links:
            for geom in link.visuals + link.collisions:
                if geom.kind == "mesh":
                    _copy_mesh(folder, geom.filename, tmp, done)
        source = {
            "kind": "partnet",
            "partnet_id": partnet_id,
            "model_cat": model_cat,
            "scale": round(scale, 9),
            "transform": np.round(transform, 9).tolist(),
        }
        targets = interaction_targets(placed, tmp, roles)
        # Metadata (and its slot check) first: a part no slot takes fails in a second, before minutes of CoACD.
        describe(placed, tmp, asset_id=asset_id, category=category, source=source, roles=roles,
                 semantics=semantics, targets=targets)
        convex, volumes = _decompose_links(placed, tmp, Path(out_dir) / asset_id, on_link,
                                           default_jobs() if jobs is None else jobs)
        fidelity_original = None
        if collision == "coacd":
            fidelity_original = asset_fidelity(placed, tmp, volumes)
            for link in placed.links:
                if link.name in convex:
                    link.collisions = convex[link.name]
        (tmp / URDF_FILE).write_text(urdf_text(placed))
        params = {"coacd": COACD_PARAMS, "coacd_version": coacd_version(), "hull_tolerance": HULL_TOLERANCE}
        if fidelity_original is not None:  # what PartNet's own collision meshes would have given
            params["original_fidelity"] = fidelity_original
        meta = describe(placed, tmp, asset_id=asset_id, category=category, source=source, roles=roles,
                        semantics=semantics, targets=targets,
                        collision={"method": collision, "params": params,
                                   "fidelity": asset_fidelity(placed, tmp, volumes)})
        (tmp / META_FILE).write_text(meta_text(meta))
    return Path(out_dir) / asset_id
