"""Hand joint and keypoint order: MANO's 16-joint kinematic tree, the 21 keypoints, and MediaPipe's landmarks.

The 21-keypoint order is the one manopth outputs (wrist, then thumb, index, middle, ring, pinky, each from the
base joint to the tip). It is the same order as MediaPipe's 21 hand landmarks and OpenPose's hand model, so the
mapping to MediaPipe is the identity; it is still spelled out here so that no caller has to assume it.
"""

from __future__ import annotations

import numpy as np

# MANO's 16 joints in the model file's order (kintree_table columns, J_regressor rows, weights columns).
JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index1",
    "index2",
    "index3",
    "middle1",
    "middle2",
    "middle3",
    "pinky1",
    "pinky2",
    "pinky3",
    "ring1",
    "ring2",
    "ring3",
    "thumb1",
    "thumb2",
    "thumb3",
)
NUM_JOINTS = 16

# Parent of each joint (MANO kintree_table row 0); the wrist is the root.
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)

# Fingers in keypoint order, each with its three MANO joints (base to distal).
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")
FINGER_JOINTS: dict[str, tuple[int, int, int]] = {
    "thumb": (13, 14, 15),
    "index": (1, 2, 3),
    "middle": (4, 5, 6),
    "ring": (10, 11, 12),
    "pinky": (7, 8, 9),
}

# The 21 keypoints. Entries 0..15 of the layer's "joints + 5 fingertip vertices" array (fingertips appended in
# FINGERS order as entries 16..20) are reordered by KEYPOINT_FROM_JOINTS_AND_TIPS into this order.
KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb1",
    "thumb2",
    "thumb3",
    "thumb_tip",
    "index1",
    "index2",
    "index3",
    "index_tip",
    "middle1",
    "middle2",
    "middle3",
    "middle_tip",
    "ring1",
    "ring2",
    "ring3",
    "ring_tip",
    "pinky1",
    "pinky2",
    "pinky3",
    "pinky_tip",
)
NUM_KEYPOINTS = 21
KEYPOINT_FROM_JOINTS_AND_TIPS: tuple[int, ...] = (
    0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20,
)  # fmt: skip
FINGERTIP_KEYPOINTS: tuple[int, ...] = (4, 8, 12, 16, 20)

# Parent of each keypoint (the skeleton drawn between keypoints).
KEYPOINT_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)

# MediaPipe Hands' 21 landmarks, in MediaPipe's index order.
MEDIAPIPE_NAMES: tuple[str, ...] = (
    "WRIST",
    "THUMB_CMC",
    "THUMB_MCP",
    "THUMB_IP",
    "THUMB_TIP",
    "INDEX_FINGER_MCP",
    "INDEX_FINGER_PIP",
    "INDEX_FINGER_DIP",
    "INDEX_FINGER_TIP",
    "MIDDLE_FINGER_MCP",
    "MIDDLE_FINGER_PIP",
    "MIDDLE_FINGER_DIP",
    "MIDDLE_FINGER_TIP",
    "RING_FINGER_MCP",
    "RING_FINGER_PIP",
    "RING_FINGER_DIP",
    "RING_FINGER_TIP",
    "PINKY_MCP",
    "PINKY_PIP",
    "PINKY_DIP",
    "PINKY_TIP",
)
# MEDIAPIPE_TO_KEYPOINT[i] is our keypoint index for MediaPipe landmark i (identity today); convert with
# mediapipe_to_keypoints() rather than indexing by hand so that code stays right if the table ever changes.
MEDIAPIPE_TO_KEYPOINT: tuple[int, ...] = tuple(range(21))

# Fingertip vertex ids of the official MANO meshes (manopth's choice), in FINGERS order.
MANO_TIP_VERTEX_IDS: dict[str, tuple[int, int, int, int, int]] = {
    "right": (745, 317, 444, 556, 673),
    "left": (745, 317, 445, 556, 673),
}


def mediapipe_to_keypoints(landmarks: np.ndarray) -> np.ndarray:
    """Reorder MediaPipe landmarks [..., 21, D] (numpy or torch) into our keypoint order."""
    order = [0] * NUM_KEYPOINTS
    for mp_index, kp_index in enumerate(MEDIAPIPE_TO_KEYPOINT):
        order[kp_index] = mp_index
    return landmarks[..., order, :]
