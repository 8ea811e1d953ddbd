"""Part-level NOCS and part boxes: the one place the dataset computes them (see docs/conventions.md).

A part k has, from its asset metadata, a box centre c_k and extents e_k in the *part rest frame* (the object's
canonical frame with every joint at its rest value), and a NOCS scale s_k = |e_k| (the box diagonal, as in
NOCS, Wang et al. 2019). Its part pose P_k = (R_k, t_k) maps the rest frame to the current frame:
P_k = T_link(q) @ inv(T_link(rest)), see `part_pose`. Then

    NOCS(p) = (R_k^T (p - t_k) - c_k) / s_k + 0.5        (inside [0, 1]^3 for points on the part)

Box corners are numbered by the bits of the index i = 4 bx + 2 by + bz: corner i lies at
c + e/2 * (2 bx - 1, 2 by - 1, 2 bz - 1), so corner 0 is (-x, -y, -z), corner 1 is (-x, -y, +z), corner 7 is
(+x, +y, +z). Functions take numpy arrays or torch tensors and broadcast over leading dimensions.
"""

from __future__ import annotations

import numpy as np

from contactart_data.conventions.frames import array_lib, as_like, invert_pose, transform_points

# Corner i = centre + extents / 2 * BOX_CORNER_SIGNS[i].
BOX_CORNER_SIGNS = (
    np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64) * 2.0 - 1.0
)
# The 12 edges as corner-index pairs (corners differing in one bit).
BOX_EDGES = np.array([(i, i | b) for b in (4, 2, 1) for i in range(8) if not i & b], dtype=np.int64)
# The 6 faces as 4 corner indices in cyclic order, in the order -x, +x, -y, +y, -z, +z.
BOX_FACES = np.array(
    [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]], dtype=np.int64
)


def tight_box(points) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned tight box (centre, extents) of points (N, 3)."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2.0, hi - lo


def nocs_scale(extents):
    """NOCS scale of a box: its diagonal length."""
    extents = as_like(extents, extents)
    return array_lib(extents).sqrt((extents * extents).sum(-1))


def box_corners(center, extents):
    """The 8 corners (..., 8, 3) of axis-aligned boxes, in the documented corner order."""
    center = as_like(center, center)
    extents = as_like(extents, center)
    signs = as_like(BOX_CORNER_SIGNS, center)
    return center[..., None, :] + extents[..., None, :] / 2.0 * signs


def pose_box(center, extents, pose):
    """Corners (..., 8, 3) of the rest-frame box (center, extents) moved by part pose(s) (..., 4, 4)."""
    corners = box_corners(center, extents)
    return transform_points(corners, as_like(pose, corners))


def part_pose(link_pose, rest_link_pose):
    """Part pose P_k mapping the part rest frame to the current frame: link_pose @ inv(rest_link_pose)."""
    rest = as_like(rest_link_pose, link_pose)
    return link_pose @ invert_pose(rest)


def points_to_nocs(points, center, scale, pose=None):
    """NOCS of points (..., N, 3) on a part: (R^T (p - t) - c) / s + 0.5; `pose` None means the rest frame."""
    if pose is not None:
        points = transform_points(points, invert_pose(as_like(pose, points)))
    center = as_like(center, points)
    scale = as_like(scale, points)
    return (points - center[..., None, :]) / scale[..., None, None] + 0.5


def nocs_to_points(nocs, center, scale, pose=None):
    """Inverse of `points_to_nocs`: p = R ((n - 0.5) s + c) + t."""
    center = as_like(center, nocs)
    scale = as_like(scale, nocs)
    points = (nocs - 0.5) * scale[..., None, None] + center[..., None, :]
    if pose is not None:
        points = transform_points(points, as_like(pose, points))
    return points


def nocs_box(extents):
    """The part box in NOCS coordinates: centre (0.5, 0.5, 0.5) and extents e / |e|."""
    extents = as_like(extents, extents)
    return 0.5 + 0.0 * extents, extents / nocs_scale(extents)[..., None]


def points_in_box(points, center, extents, pose=None, tol: float = 0.0):
    """Boolean mask (..., N): which points lie in the (posed) box, with tolerance `tol` in metres."""
    if pose is not None:
        points = transform_points(points, invert_pose(as_like(pose, points)))
    center = as_like(center, points)
    half = as_like(extents, points) / 2.0 + tol
    inside = abs(points - center[..., None, :]) <= half[..., None, :]
    return inside.all(-1)


def umeyama_targets(part_rot, part_trans, part_scale, box_center, box_extents, nocs_center):
    """The pose targets of the Umeyama form p = s R n + T, which maps a part's NOCS n to its (camera) point p.

    Inputs (broadcast over leading dims): part_rot (..., 3, 3) and part_trans (..., 3), the part pose (rest frame
    to camera); part_scale (...,) the NOCS scale s; box_center, box_extents and nocs_center (..., 3) in the rest
    frame. From NOCS(p) = (R^T (p - t) - c) / s + 0.5:

        p = s R n + T,   T = R c + t - 0.5 s R 1

    Returns (s (...,), T (..., 3), nocs_box (..., 8, 3): the part box's corners in NOCS coordinates, and
    part_center (..., 3): the box centre in the camera frame = the mean of the posed box corners, where T_err is
    measured)."""
    rot = as_like(part_rot, part_rot)
    trans, scale = as_like(part_trans, rot), as_like(part_scale, rot)
    center, extents, c = as_like(box_center, rot), as_like(box_extents, rot), as_like(nocs_center, rot)
    lib = array_lib(rot)
    half = 0.5 * scale[..., None] * rot.sum(-1)  # 0.5 s R 1 (R 1 = the row sums)
    T = (rot @ c[..., None])[..., 0] + trans - half
    safe = lib.where(scale > 0, scale, 1.0 + 0.0 * scale)  # padded slots have s = 0
    nocs_box = box_corners((center - c) / safe[..., None] + 0.5, extents / safe[..., None])
    part_center = (rot @ center[..., None])[..., 0] + trans
    return scale, T, nocs_box, part_center
