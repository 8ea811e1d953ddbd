"""The scripted operator: a manipulation program that opens the object like a person would, with no human."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactart_data.conventions.frames import axis_angle_to_matrix
from contactart_data.hand.limits import JOINT_LIMITS
from contactart_data.hand.rotations import matrix_to_axis_angle_np

# Finger joints (MANO order 1..15) and the thumb, for pre-shaping and closing.
_FINGERS = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
_THUMB = [13, 14, 15]
PHASES = ("approach", "close", "open", "release", "withdraw")


def min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    """Minimum-jerk profile 10s^3 - 15s^4 + 6s^5 on [0, 1]."""
    # np.minimum/np.maximum select exactly what np.clip does (and keep its np.float64 for a float), without its
    # ~10 us wrapper: this runs every physics step.
    s = np.minimum(np.maximum(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def part_motion(joint: dict, q: float) -> np.ndarray:
    """4x4 world transform that moves the part from rest to joint value q (canonical frame = world)."""
    out = np.eye(4)
    axis = np.asarray(joint["axis"], dtype=np.float64)
    rest = joint["limits"][0] if joint["limits"] else 0.0
    if joint["type"] == "prismatic":
        out[:3, 3] = axis * (q - rest)
    else:
        origin = np.asarray(joint["origin"], dtype=np.float64)
        rot = axis_angle_to_matrix(axis, q - rest)
        out[:3, :3] = rot
        out[:3, 3] = origin - rot @ origin
    return out


@dataclass(frozen=True)
class ScriptedParams:
    """Everything the seed decides about one scripted episode; stored in the episode attributes."""

    target_link: str
    grasp: str  # "hook_under" (horizontal bar or edge: fingers curl up), "hook_side" (vertical bar) or "press"
    # (a solid handle with no finger gap: the fingertips press on it and drag it by friction)
    approach_distance: float
    approach_time: float
    close_time: float
    open_time: float
    release_time: float
    opening: float  # fraction of the joint range to open
    hesitation: float  # s of pause inside the opening motion
    wrist_jitter: tuple[float, float, float]
    finger_side: float  # +1 / -1: which way the fingers point along the bar
    # The "wide" operator's extra variety (issue 16; RecordOptions.variety). Their defaults are the narrow
    # operator, which draws none of them, so recipes and seeds from before record the same episodes.
    variety: str = "narrow"  # narrow | wide
    grasp_offset: float = 0.0  # grasp point along the bar or edge, as a fraction of its length from the centre
    wrist_roll: float = 0.0  # rad about the approach direction
    wrist_pitch: float = 0.0  # rad about the bar: the fingers tilted up or down from the approach
    finger_flex: float = 1.0  # scales the fingers' flexion (pre-shape and closed)
    thumb_flex: float = 0.3  # the thumb's flexion before closing (rad per joint)

    def as_dict(self) -> dict:
        """Plain values for JSON; a narrow episode's attributes carry none of the wide fields (as before them)."""
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}
        if self.variety == "narrow":
            for k in WIDE_FIELDS:
                out.pop(k)
        return out


def movable_parts(meta: dict) -> list[dict]:
    """Parts with a movable joint and an interaction target."""
    return [
        p
        for p in meta["parts"]
        if p["joint"] and p["joint"]["type"] in ("revolute", "prismatic", "continuous") and p["interaction_target"]
    ]


FINGER_CLEARANCE = 0.004  # m: half the thickness of free space a fingertip needs to get behind a handle


