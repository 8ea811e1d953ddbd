"""Per-joint rotation limits, shared by the fitter and SimHand.

A finger joint's rotation is R = Rx(a) @ Ry(b) @ Rz(c) (intrinsic XYZ Euler angles) in its parent's frame, which at
rest is aligned with the hand frame: fingers point along -x, the back of the hand faces +y, the thumb is at +z.
So c is flexion (positive curls toward the palm), b is abduction (spread in the palm plane), a is twist about the
finger. SimHand builds exactly this chain of three revolute joints with these limits.
"""

from __future__ import annotations

import numpy as np

from contactart_data.conventions.keypoints import JOINT_NAMES

_INF = np.inf

# (a: twist about x, b: abduction about y, c: flexion about z), each (low, high) in radians.
_LIMITS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "wrist": ((-_INF, _INF), (-_INF, _INF), (-_INF, _INF)),  # global rotation: free
    "index1": ((-0.20, 0.20), (-0.35, 0.35), (-0.35, 1.60)),
    "index2": ((-0.10, 0.10), (-0.10, 0.10), (0.00, 1.85)),
    "index3": ((-0.10, 0.10), (-0.10, 0.10), (-0.10, 1.40)),
    "middle1": ((-0.20, 0.20), (-0.30, 0.30), (-0.35, 1.60)),
    "middle2": ((-0.10, 0.10), (-0.10, 0.10), (0.00, 1.85)),
    "middle3": ((-0.10, 0.10), (-0.10, 0.10), (-0.10, 1.40)),
    "pinky1": ((-0.20, 0.20), (-0.45, 0.30), (-0.35, 1.60)),
    "pinky2": ((-0.10, 0.10), (-0.10, 0.10), (0.00, 1.85)),
    "pinky3": ((-0.10, 0.10), (-0.10, 0.10), (-0.10, 1.40)),
    "ring1": ((-0.20, 0.20), (-0.30, 0.30), (-0.35, 1.60)),
    "ring2": ((-0.10, 0.10), (-0.10, 0.10), (0.00, 1.85)),
    "ring3": ((-0.10, 0.10), (-0.10, 0.10), (-0.10, 1.40)),
    # The thumb's flexion axis is diagonal in the hand frame, so it needs range on both x and z.
    "thumb1": ((-0.50, 0.60), (-0.50, 0.70), (-0.40, 0.80)),
    "thumb2": ((-0.20, 0.80), (-0.25, 0.25), (-0.20, 0.80)),
    "thumb3": ((-0.20, 0.90), (-0.20, 0.20), (-0.20, 0.90)),
}

# JOINT_LIMITS[j, axis] = (low, high) in radians for MANO joint j (JOINT_NAMES order), axis in (x, y, z).
JOINT_LIMITS: np.ndarray = np.array([_LIMITS[name] for name in JOINT_NAMES], dtype=np.float64)
JOINT_LIMITS.setflags(write=False)


def joint_limits(side: str = "right") -> np.ndarray:
    """JOINT_LIMITS for a right hand; for a left hand (the right mirrored in x) b and c swap sign and order."""
    if side == "right":
        return JOINT_LIMITS
    if side != "left":
        raise ValueError(f"unknown hand side {side!r}")
    # Mirroring x conjugates Rx(a) Ry(b) Rz(c) into Rx(a) Ry(-b) Rz(-c).
    left = JOINT_LIMITS.copy()
    left[:, 1:, :] = -JOINT_LIMITS[:, 1:, ::-1]
    left.setflags(write=False)
    return left


def sample_pose_in_limits(
    rng: np.random.Generator, n: int, margin: float = 0.0, side: str = "right"
) -> np.ndarray:
    """Random finger Euler angles [n, 15, 3] drawn uniformly inside the joint limits (shrunk by margin rad)."""
    limits = joint_limits(side)
    lo = limits[1:, :, 0] + margin
    hi = limits[1:, :, 1] - margin
    return rng.uniform(lo, hi, size=(n, 15, 3))
