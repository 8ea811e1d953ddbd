"""How closely an asset's collision geometry follows its visual geometry, per link: what physics collides
against what the contact labels see (docs/assets.md, "Collision geometry").

Physics collides each collision element as SAPIEN builds it: a box as the box, and a mesh file as the convex
hull of the whole file. For each link, `link_fidelity` samples the surface of the union of those convex pieces
(a sample inside another piece of the link is interior, not surface) and measures its distance to the link's
visual surface: median, p95 and max, in metres. The volume ratio is the pieces' summed volume over the volume of
a convex decomposition of the link's own mesh: ~1 when physics collides what the labels see, >> 1 when a hull
closes over a cavity (an open box's hull is solid).

    fidelity = asset_fidelity(robot, folder)   # {link: {"median", "p95", "max", "volume_ratio", "pieces"}}
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from contactart_data.assets.mesh import geom_mesh, link_mesh
from contactart_data.assets.urdf import Robot

SAMPLES = 4000  # surface samples per link (union of its pieces)
SEED = 0
INSIDE_TOL = 1e-4  # m: a sample on a face shared with another piece counts as inside it


def collision_pieces(robot: Robot, link_name: str, base_dir: str | Path) -> list[trimesh.Trimesh]:
    """The convex pieces physics collides for a link, in the link frame: a box element as its box, a mesh
    element as the convex hull of its file (SAPIEN convexifies a mesh file as a whole)."""
    return [geom_mesh(geom, base_dir, hull=True) for geom in robot.link(link_name).collisions]


def _inside(points: np.ndarray, piece: trimesh.Trimesh, tol: float) -> np.ndarray:
    """Whether points [S,3] lie inside the convex `piece` (within `tol` of its boundary counts as inside)."""
    normals, origins = piece.face_normals, piece.triangles[:, 0]
    offsets = np.einsum("fk,fk->f", normals, origins)
    out = np.empty(len(points), bool)
    step = max(1, 2**22 // max(1, len(normals)))  # bounded memory: points x faces per block
    for i in range(0, len(points), step):
        out[i:i + step] = ((points[i:i + step] @ normals.T - offsets) <= tol).all(axis=1)
    return out


def surface_samples(pieces: list[trimesh.Trimesh], count: int = SAMPLES, seed: int = SEED) -> np.ndarray:
    """Points [S,3] on the surface of the union of convex pieces (area-weighted, seeded)."""
    areas = np.array([p.area for p in pieces])
    if not len(pieces) or areas.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    per = rng.multinomial(count, areas / areas.sum())
    out = []
    for i, (piece, n) in enumerate(zip(pieces, per, strict=True)):
        if not n:
            continue
        pts, _ = trimesh.sample.sample_surface(piece, int(n), seed=int(rng.integers(2**31)))
        keep = np.ones(len(pts), bool)
        for j, other in enumerate(pieces):
            if j != i:
                keep &= ~_inside(pts, other, INSIDE_TOL)
        out.append(pts[keep])
    return np.concatenate(out) if out else np.zeros((0, 3))


def link_fidelity(pieces: list[trimesh.Trimesh], visual: trimesh.Trimesh, solid_volume: float | None) -> dict:
    """Distance (m) from the collision surface to the visual surface (median, p95, max), and the volume ratio:
    the summed volume of the collision pieces over `solid_volume`, the volume of a convex decomposition of the
    link's own mesh (its prims for procedural assets, CoACD pieces for imported ones); None where unknown."""
    samples = surface_samples(pieces) if pieces else np.zeros((0, 3))
    if not len(samples):
        return {"pieces": len(pieces), "median": None, "p95": None, "max": None, "volume_ratio": None}
    _, dist, _ = trimesh.proximity.closest_point(visual, samples)
    volume = float(sum(p.volume for p in pieces))
    return {
        "pieces": len(pieces),
        "median": round(float(np.median(dist)), 6),
        "p95": round(float(np.percentile(dist, 95)), 6),
        "max": round(float(dist.max()), 6),
        "volume_ratio": round(volume / solid_volume, 4) if solid_volume else None,
    }


def asset_fidelity(robot: Robot, base_dir: str | Path, solid_volumes: dict[str, float] | None = None) -> dict[str, dict]:
    """`link_fidelity` of every link that has a visual mesh; `solid_volumes`: {link: volume of a convex
    decomposition of its mesh} for the volume ratio."""
    out = {}
    for link in robot.links:
        visual = link_mesh(robot, link.name, base_dir)
        if visual is not None:
            out[link.name] = link_fidelity(collision_pieces(robot, link.name, base_dir), visual,
                                           (solid_volumes or {}).get(link.name))
    return out
