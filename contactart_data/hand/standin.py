"""The bundled stand-in hand: a MANO-compatible right hand generated deterministically from a few numbers.

Construction ("pillow" hand): the hand is an implicit solid, a rounded palm slab smoothly united with one tapered
capsule per finger, all with their axes in the plane y = 0. Its silhouette in that plane is triangulated once
(Delaunay over boundary and interior samples); the top (+y, back of the hand) and bottom (palm) sheets lift each
interior sample to the solid's surface and share the silhouette vertices, which makes a closed genus-0 mesh.
Joints lie on the finger axes at the cross-section centres; the regressor reproduces them from nearby vertices;
skinning weights are harmonic (smooth) interpolations of per-bone seed vertices over the mesh.
No licensed data is used: every number below is a hand-anatomy estimate written here.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.linalg
import scipy.spatial

from contactart_data.conventions.keypoints import FINGER_JOINTS, FINGERS, PARENTS
from contactart_data.hand.limits import sample_pose_in_limits
from contactart_data.hand.model import HandModel, model_from_arrays
from contactart_data.hand.rotations import euler_xyz_to_axis_angle_np

# Hand frame: wrist joint at the origin, fingers along -x, back of the hand +y, thumb toward +z (right hand).
# finger: (root joint (x, z), direction in degrees from -x toward +z, segment lengths root->2->3->tip surface,
#          radius at the root, radius at the tip)
FINGER_DESIGN: dict[str, tuple[tuple[float, float], float, tuple[float, float, float], float, float]] = {
    "thumb": ((-0.024, 0.024), 42.0, (0.044, 0.032, 0.028), 0.0118, 0.0094),
    "index": ((-0.085, 0.023), 5.0, (0.041, 0.025, 0.022), 0.0092, 0.0076),
    "middle": ((-0.088, 0.001), 0.0, (0.045, 0.028, 0.024), 0.0095, 0.0078),
    "ring": ((-0.085, -0.020), -5.0, (0.043, 0.026, 0.023), 0.0089, 0.0074),
    "pinky": ((-0.077, -0.039), -11.0, (0.034, 0.020, 0.020), 0.0080, 0.0066),
}
# Palm outline in (x, z) (convex, counter-clockwise seen from +y), half-thickness and edge rounding radius.
PALM_OUTLINE = np.array(
    [
        [0.016, -0.030],
        [0.016, 0.027],
        [-0.030, 0.036],
        [-0.082, 0.032],
        [-0.090, 0.010],
        [-0.088, -0.012],
        [-0.080, -0.045],
        [-0.045, -0.047],
    ]
)
PALM_HALF_THICKNESS = 0.014
PALM_ROUNDING = 0.009
BLEND = 0.008  # smooth-union radius between palm and fingers (fills the webs)
BOUNDARY_SPACING = 0.0032
FINGER_SPACING = 0.0036
PALM_SPACING = 0.0068

# Shape space: what one unit of each shape value does (stand-in only; MANO's shape space is a learned PCA).
SHAPE_MEANING: tuple[str, ...] = (
    "overall scale, +4% per unit about the wrist",
    "length of the four fingers, +6% per unit",
    "palm width (finger roots move apart), +5% per unit",
    "palm length (finger roots move distally), +5% per unit",
    "girth (fingers and palm thicker), +8% per unit",
    "thumb length, +6% per unit",
    "index longer / ring shorter, 5% per unit",
    "pinky length, +6% per unit",
    "finger spread at rest, ~0.05 rad per unit",
    "thumb base placement, 8 mm per unit toward the fingers",
)


def _finger_geometry(name: str) -> dict[str, np.ndarray]:
    (rx, rz), angle, lengths, r0, r1 = FINGER_DESIGN[name]
    a = np.deg2rad(angle)
    d = np.array([-np.cos(a), 0.0, np.sin(a)])
    root = np.array([rx, 0.0, rz])
    j2 = root + lengths[0] * d
    j3 = j2 + lengths[1] * d
    tip = j3 + lengths[2] * d
    return {
        "dir": d,
        "joints": np.stack([root, j2, j3]),
        "tip": tip,
        "tip_center": tip - r1 * d,
        "r0": r0,
        "r1": r1,
    }


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.minimum(a, b) - h * h * k * 0.25


def _polygon_sdf2(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance in the (x, z) plane to a convex polygon (negative inside)."""
    dist = np.full(len(p), np.inf)
    inside = np.ones(len(p), dtype=bool)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        e = b - a
        t = np.clip(((p - a) @ e) / (e @ e), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(p - (a + t[:, None] * e), axis=1))
        inside &= (e[0] * (p[:, 1] - a[1]) - e[1] * (p[:, 0] - a[0])) > 0
    return np.where(inside, -dist, dist)


