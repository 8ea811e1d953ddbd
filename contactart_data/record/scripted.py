"""The scripted operator: a manipulation program that opens the object like a person would, with no human."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contactart_data.hand.limits import JOINT_LIMITS
from contactart_data.hand.rotations import matrix_to_axis_angle_np

# Finger joints (MANO order 1..15) and the thumb, for pre-shaping and closing.
_FINGERS = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
_THUMB = [13, 14, 15]
PHASES = ("approach", "close", "open", "release", "withdraw")


def min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    """Minimum-jerk profile 10s^3 - 15s^4 + 6s^5 on [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """3x3 rotation by `angle` about unit `axis` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def part_motion(joint: dict, q: float) -> np.ndarray:
    """4x4 world transform that moves the part from rest to joint value q (canonical frame = world)."""
    out = np.eye(4)
    axis = np.asarray(joint["axis"], dtype=np.float64)
    rest = joint["limits"][0] if joint["limits"] else 0.0
    if joint["type"] == "prismatic":
        out[:3, 3] = axis * (q - rest)
    else:
        origin = np.asarray(joint["origin"], dtype=np.float64)
        rot = rotation_about(axis, q - rest)
        out[:3, :3] = rot
        out[:3, 3] = origin - rot @ origin
    return out


@dataclass(frozen=True)
class ScriptedParams:
    """Everything the seed decides about one scripted episode; stored in the episode attributes."""

    target_link: str
    grasp: str  # "hook_under" (horizontal bar or edge: fingers curl up) or "hook_side" (vertical bar)
    approach_distance: float
    approach_time: float
    close_time: float
    open_time: float
    release_time: float
    opening: float  # fraction of the joint range to open
    hesitation: float  # s of pause inside the opening motion
    wrist_jitter: tuple[float, float, float]
    finger_side: float  # +1 / -1: which way the fingers point along the bar

    def as_dict(self) -> dict:
        """Plain values for JSON."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def movable_parts(meta: dict) -> list[dict]:
    """Parts with a movable joint and an interaction target."""
    return [
        p
        for p in meta["parts"]
        if p["joint"] and p["joint"]["type"] in ("revolute", "prismatic", "continuous") and p["interaction_target"]
    ]


def sample_params(meta: dict, rng: np.random.Generator) -> ScriptedParams:
    """Sample the variety of one episode: target part, grasp, timing, opening, hesitation and wrist path."""
    parts = movable_parts(meta)
    if not parts:
        from contactart_data.errors import AssetError

        raise AssetError(f"asset {meta['id']} has no movable part with an interaction target")
    part = parts[int(rng.integers(len(parts)))]
    target = part["interaction_target"]
    across = np.asarray(target["extents"]) * (1.0 - np.abs(np.asarray(target["approach"])))
    grasp = "hook_under" if int(np.argmax(across)) != 2 else "hook_side"
    return ScriptedParams(
        target_link=part["link"],
        grasp=grasp,
        approach_distance=float(rng.uniform(0.10, 0.18)),
        approach_time=float(rng.uniform(0.8, 1.2)),
        close_time=float(rng.uniform(0.4, 0.6)),
        open_time=float(rng.uniform(1.6, 2.4)),
        release_time=float(rng.uniform(0.3, 0.5)),
        opening=float(rng.uniform(0.6, 0.9)),
        hesitation=float(rng.uniform(0.0, 0.3)),
        wrist_jitter=tuple(float(x) for x in rng.uniform(-0.01, 0.01, 3)),
        finger_side=float(rng.choice([-1.0, 1.0])),
    )


class ScriptedOperator:
    """Produces hand targets (pose[48], trans[3]) over time for one episode; `done` once withdrawn."""

    def __init__(self, meta: dict, params: ScriptedParams, keypoints_fn, rest_wrist: np.ndarray):
        """`keypoints_fn(pose[48], trans[3]) -> [21, 3]` is the hand layer at the episode's shape."""
        self.params = params
        part = next(p for p in meta["parts"] if p["link"] == params.target_link)
        self.joint = part["joint"]
        lo, hi = self.joint["limits"] if self.joint["limits"] else (0.0, 2 * np.pi)
        self.q_open = lo + params.opening * (hi - lo)
        target = part["interaction_target"]
        self.center = np.asarray(target["center"], dtype=np.float64) + np.asarray(params.wrist_jitter) * [0, 1, 1]
        extents = np.asarray(target["extents"], dtype=np.float64)
        self.approach = np.asarray(target["approach"], dtype=np.float64)
        self.rest_wrist = rest_wrist
        # Hand frame from its rest keypoints: fingers d, palm normal n (right hand), across a.
        kp = keypoints_fn(np.zeros(48), np.zeros(3))
        d = kp[12] - kp[0]
        d /= np.linalg.norm(d)
        a = kp[5] - kp[17]
        a -= d * (a @ d)
        a /= np.linalg.norm(a)
        n = np.cross(a, d)
        hand_basis = np.stack([d, n, np.cross(d, n)], axis=1)
        self.palm_local = kp[[0, 5, 9, 13, 17]].mean(axis=0)
        self.finger_local = kp[[6, 10, 14]].mean(axis=0)  # middle segments of index, middle, ring
        # Hook grasp: fingers point into the object along `approach`; the palm normal (the way the fingers
        # curl) is across the grasped bar or edge, so curling lifts the fingertips into the gap behind it.
        # The bar's axis: its longest side across the approach (a knob's depth along the approach never counts).
        across = extents * (1.0 - np.abs(self.approach))
        bar = np.eye(3)[int(np.argmax(across))]
        curl = np.cross(bar, self.approach)
        curl /= np.linalg.norm(curl)
        up = np.array([0.0, 0.0, 1.0])
        if abs(curl @ up) > 0.5:
            curl = curl * np.sign(curl @ up)  # under a horizontal bar or edge, curling upward
        else:
            curl = curl * params.finger_side  # beside a vertical bar, from either side
        d_w, n_w = self.approach, curl
        world_basis = np.stack([d_w, n_w, np.cross(d_w, n_w)], axis=1)
        self.rotation = world_basis @ hand_basis.T
        thickness = float(extents @ np.abs(curl))
        depth = float(extents @ np.abs(self.approach))
        # Handles (bars on posts, mushroom knobs, lip pulls) leave a gap behind the grasped region to hook into;
        # edges are held by pressing and friction.
        self._handle = target["kind"] == "handle"
        self._edge = target["kind"].endswith("edge")
        pre_pose = np.zeros(48)
        pre_pose[3:] = self.finger_pose(0.0)
        tips = (keypoints_fn(pre_pose, np.zeros(3))[[8, 12, 16]] - self.rest_wrist) @ self.rotation.T
        mean_tip = tips.mean(axis=0)
        if self._edge:
            # Nothing is behind an edge: the straight fingertips are aimed just below and in front of it, so
            # they end up pressing the front faces; moving along the part's arc drags the edge up by friction
            # until the curled tips get under it.
            mean_tip = ((keypoints_fn(np.zeros(48), np.zeros(3))[[8, 12, 16]] - self.rest_wrist) @ self.rotation.T).mean(0)
            reach, below = -0.005, curl @ (self.center - mean_tip) - 0.5 * thickness - 0.012
        else:
            # A bar: tips beyond it, in the gap, to hook it. A grip or knob: tips under it, to press and pull.
            if not self._handle:
                reach = 0.0
            elif meta["source"].get("kind") == "procedural":
                reach = 0.5 * depth + 0.015  # the target is the bar alone: the gap lies behind it
            else:
                reach = 0.5 * depth - 0.002  # imported handles include their posts: the face is the box's back
            gap = 0.008 if meta["source"].get("kind") == "procedural" else 0.012
            below = curl @ self.center - 0.5 * thickness - gap - (tips @ curl).max()
        # Fingertips centred on the target along the bar, `reach` past its centre along the approach.
        shift = (
            bar * (bar @ (self.center - mean_tip))
            + self.approach * (self.approach @ (self.center - mean_tip) + reach)
            + curl * below
        )
        self.grasp_trans = shift - self.rest_wrist  # x_world = R (x - J0) + J0 + trans
        self.start_trans = self.grasp_trans - self.approach * params.approach_distance
        t = params
        self.t_close = t.approach_time
        self.t_open = self.t_close + t.close_time
        self.t_release = self.t_open + t.open_time + t.hesitation
        self.t_withdraw = self.t_release + t.release_time
        self.t_end = self.t_withdraw + 0.5
        self.closure = 0.0  # 0 pre-shape .. 1 fully closed; set by the recorder from contacts
        # Hooks and grips curl firmly; on an edge the fingers stop at the first two contacts.
        self.min_closure = 0.0 if self._edge else 0.7
        self.q_target = lo

    def _trans_for(self, local_point: np.ndarray, world_point: np.ndarray) -> np.ndarray:
        # MANO: x_world = R (x - J0) + J0 + trans, with J0 the wrist joint at rest.
        return world_point - self.rotation @ (local_point - self.rest_wrist) - self.rest_wrist

    def finger_pose(self, closure: float) -> np.ndarray:
        """Finger axis-angle [45] from pre-shape (closure 0) to closed (1)."""
        euler = np.zeros((16, 3))
        # Straight fingers slide under a bar on the way in; closing curls them into the gap behind it.
        pre, full = (0.1, 0.9) if self._edge else (0.0, 1.0)
        flex = pre + (full - pre) * closure
        for j in _FINGERS:
            lo, hi = JOINT_LIMITS[j, 2]
            euler[j, 2] = np.clip(flex * (0.8 if j in (3, 6, 9, 12) else 1.0), lo, hi)
        for j in _THUMB:
            euler[j] = np.clip([0.2, 0.2, 0.3 + 0.3 * closure], JOINT_LIMITS[j, :, 0], JOINT_LIMITS[j, :, 1])
        return _euler_to_aa(euler[1:])

    def phase(self, t: float) -> str:
        """The phase of the program at time t."""
        if t < self.t_close:
            return "approach"
        if t < self.t_open:
            return "close"
        if t < self.t_release:
            return "open"
        if t < self.t_withdraw:
            return "release"
        return "withdraw"

    def command(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hand target (pose[48], trans[3]) at time t."""
        phase = self.phase(t)
        lo = self.joint["limits"][0] if self.joint["limits"] else 0.0
        rot, trans = self.rotation, self.grasp_trans
        closure = self.closure
        q = lo
        if phase == "approach":
            s = min_jerk(t / self.t_close)
            trans = self.start_trans + (self.grasp_trans - self.start_trans) * s
            closure = 0.0
        elif phase == "open" or phase == "release" or phase == "withdraw":
            move = t - self.t_open
            hes_start = 0.5 * self.params.open_time
            if move > hes_start:
                move = max(hes_start, move - self.params.hesitation)
            q = lo + (self.q_open - lo) * min_jerk(move / self.params.open_time)
            motion = part_motion(self.joint, q)
            grasp = np.eye(4)
            grasp[:3, :3] = rot
            grasp[:3, 3] = trans + self.rest_wrist  # the wrist joint's world position
            moved = motion @ grasp
            rot = moved[:3, :3]
            trans = moved[:3, 3] - self.rest_wrist
            if phase != "open":
                closure = max(0.0, closure * (1 - (t - self.t_release) / self.params.release_time))
            if phase == "withdraw":
                s = min_jerk((t - self.t_withdraw) / 0.5)
                trans = trans - rot @ (self.rotation.T @ self.approach) * 0.12 * s
        self.q_target = q
        pose = np.zeros(48)
        pose[:3] = matrix_to_axis_angle_np(rot[None])[0]
        pose[3:] = self.finger_pose(closure)
        return pose, trans


def _euler_to_aa(euler: np.ndarray) -> np.ndarray:
    from contactart_data.hand.rotations import euler_xyz_to_axis_angle_np

    return euler_xyz_to_axis_angle_np(euler).reshape(-1)
