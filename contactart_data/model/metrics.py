"""Object-pose metrics (paper Sec 5.2), with the definitions the paper leaves open fixed here.

- R_err: the geodesic angle arccos((tr(R_hat^T R) - 1) / 2) in degrees, per (frame, part);
- T_err: |c_hat - c| in cm, c the part's box centre in the camera frame (`part_center`, the mean of the 8
  corners), per (frame, part);
- 5deg5cm and 10deg10cm: the share of (frame, part) pairs with R_err <= 5 (10) degrees *and* T_err <= 5 (10) cm
  (a pair exactly on the boundary counts as under it);
- IoU: the exact volume IoU of the two oriented boxes (8 corners each, any corner order), per (frame, part);
  mIoU is its mean.
Pairs are the slots of a frame with at least MIN_POINTS of its (unique) points; the others are counted apart
(`few_points`): a part seen in 1-9 points does not determine a scale, not even for the oracle. A category's figure is the mean over its
pairs; a slot's over its pairs; the Average row is the unweighted mean over categories (as the paper's Tab 2).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

# Our choice (the paper is silent): on the test split of train5, 3% of visible laptop parts have < 10 points.
MIN_POINTS = 10
METRICS = ("5deg5cm", "10deg10cm", "mIoU", "R_err", "T_err")
# What the paper's Tab 2 prints, in its order, with the direction of "better".
TABLE_METRICS = (("5deg5cm", "5°5cm ↑", "%"), ("mIoU", "mIoU ↑", "%"), ("R_err", "R_err ↓", "°"),
                 ("T_err", "T_err ↓", "cm"))


def rotation_error_deg(r_pred: np.ndarray, r_true: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between rotations (..., 3, 3) -> (...)."""
    m = np.einsum("...ji,...jk->...ik", r_pred, r_true)
    cos = (np.trace(m, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_error_cm(c_pred: np.ndarray, c_true: np.ndarray) -> np.ndarray:
    """Distance in cm between points (..., 3) given in metres -> (...)."""
    return 100.0 * np.linalg.norm(np.asarray(c_pred) - np.asarray(c_true), axis=-1)


def within(r_err: np.ndarray, t_err: np.ndarray, deg: float, cm: float) -> np.ndarray:
    """(frame, part) pairs with both errors at or under the thresholds."""
    return (np.asarray(r_err) <= deg) & (np.asarray(t_err) <= cm)


def _planes(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward face normals (6, 3) and offsets (6,) of a box from its 8 corners, any corner order."""
    center = corners.mean(0)
    hull = ConvexHull(corners)
    normals, offsets = [], []
    for eq in hull.equations:                      # a x + b <= 0 inside; qhull may split a face in two
        n, b = eq[:3], eq[3]
        if not any(np.allclose(n, m, atol=1e-9) for m in normals):
            normals.append(n)
            offsets.append(-b)
    normals, offsets = np.array(normals), np.array(offsets)
    assert (normals @ center - offsets < 0).all()
    return normals, offsets


def _edges(corners: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The 12 edges (12, 2, 3) of a box in any corner order: corner pairs on two common faces."""
    scale = max(1.0, float(np.abs(offsets).max()))
    on = np.abs(corners @ normals.T - offsets) <= 1e-7 * scale          # (8, 6) corner on face
    share = on.astype(np.int64) @ on.T.astype(np.int64)                 # faces shared by two corners
    i, j = np.nonzero(np.triu(share == 2, 1))
    return np.stack([corners[i], corners[j]], axis=1)


def box_iou(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> float:
    """Exact volume IoU of two oriented boxes given by their corners (8, 3), in any corner order.

    The intersection of two convex polytopes is convex and its vertices are: corners of either box inside the
    other, and crossings of either box's edges with the other's faces. Its volume is that of their convex hull.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return 0.0                                                      # a failed prediction overlaps nothing
    try:
        vol_a, vol_b = ConvexHull(a).volume, ConvexHull(b).volume
    except QhullError:
        return 0.0
    pts = []
    for x, y in ((a, b), (b, a)):
        n, off = _planes(y)
        inside = (x @ n.T - off <= tol * max(1.0, np.abs(off).max())).all(1)
        pts.append(x[inside])
        e = _edges(x, *_planes(x))                                      # (12, 2, 3)
        p0, d = e[:, 0], e[:, 1] - e[:, 0]
        den = d @ n.T                                                   # (12, 6)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (off[None] - p0 @ n.T) / den
            lam = np.where(np.isfinite(lam), lam, -1.0)
        ok = (np.abs(den) > 1e-12) & (lam >= 0) & (lam <= 1)
        cand = p0[:, None] + lam[..., None] * d[:, None]                # (12, 6, 3)
        cand = cand[ok]
        if len(cand):
            keep = (cand @ n.T - off <= 1e-9 * max(1.0, np.abs(off).max()) + 1e-12).all(1)
            pts.append(cand[keep])
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(pts) < 4:
        return 0.0
    try:
        inter = ConvexHull(pts).volume
    except QhullError:                                                  # flat: touching boxes
        return 0.0
    return float(inter / (vol_a + vol_b - inter))


def box_ious(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`box_iou` over leading axes: a, b (..., 8, 3) -> (...)."""
    a, b = np.asarray(a), np.asarray(b)
    flat = [box_iou(x, y) for x, y in zip(a.reshape(-1, 8, 3), b.reshape(-1, 8, 3), strict=True)]
    return np.array(flat, dtype=np.float64).reshape(a.shape[:-2])


def pair_metrics(rot_pred: np.ndarray, center_pred: np.ndarray, boxes_pred: np.ndarray, rot_true: np.ndarray,
                 center_true: np.ndarray, boxes_true: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pair errors of M (frame, part) pairs: rotations (M, 3, 3), centres (M, 3), boxes (M, 8, 3)."""
    r = rotation_error_deg(rot_pred, rot_true)
    t = translation_error_cm(center_pred, center_true)
    return {"R_err": r, "T_err": t, "IoU": box_ious(boxes_pred, boxes_true),
            "5deg5cm": within(r, t, 5.0, 5.0), "10deg10cm": within(r, t, 10.0, 10.0)}


def summarise(pairs: dict[str, np.ndarray]) -> dict[str, float]:
    """Means of per-pair errors: 5deg5cm, 10deg10cm and mIoU in %, R_err in degrees, T_err in cm."""
    n = len(pairs["R_err"])
    if n == 0:
        return {m: float("nan") for m in METRICS} | {"pairs": 0}
    return {"5deg5cm": 100.0 * float(np.mean(pairs["5deg5cm"])),
            "10deg10cm": 100.0 * float(np.mean(pairs["10deg10cm"])),
            "mIoU": 100.0 * float(np.mean(pairs["IoU"])), "R_err": float(np.mean(pairs["R_err"])),
            "T_err": float(np.mean(pairs["T_err"])), "pairs": n}


def average_row(per_category: dict[str, dict[str, float]]) -> dict[str, float]:
    """The unweighted mean over categories of each metric (the paper's Average row)."""
    cats = list(per_category.values())
    out = {m: float(np.mean([c[m] for c in cats])) for m in METRICS}
    out["pairs"] = int(sum(c["pairs"] for c in cats))
    return out


__all__ = ["METRICS", "TABLE_METRICS", "average_row", "box_iou", "box_ious", "pair_metrics",
           "rotation_error_deg", "summarise", "translation_error_cm", "within"]