def _capsule(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, r0: float, r1: float
) -> tuple[np.ndarray, np.ndarray]:
    """Tapered capsule field and the axis parameter t in [0, 1] of each point."""
    e = b - a
    t = np.clip(((p - a) @ e) / (e @ e), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * e), axis=1) - (r0 + (r1 - r0) * t), t


def _sdf(p: np.ndarray) -> np.ndarray:
    """The stand-in solid's implicit field at points [N, 3] (negative inside), symmetric and monotone in |y|."""
    d2 = _polygon_sdf2(p[:, [0, 2]], PALM_OUTLINE) + PALM_ROUNDING
    q = np.stack([d2, np.abs(p[:, 1]) - PALM_HALF_THICKNESS + PALM_ROUNDING], 1)
    field = np.minimum(q.max(1), 0.0) + np.linalg.norm(np.clip(q, 0.0, None), axis=1) - PALM_ROUNDING
    for name in FINGERS:
        g = _finger_geometry(name)
        cap, _ = _capsule(p, g["joints"][0], g["tip_center"], g["r0"], g["r1"])
        field = _smin(field, cap, BLEND)
    return field


def _poisson(cands: np.ndarray, radius: np.ndarray, seed: int) -> np.ndarray:
    """Greedy dart-throwing subsample: keep a candidate if no kept point lies within its radius."""
    order = np.random.default_rng(seed).permutation(len(cands))
    cell = float(radius.min())
    grid: dict[tuple[int, int], list[int]] = {}
    kept: list[int] = []
    reach = int(np.ceil(radius.max() / cell))
    for i in order:
        x, z = cands[i]
        cx, cz = int(np.floor(x / cell)), int(np.floor(z / cell))
        r2 = radius[i] ** 2
        ok = True
        for dx in range(-reach, reach + 1):
            for dz in range(-reach, reach + 1):
                for k in grid.get((cx + dx, cz + dz), ()):
                    if (cands[k, 0] - x) ** 2 + (cands[k, 1] - z) ** 2 < r2:
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            kept.append(i)
            grid.setdefault((cx, cz), []).append(i)
    return np.array(sorted(kept))


def _find(parent: dict[int, int], i: int) -> int:
    while parent[i] != i:
        i = parent[i]
    return i


def _remove_bowties(tri: np.ndarray) -> np.ndarray:
    """Drop the smaller triangle fans at vertices where fans touch only at a point (keeps the disk manifold)."""
    for _ in range(50):
        edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        uniq, counts = np.unique(edges, axis=0, return_counts=True)
        degree = np.bincount(uniq[counts == 1].ravel(), minlength=int(tri.max()) + 1)
        bad = np.nonzero(degree > 2)[0]
        if len(bad) == 0:
            return tri
        v = bad[0]
        fan = [int(i) for i in np.nonzero((tri == v).any(1))[0]]
        # Group the fan's triangles into edge-connected components around v.
        comp = {i: i for i in fan}
        for i in fan:
            for k in fan:
                if i < k and len(set(tri[i]) & set(tri[k])) == 2:
                    comp[_find(comp, i)] = _find(comp, k)
        groups: dict[int, list[int]] = {}
        for i in fan:
            groups.setdefault(_find(comp, i), []).append(i)
        drop = [i for g in sorted(groups.values(), key=len)[:-1] for i in g]
        tri = np.delete(tri, drop, axis=0)
    return tri