def _collision_hulls(asset_dir: Path, meta: dict) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every collision element of the object at rest, as PhysX sees it: (A, b, aabb [2, 3]) with the convex
    set {x: A x + b <= 0} (a mesh is its convex hull, a box its box), in the canonical frame."""
    import trimesh
    from scipy.spatial import ConvexHull

    from contactart_data.assets.mesh import load_mesh_file
    from contactart_data.assets.urdf import link_poses, read_urdf

    robot = read_urdf(Path(asset_dir) / meta["urdf"])
    poses = link_poses(robot, meta.get("rest_qpos"))
    hulls = []
    for link in robot.links:
        for geom in link.collisions:
            if geom.kind == "mesh":
                points = np.asarray(load_mesh_file(Path(asset_dir) / geom.filename).vertices) * geom.size
            else:
                points = np.asarray(trimesh.creation.box(extents=geom.size).vertices)
            pose = poses[link.name] @ geom.origin
            points = points @ pose[:3, :3].T + pose[:3, 3]
            try:
                eq = ConvexHull(points).equations
            except Exception:  # flat or degenerate element (QhullError): it encloses no volume
                continue
            hulls.append((eq[:, :3], eq[:, 3], np.stack([points.min(0), points.max(0)])))
    return hulls


def handle_has_gap(asset_dir: Path, meta: dict, part: dict) -> bool:
    """Whether a fingertip can get behind the part's handle: a bar on posts, a knob's head or a pull's lip leaves
    free space between the grasped region and the face it stands on; a solid block (common in PartNet-Mobility,
    where each mesh collides as its convex hull) leaves none, and a hook there only pushes the part shut.

    Tested on the collision geometry at rest, in the slice through the handle's centre spanned by the approach
    and the across-bar direction: free space shrunk by FINGER_CLEARANCE, flood-filled from in front of the
    handle, must reach a point directly behind material of the handle, within 1.5 cm of the target box's back."""
    from scipy import ndimage

    target = part["interaction_target"]
    center = np.asarray(target["center"], dtype=np.float64)
    extents = np.asarray(target["extents"], dtype=np.float64)
    approach = np.asarray(target["approach"], dtype=np.float64)
    across = extents * (1.0 - np.abs(approach))
    bar = np.eye(3)[int(np.argmax(across))]
    side = np.cross(bar, approach)
    side /= np.linalg.norm(side)
    depth, thickness = float(extents @ np.abs(approach)), float(extents @ np.abs(side))
    step = 0.001
    u = np.arange(-(0.5 * depth + 0.03), 0.5 * depth + 0.04, step)  # along -approach: out of the object
    v = np.arange(-(0.5 * thickness + 0.04), 0.5 * thickness + 0.04 + step / 2, step)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    points = center - np.outer(uu.ravel(), approach) + np.outer(vv.ravel(), side)
    lo, hi = points.min(0), points.max(0)
    solid = np.zeros(len(points), dtype=bool)
    handle = np.zeros(len(points), dtype=bool)
    box = (np.abs(points - center) <= extents / 2 + 1e-9).all(axis=1)
    for a, b, aabb in _collision_hulls(asset_dir, meta):
        if (aabb[0] > hi).any() or (aabb[1] < lo).any():
            continue
        inside = (points @ a.T + b <= 1e-9).all(axis=1)
        solid |= inside
        handle |= inside & box
    solid = solid.reshape(uu.shape)
    handle = handle.reshape(uu.shape)
    radius = int(round(FINGER_CLEARANCE / step))
    disk = np.hypot(*np.mgrid[-radius : radius + 1, -radius : radius + 1]) <= radius
    free = ~ndimage.binary_dilation(solid, structure=disk)
    labels, _ = ndimage.label(free)
    outside = set(np.unique(labels[-1, :])) - {0}  # the free space in front of the handle
    reachable = np.isin(labels, list(outside))
    # Directly behind the handle: deeper than its front-most material in the same across-bar column.
    behind = np.zeros_like(free)
    for j in np.flatnonzero(handle.any(axis=0) & (np.abs(v) < 0.5 * thickness)):
        front = int(np.flatnonzero(handle[:, j]).max())
        behind[:front, j] = True
    behind &= (uu >= -(0.5 * depth + 0.015))
    return bool((reachable & behind).any())


