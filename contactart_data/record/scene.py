"""The recording scene: one articulated object, one physical hand, and what the simulator knows about them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactart_data.assets import load_articulation
from contactart_data.hand.model import HandModel
from contactart_data.hand.sim_hand import DriveGains, SimHand
from contactart_data.sim import physics_scene

# Passive joint behaviour of the object: a little friction and damping, as real hinges and runners have.
JOINT_FRICTION = 0.02
JOINT_DAMPING = 0.3
# PhysX also reports speculative contact points up to its contact offset (a centimetre or two) away; only
# points this close are touching and are recorded as contacts.
CONTACT_SEPARATION = 0.001
# Fingers stiffer than SimHand's tracking defaults, so a hooked grasp holds while pulling a part open.
GRASP_GAINS = DriveGains(finger_stiffness=40.0, finger_damping=0.4, finger_force_limit=20.0)
# A friction grip (the scripted "press" on a solid handle): the fingers are braced, as a person stiffens them to
# press down on something and drag it. With the softer gains the fingertip stays put by friction while the
# fingers bend ~1 cm under the drag, and it ends up sliding off a 2 cm handle.
PRESS_GAINS = DriveGains(finger_stiffness=150.0, finger_damping=0.4, finger_force_limit=20.0)


@dataclass
class FrameState:
    """Everything recorded at one frame."""

    link_pose: np.ndarray  # [L, 7]
    qpos: np.ndarray  # [J]
    qvel: np.ndarray  # [J]
    hand_pose: np.ndarray  # [48]
    hand_trans: np.ndarray  # [3]
    hand_qpos: np.ndarray  # [H]
    contacts: np.ndarray  # [C, 13]: position 3, normal 3, impulse 3, separation 1, hand link, object link, 0


class RecordScene:
    """A SAPIEN physics scene holding the object (fixed base, canonical frame = world) and a SimHand."""

    def __init__(
        self,
        asset_dir: Path,
        meta: dict,
        hand_model: HandModel,
        hand_shape: np.ndarray,
        sim_hz: float,
        gains: DriveGains = GRASP_GAINS,
    ):
        self.scene = physics_scene()
        self.scene.set_timestep(1.0 / sim_hz)
        self.meta = meta
        self.object = load_articulation(self.scene, Path(asset_dir) / meta["urdf"])
        # Object parts ignore gravity: a teleoperated hand opens them, nothing else should (lids would fall).
        for link in self.object.links:
            link.disable_gravity = True
        for joint in self.object.active_joints:
            joint.set_friction(JOINT_FRICTION)
            joint.set_drive_properties(0.0, JOINT_DAMPING)
        self.link_names = [link.name for link in self.object.links]
        self.joint_names = [joint.name for joint in self.object.active_joints]
        limits = np.asarray(self.object.get_qlimits(), dtype=np.float64).reshape(-1, 2)
        self.qlimits = np.where(np.isfinite(limits), limits, np.array([0.0, 2 * np.pi]))
        rest = np.array([meta["rest_qpos"].get(n, 0.0) for n in self.joint_names])
        self.object.set_qpos(rest.astype(np.float32))
        self.hand = SimHand(self.scene, hand_model, hand_shape, gains=gains)
        self._hand_link = {self.hand.link_by_joint[j].entity: j for j in range(16)}
        self._object_link = {link.entity: i for i, link in enumerate(self.object.links)}

    def step(self, n: int = 1) -> None:
        """Advance the physics n steps."""
        for _ in range(n):
            self.scene.step()

    def contacts(self, max_separation: float = CONTACT_SEPARATION) -> np.ndarray:
        """Hand-object contacts of the last step as rows [position, normal (object to hand), impulse, separation,
        hand link, object link, 0]; points farther apart than `max_separation` are left out."""
        rows = []
        for contact in self.scene.get_contacts():
            a, b = (body.entity for body in contact.bodies)
            if a in self._hand_link and b in self._object_link:
                hand, obj, sign = self._hand_link[a], self._object_link[b], -1.0
            elif b in self._hand_link and a in self._object_link:
                hand, obj, sign = self._hand_link[b], self._object_link[a], 1.0
            else:
                continue
            for point in contact.points:
                if point.separation > max_separation:
                    continue
                # PhysX normals point from body 0 to body 1; store them from the object into the hand.
                normal = sign * np.asarray(point.normal, dtype=np.float64)
                rows.append([*point.position, *normal, *point.impulse, point.separation, hand, obj, 0.0])
        out = np.asarray(rows, dtype=np.float64).reshape(-1, 13)
        # PhysX reports contact pairs in no fixed order: sort them so a seed reproduces the arrays bit for bit.
        order = np.lexsort((out[:, 2], out[:, 1], out[:, 0], out[:, 11], out[:, 10]))
        return out[order]

    def state(self) -> FrameState:
        """The current state of object and hand (the hand's keypoints are posed from hand_pose and hand_trans
        for all frames at once: `SimHand.keypoints_batch`, as record_episode does)."""
        link_pose = np.array([[*link.entity_pose.p, *link.entity_pose.q] for link in self.object.links])
        pose, _, trans = self.hand.read_mano()
        return FrameState(
            link_pose=link_pose,
            qpos=np.asarray(self.object.get_qpos(), dtype=np.float64),
            qvel=np.asarray(self.object.get_qvel(), dtype=np.float64),
            hand_pose=pose,
            hand_trans=trans,
            hand_qpos=self.hand.qpos(),
            contacts=self.contacts(),
        )