def _silhouette_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D points (x, z), triangles and a seam mask for the hand's silhouette in y = 0."""
    step = 0.0005
    xs = np.arange(-0.205, 0.026, step)
    zs = np.arange(-0.07, 0.115, step)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    grid = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], 1)
    field = _sdf(grid).reshape(gx.shape)
    # Zero crossings of the field along grid edges give the silhouette outline.
    pts = []
    for axis in (0, 1):
        f0 = field[:-1] if axis == 0 else field[:, :-1]
        f1 = field[1:] if axis == 0 else field[:, 1:]
        i, j = np.nonzero((f0 < 0) != (f1 < 0))
        t = f0[i, j] / (f0[i, j] - f1[i, j])
        x = xs[i] + (t * step if axis == 0 else 0.0)
        z = zs[j] + (t * step if axis == 1 else 0.0)
        pts.append(np.stack([x, z], 1))
    outline = np.concatenate(pts)
    outline = outline[np.lexsort((outline[:, 1], outline[:, 0]))]
    boundary = outline[_poisson(outline, np.full(len(outline), BOUNDARY_SPACING), seed=1)]
    # Interior samples: dense in the fingers, sparser in the palm, kept clear of the outline.
    coarse = field[::2, ::2]
    cx, cz = gx[::2, ::2], gz[::2, ::2]
    mask = coarse < -0.5 * BOUNDARY_SPACING
    cands = np.stack([cx[mask], cz[mask]], 1)
    palm_d = _polygon_sdf2(cands, PALM_OUTLINE)
    radius = FINGER_SPACING + (PALM_SPACING - FINGER_SPACING) * np.clip(-palm_d / 0.012, 0.0, 1.0)
    interior = cands[_poisson(cands, radius, seed=2)]
    points = np.concatenate([boundary, interior])
    tri = scipy.spatial.Delaunay(points).simplices

    # Drop triangles that leave the silhouette (between fingers): centroid or an edge midpoint outside.
    def field2(p2: np.ndarray) -> np.ndarray:
        return _sdf(np.stack([p2[:, 0], np.zeros(len(p2)), p2[:, 1]], 1))

    keep = field2(points[tri].mean(1)) < 0
    for a, b in ((0, 1), (1, 2), (2, 0)):
        keep &= field2(0.5 * (points[tri[:, a]] + points[tri[:, b]])) < 0.0008
    tri = _remove_bowties(tri[keep])
    used = np.unique(tri)
    remap = -np.ones(len(points), dtype=np.int64)
    remap[used] = np.arange(len(used))
    points, tri = points[used], remap[tri]
    # Counter-clockwise in (x, z).
    e1, e2 = points[tri[:, 1]] - points[tri[:, 0]], points[tri[:, 2]] - points[tri[:, 0]]
    flip = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    seam = np.zeros(len(points), dtype=bool)
    seam[uniq[counts == 1].ravel()] = True
    return points, tri, seam


def _surface_heights(points: np.ndarray, seam: np.ndarray) -> np.ndarray:
    """Half-thickness h(x, z) where the solid's surface crosses y = h (bisection; 0 on the seam)."""
    lo, hi = np.zeros(len(points)), np.full(len(points), 0.03)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        inside = _sdf(np.stack([points[:, 0], mid, points[:, 1]], 1)) < 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return np.where(seam, 0.0, 0.5 * (lo + hi))


