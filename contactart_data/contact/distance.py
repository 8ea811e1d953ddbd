"""Exact point-to-triangle-mesh distance, vectorised, for points near a mesh."""

from __future__ import annotations

from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points [N,3] on triangles (a, b, c) [N,3] each to points p [N,3] (Ericson, Real-Time Collision
    Detection, 5.1.5), all regions handled without branches per element."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v_face, w_face = vb * denom, vc * denom
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + ab * v_face[:, None] + ac * w_face[:, None]  # inside the face
    # Edge and vertex regions, later assignments winning in Ericson's order reversed.
    cases = [
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * t_bc[:, None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[:, None]),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[:, None]),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, value in cases:
        out = np.where(mask[:, None], value, out)
    return out


def vertex_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """[V, D] faces incident to each vertex, padded with -1 (D = the largest vertex degree)."""
    faces = np.asarray(faces, dtype=np.int64)
    flat = faces.ravel()
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=n_vertices)
    out = np.full((n_vertices, max(int(counts.max()), 1)), -1, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(flat)) - np.repeat(starts, counts)
    out[flat[order], rank] = order // 3
    return out


# Metres added to the bound a candidate face's centroid must lie within: rounding may only add faces, never drop
# one that could hold the minimum (an added face never changes the minimum).
CENTROID_SLACK = 1e-6


_EDGES: list[tuple[np.ndarray, np.ndarray]] = []  # mesh_edges: (faces, edges) of the last mesh


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges [E, 2] (sorted vertex pairs) of a triangle mesh's faces [F, 3]; the last mesh's
    are kept, since a label run asks for the same hand's every frame."""
    if _EDGES and _EDGES[0][0].shape == faces.shape and np.array_equal(_EDGES[0][0], faces):
        return _EDGES[0][1]
    sides = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(sides, axis=1), axis=0)
    _EDGES[:] = [(faces.copy(), edges)]
    return edges


