"""Automatic QA of recorded episodes: the failures a person used to catch by watching every sequence."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

ACCIDENTAL_TOUCH = "accidental_touch"
OUT_OF_BOUNDS = "hand_out_of_bounds"
INIT_PENETRATION = "init_penetration"
NEVER_REACHED = "never_reached_target"
NOT_OPENED = "target_not_opened"
# Physics touched where the labels see no contact: the share of PhysX contact points with a labelled contact
# sample within agreement_radius is below physics_agreement (record/episode.py computes it as labels would).
PHYSICS_LABEL_MISMATCH = "physics_label_mismatch"
REASONS = (ACCIDENTAL_TOUCH, OUT_OF_BOUNDS, INIT_PENETRATION, NEVER_REACHED, NOT_OPENED, PHYSICS_LABEL_MISMATCH)


@dataclass(frozen=True)
class QAConfig:
    """Thresholds of the QA checks; stored with every episode."""

    other_joint_motion: float = 0.05  # fraction of a non-target joint's range it may move
    workspace_margin: float = 0.5  # m the hand may go beyond the object's box grown by its largest side
    penetration: float = 0.004  # m of penetration allowed in the first frames
    init_frames: int = 3  # frames checked for initial penetration
    min_opening: float = 0.2  # fraction of the target joint's range it must open
    physics_agreement: float = 0.9  # least share of PhysX contacts with a label within agreement_radius (0: off)
    agreement_radius: float = 0.01  # m, as the label stage's stored agreement
    label_threshold: float = 0.005  # m: the contact threshold the gate labels with (the label stage's default)

    def as_dict(self) -> dict:
        """Plain values for the episode attributes."""
        return asdict(self)


def check_episode(
    qpos: np.ndarray,
    qlimits: np.ndarray,
    target_joint: int,
    hand_points: np.ndarray,
    object_box: tuple[np.ndarray, np.ndarray],
    contact_offsets: np.ndarray,
    contact_separation: np.ndarray,
    contact_links: np.ndarray,
    target_links: set[int],
    config: QAConfig | None = None,
    part_boxes: list[tuple[np.ndarray, np.ndarray]] = (),
) -> list[str]:
    """Reasons an episode failed (empty when it passed).

    qpos [T,J] object joints; qlimits [J,2]; hand_points [T,K,3] world (keypoints); object_box (lo, hi) world
    at rest; contacts flat with offsets [T+1]; contact_links [C,2] (hand link, object link index);
    target_links: object link indices that count as touching the target (the part and its handle);
    part_boxes: (centre, extents) of every part at rest, in the world, for the first-frame penetration test.
    """
    config = config or QAConfig()
    reasons = []
    span = np.maximum(qlimits[:, 1] - qlimits[:, 0], 1e-6)
    motion = (qpos.max(axis=0) - qpos.min(axis=0)) / span
    others = [j for j in range(qpos.shape[1]) if j != target_joint]
    if others and (motion[others] > config.other_joint_motion).any():
        reasons.append(ACCIDENTAL_TOUCH)
    lo, hi = (np.asarray(b) for b in object_box)
    grow = float((hi - lo).max())  # opened doors and lids sweep up to the object's size beyond its rest box
    lo, hi = lo - grow, hi + grow
    outside = (hand_points < lo - config.workspace_margin) | (hand_points > hi + config.workspace_margin)
    if outside.any():
        reasons.append(OUT_OF_BOUNDS)
    first = int(contact_offsets[min(config.init_frames, len(contact_offsets) - 1)])
    inside = any(
        (np.abs(hand_points[0] - np.asarray(c)) < np.asarray(e) / 2 - config.penetration).all(axis=1).any()
        for c, e in part_boxes
    )
    if inside or (first and (contact_separation[:first] < -config.penetration).any()):
        reasons.append(INIT_PENETRATION)
    if not any(int(link) in target_links for link in contact_links[:, 1]):
        reasons.append(NEVER_REACHED)
    opened = (qpos[:, target_joint] - qlimits[target_joint, 0]).max() / span[target_joint]
    if opened < config.min_opening:
        reasons.append(NOT_OPENED)
    return reasons