def sample_params(meta: dict, rng: np.random.Generator, asset_dir: Path | None = None,
                  variety: str = "narrow") -> ScriptedParams:
    """Sample the variety of one episode: target part, grasp, timing, opening, hesitation and wrist path.

    With `asset_dir`, a handle with no finger gap behind it (see `handle_has_gap`) is pressed, not hooked.
    `variety="wide"` (issue 16: the narrow operator's grasps vary little across episodes, docs/results.md)
    also draws where along the handle the hand grasps, the wrist's roll and pitch, the fingers' flexion and the
    thumb's, and widens the ranges of the timing (speed) and of the opening; "narrow" draws exactly what it
    always did, in the same order, so its episodes are unchanged."""
    if variety not in VARIETIES:
        raise ValueError(f"unknown variety {variety!r}; known: {', '.join(VARIETIES)}")
    parts = movable_parts(meta)
    if not parts:
        from contactart_data.errors import AssetError

        raise AssetError(f"asset {meta['id']} has no movable part with an interaction target")
    part = parts[int(rng.integers(len(parts)))]
    target = part["interaction_target"]
    across = np.asarray(target["extents"]) * (1.0 - np.abs(np.asarray(target["approach"])))
    grasp = "hook_under" if int(np.argmax(across)) != 2 else "hook_side"
    if asset_dir is not None and target["kind"] == "handle" and not handle_has_gap(asset_dir, meta, part):
        grasp = "press"
    draws = {k: float(rng.uniform(*r)) for k, r in _RANGES[variety].items()}
    draws["wrist_jitter"] = tuple(float(x) for x in rng.uniform(-0.01, 0.01, 3))
    draws["finger_side"] = float(rng.choice([-1.0, 1.0]))
    if variety == "wide":
        draws["variety"] = "wide"
        draws.update({k: float(rng.uniform(*r)) for k, r in _WIDE_EXTRA.items()})
    return ScriptedParams(target_link=part["link"], grasp=grasp, **draws)


# The uniform ranges each variety draws, in the order drawn (narrow's order and ranges are those of every dataset
# before issue 16). Wide's are our choices, each the widest that kept the grasps physically plausible for the
# operator's geometry (docs/record.md, "Variety"): the motion 0.6x-1.5x as fast, the opening and the approach
# wider; then its extra draws: the grasp point within the middle 70% of the bar or edge (past that a procedural
# bar's posts are in the way), roll and pitch within 20 and 10 degrees (a hook's fingers still curl across the
# bar: cos 20 deg = 0.94), flexion within +-20%.
_RANGES = {
    "narrow": {"approach_distance": (0.10, 0.18), "approach_time": (0.8, 1.2), "close_time": (0.4, 0.6),
               "open_time": (1.6, 2.4), "release_time": (0.3, 0.5), "opening": (0.6, 0.9),
               "hesitation": (0.0, 0.3)},
    "wide": {"approach_distance": (0.08, 0.22), "approach_time": (0.6, 1.4), "close_time": (0.3, 0.7),
             "open_time": (1.3, 3.2), "release_time": (0.3, 0.6), "opening": (0.45, 0.95),
             "hesitation": (0.0, 0.5)},
}
_WIDE_EXTRA = {"grasp_offset": (-0.35, 0.35), "wrist_roll": (-np.radians(20), np.radians(20)),
               "wrist_pitch": (-np.radians(10), np.radians(10)), "finger_flex": (0.8, 1.2),
               "thumb_flex": (0.1, 0.6)}
VARIETIES = tuple(_RANGES)
WIDE_FIELDS = ("variety", *_WIDE_EXTRA)  # what narrow episodes' attributes leave out


