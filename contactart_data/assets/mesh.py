"""Primitive parts (boxes, cylinders) to watertight meshes, OBJ/MTL text, and loading a link's visual mesh."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from contactart_data.assets.urdf import Robot, fmt
from contactart_data.conventions.frames import make_pose
from contactart_data.errors import AssetError

# Vertices are written with 6 decimals (1 um); boxes are computed from the written vertices.
DECIMALS = 6
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class Prim:
    """An axis-aligned box, or a cylinder along `axis`, in its link's frame. size = full extents."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    material: str
    kind: str = "box"
    axis: str = "x"

    def mesh(self) -> trimesh.Trimesh:
        pose = make_pose(translation=self.center)
        if self.kind == "box":
            return trimesh.creation.box(extents=self.size, transform=pose)
        along = _AXES[self.axis]
        radius = min(s for i, s in enumerate(self.size) if i != along) / 2.0
        rot = {0: [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], 1: [[1, 0, 0], [0, 0, 1], [0, -1, 0]], 2: np.eye(3)}[
            along
        ]
        pose[:3, :3] = rot
        return trimesh.creation.cylinder(radius=radius, height=self.size[along], sections=24, transform=pose)


def bounds(prims: list[Prim]) -> np.ndarray:
    """(2, 3) min/max corner over prims."""
    lo = np.min([np.subtract(p.center, np.divide(p.size, 2)) for p in prims], axis=0)
    hi = np.max([np.add(p.center, np.divide(p.size, 2)) for p in prims], axis=0)
    return np.stack([lo, hi])


def box_union(prims: list[Prim]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Exact union of axis-aligned boxes as one closed surface: (vertices, triangles, material per triangle).

    The boxes' coordinates define a grid; a cell is filled by the last box covering it, and every cell face
    between a filled and an empty cell becomes two outward triangles. Touching or overlapping panels thus
    give one watertight mesh with no internal faces (trimesh boolean needs an extra engine)."""
    boxes = [p for p in prims if p.kind == "box"]
    lo = np.round([np.subtract(p.center, np.divide(p.size, 2)) for p in boxes], DECIMALS)
    hi = np.round([np.add(p.center, np.divide(p.size, 2)) for p in boxes], DECIMALS)
    grid = [np.unique(np.concatenate([lo[:, a], hi[:, a]])) for a in range(3)]
    shape = [len(g) - 1 for g in grid]
    occ = np.full([n + 2 for n in shape], -1, dtype=np.int64)  # padded with empty cells
    for i in range(len(boxes)):
        idx = [np.searchsorted(grid[a], [lo[i, a], hi[i, a]]) for a in range(3)]
        occ[idx[0][0] + 1 : idx[0][1] + 1, idx[1][0] + 1 : idx[1][1] + 1, idx[2][0] + 1 : idx[2][1] + 1] = i
    dims = [len(g) for g in grid]
    quads, mats = [], []
    for a in range(3):
        u, v = (a + 1) % 3, (a + 2) % 3
        inner = [slice(1, -1)] * 3
        before, after = list(inner), list(inner)
        before[a], after[a] = slice(None, -1), slice(1, None)
        cell_a, cell_b = occ[tuple(before)], occ[tuple(after)]  # cells on the - and + side of each plane
        for sign, inside, outside in ((1, cell_a, cell_b), (-1, cell_b, cell_a)):
            plane, iu, iv = (np.nonzero((inside >= 0) & (outside < 0))[k] for k in (a, u, v))
            corners = [(0, 0), (1, 0), (1, 1), (0, 1)] if sign > 0 else [(0, 0), (0, 1), (1, 1), (1, 0)]
            ids = []
            for du, dv in corners:
                point = [None, None, None]
                point[a], point[u], point[v] = plane, iu + du, iv + dv
                ids.append((point[0] * dims[1] + point[1]) * dims[2] + point[2])
            quads.append(np.stack(ids, axis=1))
            mats.append(inside[(inside >= 0) & (outside < 0)])
    quads, mats = np.concatenate(quads), np.concatenate(mats)
    used, inverse = np.unique(quads, return_inverse=True)
    quads = inverse.reshape(quads.shape)
    gi, rest = np.divmod(used, dims[1] * dims[2])
    gj, gk = np.divmod(rest, dims[2])
    vertices = np.stack([grid[0][gi], grid[1][gj], grid[2][gk]], axis=1)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    materials = [boxes[m].material for m in np.concatenate([mats, mats])]
    return vertices, faces, materials


def obj_text(prims: list[Prim], mtllib: str) -> str:
    """OBJ text: the union of the boxes as one surface, plus each cylinder; vertices rounded to DECIMALS."""
    pieces = []
    if any(p.kind == "box" for p in prims):
        pieces.append(box_union(prims))
    for prim in prims:
        if prim.kind != "box":
            mesh = prim.mesh()
            pieces.append(
                (np.round(mesh.vertices, DECIMALS), np.asarray(mesh.faces), [prim.material] * len(mesh.faces))
            )
    lines = ["# contactart_data procedural mesh", f"mtllib {mtllib}"]
    offset = 1
    for i, (verts, faces, materials) in enumerate(pieces):
        lines.append(f"o piece{i}")
        lines += [f"v {fmt(x)} {fmt(y)} {fmt(z)}" for x, y, z in verts]
        order = sorted(range(len(faces)), key=lambda f: (materials[f], f))
        current = None
        for f in order:
            if materials[f] != current:
                current = materials[f]
                lines.append(f"usemtl {current}")
            a, b, c = faces[f]
            lines.append(f"f {a + offset} {b + offset} {c + offset}")
        offset += len(verts)
    return "\n".join(lines) + "\n"


def mtl_text(materials: dict[str, tuple[float, float, float]]) -> str:
    """MTL text for named diffuse colours, in sorted order."""
    lines = []
    for name in sorted(materials):
        r, g, b = materials[name]
        lines += [
            f"newmtl {name}",
            f"Kd {r:.4f} {g:.4f} {b:.4f}",
            "Ka 0.0000 0.0000 0.0000",
            "Ks 0.2000 0.2000 0.2000",
            "Ns 40",
            "d 1",
            "illum 2",
            "",
        ]
    return "\n".join(lines)


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """One mesh file as a single Trimesh, vertices untouched (no merging or reordering)."""
    if not path.is_file():
        raise AssetError(f"missing mesh {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many types for bad files
        raise AssetError(f"cannot read mesh {path}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
        raise AssetError(f"mesh {path} has no triangles")
    return mesh


def geom_mesh(geom, base_dir: str | Path, hull: bool = False) -> trimesh.Trimesh:
    """One URDF visual or collision element as a mesh in its link's frame: the mesh file scaled by `size` (its
    convex hull with `hull`, as SAPIEN collides it), or the box, moved by its origin (a new Trimesh)."""
    if geom.kind == "mesh":
        mesh = load_mesh_file(Path(base_dir) / geom.filename).copy()
        if not np.allclose(geom.size, 1.0):
            mesh.apply_transform(np.diag([*geom.size, 1.0]))
        if hull:
            mesh = mesh.convex_hull
    else:
        mesh = trimesh.creation.box(extents=geom.size)
    mesh.apply_transform(geom.origin)
    return mesh


def link_mesh(robot: Robot, link_name: str, base_dir: str | Path) -> trimesh.Trimesh | None:
    """All visual meshes of a link, concatenated, in the link's frame (None when it has none)."""
    parts = [geom_mesh(geom, base_dir) for geom in robot.link(link_name).visuals]
    if not parts:
        return None
    return trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