def _bones(joints: np.ndarray, tips: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Segment (start, end) per joint 1..15: to the child joint, or to the tip for distal joints."""
    segs: list[tuple[np.ndarray, np.ndarray]] = [(joints[0], joints[0])]
    for j in range(1, 16):
        children = [c for c in range(16) if PARENTS[c] == j]
        if children:
            end = joints[children[0]]
        else:
            finger = next(f for f, js in FINGER_JOINTS.items() if j in js)
            end = tips[finger]
        segs.append((joints[j], end))
    return segs


def _segment_distance(
    p: np.ndarray, a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = b - a
    t = np.clip(((p - a) @ e) / max(float(e @ e), 1e-12), 0.0, 1.0)
    closest = a + t[:, None] * e
    return np.linalg.norm(p - closest, axis=1), t, closest


def _regressor(verts: np.ndarray, joints: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Non-negative rows, each a weighted mean of nearby vertices that reproduces its joint (NNLS)."""
    reg = np.zeros((16, len(verts)))
    for j in range(16):
        d = np.linalg.norm(verts - joints[j], axis=1)
        idx = np.nonzero(d < 1.6 * radii[j])[0]
        if len(idx) < 8:
            idx = np.argsort(d)[:16]
        k = len(idx)
        scale = 100.0  # work in centimetres so the constraint and regularisation terms balance
        a = np.concatenate([1e3 * scale * verts[idx].T, 1e3 * np.ones((1, k)), np.eye(k)])
        b = np.concatenate([1e3 * scale * joints[j], [1e3], np.full(k, 1.0 / k)])
        w, _ = scipy.optimize.nnls(a, b)
        reg[j, idx] = w / w.sum()
    return reg


def _harmonic_weights(verts: np.ndarray, faces: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Skinning weights: seeds (-1 = free, else bone id) fixed one-hot, the rest harmonic over the mesh."""
    edges = np.unique(
        np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1), axis=0
    )
    w = 1.0 / np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    n = len(verts)
    adj = scipy.sparse.coo_matrix(
        (np.r_[w, w], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), (n, n)
    )
    lap = (scipy.sparse.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()
    fixed = seeds >= 0
    free = ~fixed
    onehot = np.zeros((n, 16))
    onehot[np.nonzero(fixed)[0], seeds[fixed]] = 1.0
    rhs = -lap[free][:, fixed] @ onehot[fixed]
    sol = scipy.sparse.linalg.splu(lap[free][:, free].tocsc()).solve(rhs)
    out = onehot.copy()
    out[free] = np.clip(sol, 0.0, None)
    return out / out.sum(1, keepdims=True)


def _build_arrays() -> tuple[dict[str, np.ndarray], np.ndarray, dict]:
    points, tri, seam = _silhouette_mesh()
    h = _surface_heights(points, seam)
    # Vertices: seam once at y = 0, then top (+h) and bottom (-h) copies of the interior samples.
    n = len(points)
    top_index = np.arange(n)
    inner = np.nonzero(~seam)[0]
    bottom_index = top_index.copy()
    bottom_index[inner] = n + np.arange(len(inner))
    verts = np.zeros((n + len(inner), 3))
    verts[:n] = np.stack([points[:, 0], h, points[:, 1]], 1)
    verts[n:] = np.stack([points[inner, 0], -h[inner], points[inner, 1]], 1)
    # CCW in (x, z) faces -y, so the top sheet takes reversed triangles.
    faces = np.concatenate([top_index[tri][:, [0, 2, 1]], bottom_index[tri]])
    faces = faces[np.lexsort(faces.T[::-1])]
    # Taubin smoothing removes the sampling ripple without shrinking the hand (the mesh stays closed).
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=10)
    verts = np.asarray(mesh.vertices, dtype=np.float64)

    geo = {name: _finger_geometry(name) for name in FINGERS}
    design_joints = np.zeros((16, 3))
    radii = np.full(16, PALM_HALF_THICKNESS)
    tips, tip_centers = {}, {}
    for name in FINGERS:
        g = geo[name]
        for k, j in enumerate(FINGER_JOINTS[name]):
            design_joints[j] = g["joints"][k]
            t = np.linalg.norm(g["joints"][k] - g["joints"][0]) / np.linalg.norm(
                g["tip_center"] - g["joints"][0]
            )
            radii[j] = max(g["r0"] + (g["r1"] - g["r0"]) * t, PALM_HALF_THICKNESS if k == 0 else 0.0)
        tips[name], tip_centers[name] = g["tip"], g["tip_center"]
    # Fingertip vertex: the vertex furthest along the finger among those near its tip.
    tip_ids = []
    for name in FINGERS:
        g = geo[name]
        near = np.linalg.norm(verts - g["tip_center"], axis=1) < 1.5 * g["r1"]
        score = np.where(near, (verts - g["joints"][0]) @ g["dir"], -np.inf)
        tip_ids.append(int(np.argmax(score)))

    reg = _regressor(verts, design_joints, radii)
    joints = reg @ verts

    # Skinning seeds: vertices clearly on one bone, away from its joints.
    bones = _bones(joints, tip_centers)
    n_v = len(verts)
    dist = np.full((n_v, 16), np.inf)
    tpar = np.zeros((n_v, 16))
    closest = np.zeros((n_v, 16, 3))
    palm_out = np.clip(_polygon_sdf2(verts[:, [0, 2]], PALM_OUTLINE), 0.0, None)
    dist[:, 0] = np.sqrt(palm_out**2 + verts[:, 1] ** 2)
    closest[:, 0] = verts * np.array([1.0, 0.0, 1.0])
    for j in range(1, 16):
        dist[:, j], tpar[:, j], closest[:, j] = _segment_distance(verts, *bones[j])
    order = np.sort(dist, 1)
    label = np.argmin(dist, 1)
    clear = order[:, 1] - order[:, 0] > 0.002
    seeds = -np.ones(n_v, dtype=np.int64)
    roots = np.array([joints[FINGER_JOINTS[f][0]] for f in FINGERS])
    far_from_roots = np.min(np.linalg.norm(verts[:, None] - roots[None], axis=2), 1) > 0.014
    for j in range(16):
        sel = clear & (label == j)
        if j == 0:
            sel &= far_from_roots
        elif any(PARENTS[c] == j for c in range(16)):
            sel &= (tpar[:, j] > 0.25) & (tpar[:, j] < 0.75)
        else:
            sel &= tpar[:, j] > 0.25
        seeds[sel] = j
    weights = _harmonic_weights(verts, faces, seeds)

    # Shape blendshapes (see SHAPE_MEANING).
    member = {f: weights[:, list(FINGER_JOINTS[f])].sum(1) for f in FINGERS}
    root_of = {f: joints[FINGER_JOINTS[f][0]] for f in FINGERS}
    dir_of = {f: geo[f]["dir"] for f in FINGERS}

    def stretch(f: str) -> np.ndarray:
        along = np.clip((verts - root_of[f]) @ dir_of[f], 0.0, None)
        return member[f][:, None] * along[:, None] * dir_of[f][None]

    sd = np.zeros((n_v, 3, 10))
    sd[:, :, 0] = 0.04 * verts
    sd[:, :, 1] = 0.06 * sum(stretch(f) for f in ("index", "middle", "ring", "pinky"))
    rigid_z = weights[:, 0] * verts[:, 2] + sum(member[f] * root_of[f][2] for f in FINGERS)
    sd[:, 2, 2] = 0.05 * rigid_z
    rigid_x = weights[:, 0] * verts[:, 0] + sum(member[f] * root_of[f][0] for f in FINGERS)
    sd[:, 0, 3] = 0.05 * rigid_x
    sd[:, :, 4] = 0.08 * np.einsum("vj,vjk->vk", weights, verts[:, None] - closest)
    sd[:, :, 5] = 0.06 * stretch("thumb")
    sd[:, :, 6] = 0.05 * (stretch("index") - stretch("ring"))
    sd[:, :, 7] = 0.06 * stretch("pinky")
    for f, theta in (("thumb", 0.06), ("index", 0.05), ("ring", -0.04), ("pinky", -0.08)):
        r = verts - root_of[f]
        sd[:, :, 8] += theta * member[f][:, None] * np.stack([r[:, 2], np.zeros(n_v), -r[:, 0]], 1)
    sd[:, 0, 9] = -0.008 * member["thumb"]

    # Pose correctives: knuckles bulge outward by up to 3 mm * (1 - cos angle), from the trace of R_j - I.
    normals = trimesh.Trimesh(verts, faces, process=False).vertex_normals
    pd = np.zeros((n_v, 3, 135))
    for j in range(1, 16):
        blend = 4.0 * weights[:, j] * weights[:, PARENTS[j]]
        for diag in (0, 4, 8):
            pd[:, :, 9 * (j - 1) + diag] = -0.5 * 0.003 * blend[:, None] * normals

    # Pose PCA over poses drawn uniformly inside the joint limits.
    euler = sample_pose_in_limits(np.random.default_rng(3), 2000)
    aa = euler_xyz_to_axis_angle_np(euler).reshape(2000, 45)
    mean = aa.mean(0)
    evals, evecs = np.linalg.eigh(np.cov(aa - mean, rowvar=False))
    vt = evecs[:, ::-1].T.copy()  # rows = components, largest variance first
    vt *= np.sign(vt[np.arange(45), np.argmax(np.abs(vt), 1)])[:, None]

    kintree = np.array([PARENTS, list(range(16))], dtype=np.int64)
    arrays = {
        "v_template": verts,
        "shapedirs": sd,
        "posedirs": pd,
        "J_regressor": reg,
        "weights": weights,
        "kintree_table": kintree,
        "f": faces,
        "hands_components": vt,
        "hands_mean": mean,
    }
    extras = {
        "design_joints_error_m": float(np.abs(joints - design_joints).max()),
        "num_seeds": int((seeds >= 0).sum()),
        "wrist_to_middle_tip_m": float(np.linalg.norm(verts[tip_ids[2]] - joints[0])),
    }
    return arrays, np.array(tip_ids), extras


def _disk_cache() -> Path | None:
    """Where the generated arrays are kept between processes: $CONTACTART_CACHE/hand or ~/.cache/contactart/hand,
    under a name that hashes the generator's sources and the numpy and scipy versions (a change to either makes a
    new file, so a stale cache is never read). None when no cache folder can be made."""
    import hashlib
    import importlib.metadata

    from contactart_data.conventions import keypoints
    from contactart_data.hand import limits, model, rotations

    h = hashlib.sha256()
    for module in (__import__(__name__, fromlist=["_"]), keypoints, limits, model, rotations):
        h.update(Path(module.__file__).read_bytes())
    for dist in ("numpy", "scipy"):
        h.update(importlib.metadata.version(dist).encode())
    root = Path(os.environ.get("CONTACTART_CACHE", Path.home() / ".cache" / "contactart")) / "hand"
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return root / f"standin-{h.hexdigest()[:16]}.npz"


@functools.lru_cache(maxsize=1)
def standin_hand_model() -> HandModel:
    """The stand-in right hand: generated on first use (~3 s on one idle core; ~70 s on a starved one), then
    kept in this process and on disk (`_disk_cache`), so every DataLoader worker and CLI call does not build it
    again. The cached arrays are the generated ones byte for byte (npz); an unreadable cache file is rebuilt."""
    cache = _disk_cache()
    if cache is not None and cache.is_file():
        try:
            with np.load(cache, allow_pickle=False) as z:
                arrays = {k[2:]: z[k] for k in z.files if k.startswith("a_")}
                extras = json.loads(str(z["extras"]))
                return model_from_arrays(arrays, "standin", "right", z["tip_ids"], "stand-in hand", extras)
        except (OSError, ValueError, KeyError):
            pass  # damaged or partial: build it again below
    arrays, tip_ids, extras = _build_arrays()
    if cache is not None:
        tmp = cache.with_name(f"{cache.stem}.{os.getpid()}.tmp.npz")
        try:
            np.savez(tmp, tip_ids=tip_ids, extras=np.array(json.dumps(extras)),
                     **{f"a_{k}": v for k, v in arrays.items()})
            os.replace(tmp, cache)
        except OSError:
            tmp.unlink(missing_ok=True)
    return model_from_arrays(arrays, "standin", "right", tip_ids, "stand-in hand", extras)