class ScriptedOperator:
    """Produces hand targets (pose[48], trans[3]) over time for one episode; `done` once withdrawn."""

    def __init__(self, meta: dict, params: ScriptedParams, keypoints_fn, rest_wrist: np.ndarray):
        """`keypoints_fn(pose[48], trans[3]) -> [21, 3]` is the hand layer at the episode's shape."""
        self.params = params
        self._finger_cache: tuple[float, np.ndarray] | None = None
        self._wrist_aa: tuple[bytes, np.ndarray] | None = None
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
        self._press = params.grasp == "press"
        if self._edge:
            # Across an edge, wrist jitter is at most a quarter of its thickness: a laptop lid is 8 mm thick.
            jitter = np.asarray(params.wrist_jitter) * [0, 1, 1]
            off = jitter - bar * (bar @ jitter)
            limit = 0.25 * float(extents @ np.abs(np.cross(bar, self.approach)))
            self.center = np.asarray(target["center"], dtype=np.float64) + bar * (bar @ jitter)
            self.center += off * min(1.0, limit / max(float(np.linalg.norm(off)), 1e-12))
        self._press_dir = np.zeros(3)
        self._press_travel = 0.0
        if self._press:
            # A solid handle (no gap to hook into): the fingertips, curled into a claw, come down on one face of
            # it and press. The press is across the part's motion where it can be (down onto a drawer pull,
            # toward a door's hinge), so the joint takes the normal force and friction at the fingertips drags the
            # part along; where the face itself faces the motion, the fingertips simply push.
            across_axis = np.cross(bar, self.approach)
            across_axis /= np.linalg.norm(across_axis)
            motion = self._motion_direction()
            if abs(across_axis @ motion) > 0.5:
                press = across_axis * np.sign(across_axis @ motion)
            elif self.joint["type"] != "prismatic":
                axis = np.asarray(self.joint["axis"], dtype=np.float64)
                rel = np.asarray(self.joint["origin"], dtype=np.float64) - self.center
                to_hinge = rel - axis * (rel @ axis)
                press = across_axis * (np.sign(across_axis @ to_hinge) or 1.0)
            elif abs(across_axis @ up) > 0.5:
                press = -across_axis * np.sign(across_axis @ up)  # down onto the handle
            else:
                press = across_axis * params.finger_side
            curl = press
            # Wrist jitter only along the handle: across it a centimetre decides whether the pads touch at all.
            jitter = np.asarray(params.wrist_jitter) * [0, 1, 1]
            self.center = np.asarray(target["center"], dtype=np.float64) + bar * (bar @ jitter)
            world_basis = np.stack([self.approach, curl, np.cross(self.approach, curl)], axis=1)
            self.rotation = world_basis @ hand_basis.T
            thickness = float(extents @ np.abs(curl))
            self._press_dir = curl
            # From 4 mm clear to 24 mm into the face: the compliant wrist and finger drives then press ~15 N.
            self._press_travel = 0.028
        if params.grasp_offset:
            # The wide operator grasps off the handle's centre, along it.
            self.center = self.center + bar * params.grasp_offset * float(extents @ bar)
        if params.wrist_roll or params.wrist_pitch:
            # ... and with the hand rolled about the approach and pitched about the bar (the fingertips are then
            # placed as below, from the turned hand).
            turn = axis_angle_to_matrix(self.approach, params.wrist_roll) @ axis_angle_to_matrix(bar, params.wrist_pitch)
            self.rotation = turn @ self.rotation
        pre_pose = np.zeros(48)
        pre_pose[3:] = self.finger_pose(0.0)
        tips = (keypoints_fn(pre_pose, np.zeros(3))[[8, 12, 16]] - self.rest_wrist) @ self.rotation.T
        mean_tip = tips.mean(axis=0)
        if self._press:
            # The deepest fingertip (the middle one) over the middle of the handle's depth, so the knuckles clear
            # the rims that stand out around handles; the lowest fingertip 4 mm clear of the face before the press
            # (fingertip keypoints lie on the skin at the tip: on a claw, the lowest point of each fingertip).
            reach = -float((tips @ self.approach).max() - mean_tip @ self.approach)
            below = curl @ self.center - 0.5 * thickness - 0.004 - float((tips @ curl).max())
        elif self._edge:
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
        self.min_closure = 0.0 if self._edge else (1.0 if self._press else 0.7)
        self.q_target = lo
        # The target joint's value as last observed by the recorder (None: open loop). Presses and edge lifts
        # hold on by friction: they lead the part by at most `_lead` (1.5 cm at the target) along its path, so
        # the fingertips stay on it when it lags. This makes `command` stateful: call it with increasing t.
        self.q_seen: float | None = None
        self._q_cmd = lo
        radius = np.linalg.norm(np.cross(np.asarray(self.joint["axis"], dtype=np.float64),
                                         self.center - np.asarray(self.joint["origin"], dtype=np.float64)))
        lead = 0.015
        self._lead = lead if self.joint["type"] == "prismatic" else lead / max(float(radius), 0.05)

    def _motion_direction(self) -> np.ndarray:
        """Unit direction the target centre moves in as the part starts to open."""
        axis = np.asarray(self.joint["axis"], dtype=np.float64)
        if self.joint["type"] == "prismatic":
            return axis / np.linalg.norm(axis)
        step = np.cross(axis, self.center - np.asarray(self.joint["origin"], dtype=np.float64))
        return step / max(np.linalg.norm(step), 1e-9)

    def _trans_for(self, local_point: np.ndarray, world_point: np.ndarray) -> np.ndarray:
        # MANO: x_world = R (x - J0) + J0 + trans, with J0 the wrist joint at rest.
        return world_point - self.rotation @ (local_point - self.rest_wrist) - self.rest_wrist

    def finger_pose(self, closure: float) -> np.ndarray:
        """Finger axis-angle [45] from pre-shape (closure 0) to closed (1); read-only."""
        # A pure function of closure, which stays put through the approach and the opening (~90% of the physics
        # steps): the last one is kept, saving ~0.3 ms a step of a ~1.5 ms step (benchmarks/record_bench.py).
        if self._finger_cache is None or self._finger_cache[0] != closure:
            pose = self._finger_pose(closure)
            pose.flags.writeable = False
            self._finger_cache = (closure, pose)
        return self._finger_cache[1]

    def _finger_pose(self, closure: float) -> np.ndarray:
        euler = np.zeros((16, 3))
        # Straight fingers slide under a bar on the way in; closing curls them into the gap behind it.
        pre, full = (0.1, 0.9) if self._edge else (0.0, 1.0)
        if self._press:
            pre = full = 0.4  # a claw: the fingertip pads come down on the handle, the knuckles stay in front
        flex = (pre + (full - pre) * closure) * self.params.finger_flex
        for j in _FINGERS:
            lo, hi = JOINT_LIMITS[j, 2]
            euler[j, 2] = min(max(flex * (0.8 if j in (3, 6, 9, 12) else 1.0), lo), hi)  # = np.clip, 20x cheaper
        thumb = self.params.thumb_flex if self._press else self.params.thumb_flex + 0.3 * closure
        for j in _THUMB:
            euler[j] = np.minimum(np.maximum([0.2, 0.2, thumb], JOINT_LIMITS[j, :, 0]), JOINT_LIMITS[j, :, 1])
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
        if self._press and phase != "approach":
            held = closure
            if phase in ("release", "withdraw"):
                held = max(0.0, closure * (1 - (t - self.t_release) / self.params.release_time))
            trans = trans + self._press_dir * self._press_travel * held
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
            if (self._press or self._edge) and self.q_seen is not None:
                # Never ahead of the part by more than the lead (a friction grip would slide off), never back
                # along the path once moved; a lid flicked ahead of the plan is followed, not left to swing.
                q = max(min(q, self.q_seen + self._lead), self._q_cmd)
                if self._edge and phase == "open":
                    q = max(q, self.q_seen - self._lead)
            self._q_cmd = q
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
        # The wrist's rotation stays put through the approach: its axis-angle is kept while the matrix is the same.
        key = rot.tobytes()
        if self._wrist_aa is None or self._wrist_aa[0] != key:
            self._wrist_aa = (key, matrix_to_axis_angle_np(rot[None])[0])
        pose[:3] = self._wrist_aa[1]
        pose[3:] = self.finger_pose(closure)
        return pose, trans


def _euler_to_aa(euler: np.ndarray) -> np.ndarray:
    from contactart_data.hand.rotations import euler_xyz_to_axis_angle_np

    return euler_xyz_to_axis_angle_np(euler).reshape(-1)