def longest_edge(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The longest edge of vertices [..., V, 3] -> [...]: each edge once (a hand's 3678 instead of 3 x 2452 face
    sides), squared, one sqrt, which is the same float as the largest norm of every side."""
    edges = mesh_edges(faces)
    d = vertices[..., edges[:, 0], :] - vertices[..., edges[:, 1], :]
    return np.sqrt((d * d).sum(-1).max(axis=-1))


def face_centroids(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Face centroids [..., F, 3] of vertices [..., V, 3], bit for bit vertices[faces].mean(axis=-2)."""
    return (vertices[..., faces[:, 0], :] + vertices[..., faces[:, 1], :] + vertices[..., faces[:, 2], :]) / 3


def face_radii(vertices: np.ndarray, faces: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Each face's largest vertex distance to its centroid [..., F]: every point of the face lies within it."""
    sq = [((vertices[..., faces[:, i], :] - centroids) ** 2).sum(-1) for i in range(3)]
    return np.sqrt(np.maximum(np.maximum(sq[0], sq[1]), sq[2]))


class MeshIndex:
    """What `point_mesh_distance` derives from one posed mesh (box, KD-trees, longest edge, face centroids and
    radii), each built on first use and kept: the label stage asks about the same hand frame from every view and
    depth kind of an episode (~2 ms of a 320 x 240 frame-view's ~7 ms, docs/benchmarks.md, "Labels")."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.lo, self.hi = self.vertices.min(axis=0), self.vertices.max(axis=0)

    @cached_property
    def vertex_tree(self) -> cKDTree:
        # Unbalanced and not compact: builds in 2/3 of the time and finds the same nearest vertex at the same
        # distance (the tree's shape decides only which vertices a query visits).
        return cKDTree(self.vertices, balanced_tree=False, compact_nodes=False)

    @cached_property
    def max_edge(self) -> float:
        return float(longest_edge(self.vertices, self.faces))

    @cached_property
    def centroids(self) -> np.ndarray:
        return face_centroids(self.vertices, self.faces)

    @cached_property
    def radius(self) -> np.ndarray:
        return face_radii(self.vertices, self.faces, self.centroids)

    @cached_property
    def centroid_tree(self) -> cKDTree:
        return cKDTree(self.centroids, balanced_tree=False, compact_nodes=False)


def point_mesh_distance(
    points: np.ndarray,
    vertices: np.ndarray | None,
    faces: np.ndarray | None,
    exact_within: float = 0.01,
    k: int = 96,
    mesh: MeshIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance [N] from each point to the triangle mesh, and whether it is exact [N]; `mesh` (then vertices and
    faces may be None) reuses what an earlier call on the same posed mesh built.

    Exact (to float64) for every point within `exact_within` of the mesh; for the others it is a lower bound
    that is at least `exact_within` (from the mesh's bounding box or the nearest vertex)."""
    points = np.asarray(points, dtype=np.float64)
    mesh = MeshIndex(vertices, faces) if mesh is None else mesh
    vertices, faces = mesh.vertices, mesh.faces
    # Most samples of a large object are far from the hand: their distance to its bounding box bounds them.
    lo, hi = mesh.lo, mesh.hi
    box = np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)
    dist = np.maximum(box, exact_within)
    exact = np.zeros(len(points), dtype=bool)
    near = np.flatnonzero(box <= exact_within)
    if near.size == 0:
        return dist, exact
    nearest = np.full(len(points), np.inf)
    nearest[near], _ = mesh.vertex_tree.query(points[near])
    # Every surface point lies within the longest edge of a vertex, so (nearest vertex - longest edge) is a
    # lower bound: points where even that exceeds exact_within need no exact distance.
    max_edge = mesh.max_edge
    dist[near] = np.maximum(nearest[near] - max_edge, dist[near])
    idx = near[nearest[near] <= exact_within + max_edge]
    exact[idx] = True
    if idx.size == 0:
        return dist, exact
    # Every point of triangle i lies within its radius r_i (<= reach) of its centroid, so the closest triangle's
    # centroid is within (true distance + reach) <= (nearest vertex distance + reach). The k nearest centroids
    # cover that radius unless the k-th is nearer; those few points get a radius query. Of the candidates, a
    # face whose centroid is farther than (nearest vertex + r_i) is farther than the nearest vertex, cannot hold
    # the minimum, and is dropped (`_within`): the distances stay bit for bit what a pass over all would give.
    radius = mesh.radius
    reach = float(radius.max())
    bound = nearest[idx] + reach
    tree = mesh.centroid_tree
    k = min(k, len(faces))
    knn_d, knn_i = tree.query(points[idx], k=k)
    knn_d, knn_i = knn_d.reshape(len(idx), k), knn_i.reshape(len(idx), k)
    best = _min_over_faces(points[idx], vertices, faces, _within(knn_i, knn_d, nearest[idx], radius))
    short = np.flatnonzero(knn_d[:, -1] < bound)
    if short.size and k < len(faces):
        # A second, wider vectorised pass; a radius query only for what is left.
        k2 = min(4 * k, len(faces))
        d2, i2 = tree.query(points[idx[short]], k=k2)
        d2, i2 = d2.reshape(len(short), k2), i2.reshape(len(short), k2)
        best[short] = _min_over_faces(points[idx[short]], vertices, faces,
                                      _within(i2, d2, nearest[idx[short]], radius))
        short = short[d2[:, -1] < bound[short]]
    for j in short:
        ball = tree.query_ball_point(points[idx[j]], nearest[idx[j]] + reach)
        best[j] = _min_over_faces(points[idx[j]][None], vertices, faces, np.asarray(ball)[None])[0]
    dist[idx] = best
    return dist, exact


_WITHIN_BLOCK = 256


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances [N, M] between points a [N,3] and b [M,3], as |a|^2 + |b|^2 - 2 a.b (one small matmul,
    ~10x cheaper than the [N, M, 3] differences). Its rounding (~1e-16 m^2 on hand-sized coordinates: < 1e-12 m on a
    distance of 0.1 mm, < 1e-8 m at any distance) is far inside CENTROID_SLACK, and it only bounds which faces get the exact pass."""
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * (a @ b.T)
    return np.maximum(sq, 0.0)


def points_within(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, threshold: float) -> np.ndarray:
    """Which points [N,3] lie closer than `threshold` to the triangle mesh [N] (bool): exactly
    `point_mesh_distance(points, vertices, faces, exact_within)[0] < threshold` for any exact_within >=
    threshold. One frame of `points_within_frames`."""
    return points_within_frames([points], np.asarray(vertices, dtype=np.float64)[None], faces, threshold)[0]


def points_within_frames(points: list[np.ndarray], vertices: np.ndarray, faces: np.ndarray,
                         threshold: float) -> list[np.ndarray]:
    """`points_within` for T frames of one mesh: points[t] [N_t,3] against vertices [T,V,3] (faces [F,3]
    shared), a bool [N_t] each.

    For a few points against each posed mesh (record's physics/label agreement gate: ~60 points a frame), where
    building `point_mesh_distance`'s KD-trees per frame costs more than the queries: brute force over the
    vertices and face centroids, with every frame's centroids, radii and longest edge in one vectorised pass.
    The candidate faces are a superset of `point_mesh_distance`'s (every face that can hold the minimum), and the
    distances are the same per-pair computation, so the minimum is the same float."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # MeshIndex's per-frame geometry, for every frame at once: [T, F, 3], [T, F], [T].
    centroids = face_centroids(vertices, faces)
    radius = face_radii(vertices, faces, centroids)
    max_edge = longest_edge(vertices, faces)
    out = []
    for t, pts in enumerate(points):
        pts = np.asarray(pts, dtype=np.float64)
        mask = np.zeros(len(pts), dtype=bool)
        for lo in range(0, len(pts), _WITHIN_BLOCK):  # bounded memory: [block, F] centroid distances at a time
            block = pts[lo : lo + _WITHIN_BLOCK]
            nearest = np.sqrt(_sq_dist(block, vertices[t]).min(axis=1))
            # A surface point lies within the longest edge of a vertex: beyond threshold + that, none is within.
            idx = np.flatnonzero(nearest <= threshold + max_edge[t] + CENTROID_SLACK)
            if not idx.size:
                continue
            # `_within`'s rule over all faces: a face whose centroid is farther than (nearest vertex + its
            # radius) cannot hold the minimum; the face of the nearest vertex always stays.
            centroid_dist = np.sqrt(_sq_dist(block[idx], centroids[t]))  # [M, F]
            rows, cols = np.nonzero(centroid_dist <= nearest[idx, None] + radius[t][None] + CENTROID_SLACK)
            best = _min_over_pairs(block[idx], vertices[t], faces, rows, cols)
            mask[lo + idx] = best < threshold
        out.append(mask)
    return out


def _within(cand: np.ndarray, centroid_dist: np.ndarray, nearest: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Candidate faces [M,K] with those that cannot hold the minimum set to -1: face i's centroid is farther than
    nearest [M] (the nearest vertex's distance) + its radius [F] (its points' largest distance to the centroid).

    Such a face is farther than the nearest vertex, so dropping it leaves every distance bit for bit as it was;
    of 96 candidates a few tens remain. The nearest centroid always stays, and CENTROID_SLACK keeps rounding from
    dropping a face at the bound."""
    keep = centroid_dist <= nearest[:, None] + radius[cand] + CENTROID_SLACK
    keep[:, 0] = True
    return np.where(keep, cand, -1)


def _min_over_faces(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Smallest distance from each point [M,3] to its candidate faces [M,K] (-1 = none; inf without any)."""
    rows, cols = np.nonzero(cand >= 0)
    return _min_over_pairs(points, vertices, faces, rows, cand[rows, cols])


def _min_over_pairs(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, rows: np.ndarray,
                    cand: np.ndarray) -> np.ndarray:
    """Smallest distance from each point [M,3] to the faces `cand` [P] paired with it by `rows` [P] (sorted);
    inf for a point without any."""
    tri = vertices[faces[cand]]  # [P, 3, 3]
    p = points[rows]
    closest = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    d = np.linalg.norm(p - closest, axis=1)
    out = np.full(len(points), np.inf)
    if len(d):
        starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        out[rows[starts]] = np.minimum.reduceat(d, starts)
    return out
