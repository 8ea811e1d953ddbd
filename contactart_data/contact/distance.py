"""Exact point-to-triangle-mesh distance, vectorised, for points near a mesh."""

from __future__ import annotations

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


def point_mesh_distance(
    points: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    exact_within: float = 0.01,
    k: int = 96,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance [N] from each point to the triangle mesh, and whether it is exact [N].

    Exact (to float64) for every point within `exact_within` of the mesh; for the others it is a lower bound
    that is at least `exact_within` (from the mesh's bounding box or the nearest vertex)."""
    points = np.asarray(points, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # Most samples of a large object are far from the hand: their distance to its bounding box bounds them.
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    box = np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)
    dist = np.maximum(box, exact_within)
    exact = np.zeros(len(points), dtype=bool)
    near = np.flatnonzero(box <= exact_within)
    if near.size == 0:
        return dist, exact
    nearest = np.full(len(points), np.inf)
    nearest[near], _ = cKDTree(vertices).query(points[near])
    tri = vertices[faces]
    # Every surface point lies within the longest edge of a vertex, so (nearest vertex - longest edge) is a
    # lower bound: points where even that exceeds exact_within need no exact distance.
    max_edge = float(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max())
    dist[near] = np.maximum(nearest[near] - max_edge, dist[near])
    idx = near[nearest[near] <= exact_within + max_edge]
    exact[idx] = True
    if idx.size == 0:
        return dist, exact
    centroids = tri.mean(axis=1)
    # Every point of a triangle lies within `reach` of its centroid, so the closest triangle's centroid is within
    # (true distance + reach) <= (nearest vertex distance + reach). The k nearest centroids cover that radius
    # unless the k-th is nearer; those few points get a radius query.
    reach = float(np.linalg.norm(tri - centroids[:, None, :], axis=2).max())
    tree = cKDTree(centroids)
    k = min(k, len(faces))
    knn_d, knn_i = tree.query(points[idx], k=k)
    knn_d, knn_i = knn_d.reshape(len(idx), k), knn_i.reshape(len(idx), k)
    best = _min_over_faces(points[idx], vertices, faces, knn_i)
    short = np.flatnonzero(knn_d[:, -1] < nearest[idx] + reach)
    if short.size and k < len(faces):
        # A second, wider vectorised pass; a radius query only for what is left.
        k2 = min(4 * k, len(faces))
        d2, i2 = tree.query(points[idx[short]], k=k2)
        d2, i2 = d2.reshape(len(short), k2), i2.reshape(len(short), k2)
        best[short] = _min_over_faces(points[idx[short]], vertices, faces, i2)
        short = short[d2[:, -1] < nearest[idx[short]] + reach]
    for j in short:
        ball = tree.query_ball_point(points[idx[j]], nearest[idx[j]] + reach)
        best[j] = _min_over_faces(points[idx[j]][None], vertices, faces, np.asarray(ball)[None])[0]
    dist[idx] = best
    return dist, exact


def _min_over_faces(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Smallest distance from each point [M,3] to its candidate faces [M,K] (-1 = none)."""
    m, kk = cand.shape
    valid = cand >= 0
    tri = vertices[faces[np.where(valid, cand, 0)]]  # [M, K, 3, 3]
    p = np.repeat(points[:, None, :], kk, axis=1).reshape(-1, 3)
    tri = tri.reshape(-1, 3, 3)
    closest = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    d = np.linalg.norm(p - closest, axis=1).reshape(m, kk)
    return np.where(valid, d, np.inf).min(axis=1)
