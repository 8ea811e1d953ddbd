"""SimHand: the active hand model as a PD-driven SAPIEN articulation whose state reads back as exact MANO parameters.

Kinematics (matches HandLayer's forward kinematics link for link):
    base (fixed at the world origin)
      -> root_tx, root_ty, root_tz   prismatic along world x, y, z (the wrist joint's world position)
      -> root_rx, root_ry, root_rz   revolute about x, y, z: R_global = Rx @ Ry @ Rz
      = palm link (frame at the wrist joint, axes = R_global)
    each finger joint j (MANO order), child of its MANO parent p, placed at J_j - J_p in the parent link's frame:
      -> {j}_x, {j}_y, {j}_z         revolute: R_j = Rx(a) @ Ry(b) @ Rz(c), limits from joint_limits(side)
      = link {j} (frame at joint j, axes = chain rotation)
The two intermediate links of each Euler triple are massless-in-spirit helpers (1 g, no colliders). Reading the
joint angles back and composing the Euler triples gives the 48 axis-angle values whose HandLayer transforms are
the links' poses: the read-back is exact up to float32.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sapien
import torch

from contactart_data.conventions.keypoints import JOINT_NAMES, NUM_JOINTS, PARENTS
from contactart_data.errors import HandModelError
from contactart_data.hand.layer import HandLayer
from contactart_data.hand.limits import joint_limits
from contactart_data.hand.model import HandModel
from contactart_data.hand.resolve import load_hand_model
from contactart_data.hand.rotations import (
    axis_angle_to_euler_xyz_np,
    euler_xyz_to_axis_angle_np,
)

# Joint frames in SAPIEN rotate about their local x axis: these map x onto the hand frame's x, y and z axes.
_AXIS_POSE = {
    "x": sapien.Pose(),
    "y": sapien.Pose(q=[np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]),  # +90 deg about z
    "z": sapien.Pose(q=[np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0]),  # -90 deg about y
}
HAND_COLLISION_ID = 0x4A1D  # g3 "id group" of every hand shape; with g2 bit below, the hand ignores itself


@dataclass(frozen=True)
class DriveGains:
    """PD gains (force mode): stiffness / damping per joint group, SI units (N/m, N*s/m, N*m/rad, N*m*s/rad)."""

    root_stiffness: float = 3000.0
    root_damping: float = 120.0
    root_force_limit: float = 200.0
    rot_stiffness: float = 60.0
    rot_damping: float = 2.0
    rot_force_limit: float = 20.0
    finger_stiffness: float = 8.0
    finger_damping: float = 0.08
    finger_force_limit: float = 5.0

    def for_joint(self, name: str) -> tuple[float, float, float]:
        """(stiffness, damping, force limit) of a hand joint by its name: root translation (root_t*), root
        rotation (root_r*), or finger."""
        if name.startswith("root_t"):
            return self.root_stiffness, self.root_damping, self.root_force_limit
        if name.startswith("root_r"):
            return self.rot_stiffness, self.rot_damping, self.rot_force_limit
        return self.finger_stiffness, self.finger_damping, self.finger_force_limit


def rest_geometry(layer: HandLayer, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(joints [16, 3], keypoints [21, 3], vertices [V, 3]) of the hand at rest (zero pose) at `shape` [10],
    from a float64 HandLayer: what add_hand_links builds the links and colliders from."""
    with torch.no_grad():
        rest = layer(torch.zeros(1, 48, dtype=torch.float64), torch.tensor(np.asarray(shape, np.float64)[None]),
                     return_vertices=True)
    return rest.joints[0].numpy(), rest.keypoints[0].numpy(), rest.vertices[0].numpy()


def _capsule_pose(start: np.ndarray, end: np.ndarray) -> tuple[sapien.Pose, float]:
    """Pose (in the link frame, origin at start) placing a capsule's x axis along start->end, and half its length."""
    d = end - start
    length = float(np.linalg.norm(d))
    x = d / length
    # Rotation taking +x to x: axis x_hat cross x, angle acos(x_hat . x).
    axis = np.cross([1.0, 0.0, 0.0], x)
    s, c = np.linalg.norm(axis), x[0]
    if s < 1e-9:
        q = [1.0, 0.0, 0.0, 0.0] if c > 0 else [0.0, 0.0, 0.0, 1.0]
    else:
        angle = np.arctan2(s, c)
        axis = axis / s
        q = [np.cos(angle / 2), *(np.sin(angle / 2) * axis)]
    return sapien.Pose(p=(0.5 * d).tolist(), q=q), 0.5 * length


TIP_OF = {15: 4, 3: 8, 6: 12, 12: 16, 9: 20}  # distal joint -> fingertip keypoint


def hand_colliders(model: HandModel, rest_joints: np.ndarray, rest_keypoints: np.ndarray,
                   rest_verts: np.ndarray) -> dict[str, dict]:
    """The hand's colliders in the rest pose, in the hand's rest frame, per link (JOINT_NAMES, "wrist" for the
    palm): {"kind": "hull", "vertices" [V, 3]} (a convex hull's vertices) or {"kind": "capsule", "start" [3],
    "end" [3] (the segment's ends), "radius"}. SimHand builds exactly these; `collider_fidelity` measures them."""
    labels = np.argmax(model.weights, axis=1)
    # Palm collider: the convex hull of the wrist-dominated vertices up to the knuckle line, so that it does
    # not poke out in front of flexed fingers. (It was their axis-aligned box in the wrist frame: its corners
    # stood up to 21 mm off the mesh, p95 16 mm, and 13 PhysX contacts of one drawer episode touched the box
    # 15-16 mm from the hand mesh.)
    palm = rest_verts[labels == 0]
    knuckles = rest_joints[[1, 4, 7, 10]].mean(0) - rest_joints[0]
    k = int(np.argmax(np.abs(knuckles)))
    beyond = np.sign(knuckles[k]) * (palm[:, k] - rest_joints[0, k]) > abs(knuckles[k])
    out: dict[str, dict] = {"wrist": {"kind": "hull", "vertices": _hull_vertices(palm[~beyond])}}
    for j in range(1, NUM_JOINTS):
        # Capsule along the bone, radius = median distance of this bone's vertices from the bone axis.
        children = [c for c in range(NUM_JOINTS) if PARENTS[c] == j]
        start = rest_joints[j]
        stop = rest_joints[children[0]] if children else rest_keypoints[TIP_OF[j]]
        axis_dir = (stop - start) / np.linalg.norm(stop - start)
        rel = rest_verts[labels == j] - start
        radial = np.linalg.norm(rel - np.outer(rel @ axis_dir, axis_dir), axis=1)
        radius = float(np.median(radial)) if len(radial) else 0.008
        # Inner bones span joint to joint; a distal bone's cap ends on the fingertip vertex.
        end = stop if children else stop - radius * axis_dir
        out[JOINT_NAMES[j]] = {"kind": "capsule", "start": start, "end": end, "radius": radius}
    return out


def collider_fidelity(model: HandModel | None = None, shape: np.ndarray | None = None,
                      samples: int = 2000) -> dict[str, dict]:
    """Per hand link, in the rest pose: the distance (m) from its collider's surface to the hand mesh surface
    (median, p95, max), as `assets.fidelity` measures an object's collisions against its visual mesh."""
    import trimesh

    model = model if model is not None else load_hand_model()
    layer = HandLayer(model, dtype=torch.float64)
    shape = np.zeros(10) if shape is None else np.asarray(shape, dtype=np.float64).reshape(10)
    with torch.no_grad():
        rest = layer(torch.zeros(1, 48, dtype=torch.float64), torch.tensor(shape[None]), return_vertices=True)
    verts = rest.vertices[0].numpy()
    mesh = trimesh.Trimesh(verts, np.asarray(model.f), process=False)
    colliders = hand_colliders(model, rest.joints[0].numpy(), rest.keypoints[0].numpy(), verts)
    out = {}
    for name, c in colliders.items():
        if c["kind"] == "hull":
            shape_mesh = trimesh.convex.convex_hull(c["vertices"])
        else:
            d = c["end"] - c["start"]
            length = float(np.linalg.norm(d))
            shape_mesh = trimesh.creation.capsule(height=length, radius=c["radius"], count=[24, 24])
            # trimesh's capsule is centred on the origin along z, `height` between its sphere centres
            shape_mesh.apply_transform(_frame_z(d / length, 0.5 * (c["start"] + c["end"])))
        pts, _ = trimesh.sample.sample_surface(shape_mesh, samples, seed=0)
        for other, oc in colliders.items():  # the union's surface only: drop what another collider covers
            if other != name:
                pts = pts[~_inside_collider(pts, oc)]
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
        out[name] = {"median": round(float(np.median(dist)), 6), "p95": round(float(np.percentile(dist, 95)), 6),
                     "max": round(float(dist.max()), 6)}
    return out


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull of points [N, 3]."""
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices]


def _inside_collider(points: np.ndarray, c: dict, tol: float = 1e-4) -> np.ndarray:
    """Whether points [N, 3] lie inside collider c (hull or capsule), within tol of its surface counting."""
    if c["kind"] == "capsule":
        d = c["end"] - c["start"]
        t = np.clip((points - c["start"]) @ d / max(float(d @ d), 1e-18), 0.0, 1.0)
        return np.linalg.norm(points - (c["start"] + t[:, None] * d), axis=1) <= c["radius"] + tol
    from scipy.spatial import ConvexHull

    eq = ConvexHull(c["vertices"]).equations  # [F, 4]: n . x + b <= 0 inside
    return (points @ eq[:, :3].T + eq[:, 3] <= tol).all(axis=1)


def _frame_z(z: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """A 4x4 pose whose +z axis is the unit vector z, at `origin`."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    m[:3, 3] = origin
    return m


def add_hand_links(
    builder,
    model: HandModel,
    rest_joints: np.ndarray,
    rest_keypoints: np.ndarray,
    rest_vertices: np.ndarray,
    limits: np.ndarray,
    material,
    density: float,
    name: str,
    workdir: Path,
) -> dict[str, tuple[float, float]]:
    """Add the hand's links, joints and colliders (the kinematics in the module docstring) to an articulation
    builder: SAPIEN's `scene.create_articulation_builder()` or ManiSkill's, which share the link builder. The
    palm's convex hull is written to `workdir/palm.obj`, which must exist until the builder has built.

    rest_joints [16, 3], rest_keypoints [21, 3], rest_vertices [V, 3]: the hand at rest (zero pose) at its shape;
    limits [16, 3, 2]: joint_limits(side). Returns each collider's size (palm: extents; fingers: radius, length).
    """
    groups = [1, 1, 1 << 15, HAND_COLLISION_ID]

    base = builder.create_link_builder()
    base.set_name(f"{name}_base")
    parent = base
    # 6-DoF root: three prismatic then three revolute joints, helpers in between.
    for i, (kind, axis) in enumerate(
        [
            ("prismatic", "x"),
            ("prismatic", "y"),
            ("prismatic", "z"),
            ("revolute", "x"),
            ("revolute", "y"),
            ("revolute", "z"),
        ]
    ):
        link = builder.create_link_builder(parent)
        link.set_name(
            f"{name}_root_{'t' if kind == 'prismatic' else 'r'}{axis}" if i < 5 else f"{name}_wrist"
        )
        root_limits = [[-10.0, 10.0]] if kind == "prismatic" else [[-np.inf, np.inf]]
        link.set_joint_name(f"root_{'t' if kind == 'prismatic' else 'r'}{axis}")
        link.set_joint_properties(kind, root_limits, _AXIS_POSE[axis], _AXIS_POSE[axis])
        if i < 5:
            link.set_mass_and_inertia(1e-3, sapien.Pose(), [1e-7, 1e-7, 1e-7])
        parent = link
    links = {0: parent}
    colliders = hand_colliders(model, rest_joints, rest_keypoints, rest_vertices)
    palm = colliders["wrist"]["vertices"] - rest_joints[0]  # in the wrist frame (axes = rest frame)
    hull_file = Path(workdir) / "palm.obj"
    from scipy.spatial import ConvexHull

    faces = ConvexHull(palm).simplices + 1
    hull_file.write_text("".join(f"v {x:.9f} {y:.9f} {z:.9f}\n" for x, y, z in palm)
                         + "".join(f"f {a} {b} {c}\n" for a, b, c in faces))
    links[0].add_convex_collision_from_file(str(hull_file), sapien.Pose(), (1.0, 1.0, 1.0), material, density)
    collider_sizes: dict[str, tuple[float, float]] = {"wrist": tuple(float(x) for x in np.ptp(palm, 0))}
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        offset = rest_joints[j] - rest_joints[p]
        prev = links[p]
        for k, axis in enumerate("xyz"):
            link = builder.create_link_builder(prev)
            link.set_name(f"{name}_{JOINT_NAMES[j]}" + ("" if axis == "z" else f"_{axis}"))
            link.set_joint_name(f"{JOINT_NAMES[j]}_{axis}")
            pose_in_parent = sapien.Pose(
                p=offset.tolist() if k == 0 else [0.0, 0.0, 0.0], q=_AXIS_POSE[axis].q
            )
            link.set_joint_properties(
                "revolute", [limits[j, k].tolist()], pose_in_parent, _AXIS_POSE[axis]
            )
            if axis != "z":
                link.set_mass_and_inertia(1e-3, sapien.Pose(), [1e-7, 1e-7, 1e-7])
            prev = link
        links[j] = prev
        cap = colliders[JOINT_NAMES[j]]
        start, end, radius = cap["start"], cap["end"], cap["radius"]
        pose, half = _capsule_pose(start, end)
        links[j].add_capsule_collision(
            sapien.Pose(p=pose.p, q=pose.q), radius, max(half, 1e-4), material, density
        )
        collider_sizes[JOINT_NAMES[j]] = (radius, 2.0 * half)
    for lb in builder.link_builders:
        lb.collision_groups = groups
    return collider_sizes


class SimHand:
    """A MANO-shaped physical hand in a SAPIEN scene: set_target(pose, trans), step(), read_mano()."""

    def __init__(
        self,
        scene: sapien.Scene,
        model: HandModel | None = None,
        shape: np.ndarray | None = None,
        *,
        gains: DriveGains = DriveGains(),
        density: float = 1000.0,
        friction: float = 1.0,
        name: str = "hand",
    ):
        self.scene = scene
        self.model = model if model is not None else load_hand_model()
        self.shape = np.zeros(10) if shape is None else np.asarray(shape, dtype=np.float64).reshape(10)
        self.gains = gains
        self.limits = joint_limits(self.model.side)
        self.layer = HandLayer(self.model, dtype=torch.float64)
        self.rest_joints, self.rest_keypoints, rest_verts = rest_geometry(self.layer, self.shape)
        builder = scene.create_articulation_builder()
        hull_dir = tempfile.TemporaryDirectory(prefix="contactart-palm-")  # SAPIEN reads it when it builds
        self.collider_sizes = add_hand_links(
            builder, self.model, self.rest_joints, self.rest_keypoints, rest_verts, self.limits,
            sapien.physx.PhysxMaterial(friction, friction, 0.0), density, name, Path(hull_dir.name),
        )
        builder.set_scene(scene)
        self.articulation = builder.build(fix_root_link=True)
        hull_dir.cleanup()
        self.articulation.set_name(name)
        for link in self.articulation.links:
            # Teleoperated hand: the PD drives hold it; gravity would only add sag.
            link.disable_gravity = True
        self.joints = {j.name: j for j in self.articulation.active_joints}
        self.joint_order = [j.name for j in self.articulation.active_joints]
        self._root_names = ["root_tx", "root_ty", "root_tz", "root_rx", "root_ry", "root_rz"]
        self._finger_names = [[f"{JOINT_NAMES[j]}_{a}" for a in "xyz"] for j in range(1, NUM_JOINTS)]
        for jname, joint in self.joints.items():
            joint.set_drive_properties(*self.gains.for_joint(jname), "force")
        self.link_by_joint = {
            j: self.articulation.find_link_by_name(f"{name}_{JOINT_NAMES[j]}") for j in range(1, 16)
        }
        self.link_by_joint[0] = self.articulation.find_link_by_name(f"{name}_wrist")
        self._index = {n: i for i, n in enumerate(self.joint_order)}
        self._root_slots = np.array([self._index[n] for n in self._root_names])
        self._finger_slots = np.array([self._index[n] for names in self._finger_names for n in names])
        self._fingers_q: tuple[bytes, np.ndarray] | None = None
        self._wrist_euler: tuple[bytes, np.ndarray] | None = None
        self._joint_list = [self.joints[n] for n in self.joint_order]
        self._sent: np.ndarray | None = None  # the drive targets last set, per joint_order slot
        self.target_qpos = np.zeros(len(self.joint_order))
        self.set_state(np.zeros(48), np.zeros(3))

    # --- conversions between MANO parameters and joint positions --------------------------------------------
    def mano_to_qpos(
        self, pose: np.ndarray, trans: np.ndarray, reference: np.ndarray | None = None
    ) -> np.ndarray:
        """Joint positions for (pose[48], trans[3]); finger angles clipped to JOINT_LIMITS, root angles unwrapped."""
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        trans = np.asarray(trans, dtype=np.float64).reshape(-1)
        if pose.shape != (48,) or trans.shape != (3,):
            raise HandModelError(
                f"SimHand target must be pose[48] and trans[3], got {pose.shape} and {trans.shape}"
            )
        # The finger joints are a pure function of pose[3:], which a scripted operator holds for most steps: the
        # last one is kept (scipy's conversion is per row, so the wrist row alone gives the same floats).
        key = pose[3:].tobytes()
        if self._fingers_q is None or self._fingers_q[0] != key:
            euler = axis_angle_to_euler_xyz_np(pose[3:].reshape(15, 3))
            clipped = np.clip(euler, self.limits[1:, :, 0], self.limits[1:, :, 1])
            self._fingers_q = (key, clipped.reshape(-1))
        key = pose[:3].tobytes()  # and the wrist's, held through a scripted approach
        if self._wrist_euler is None or self._wrist_euler[0] != key:
            self._wrist_euler = (key, axis_angle_to_euler_xyz_np(pose[:3].reshape(1, 3))[0])
        wrist = self._wrist_euler[1]
        q = np.zeros(len(self.joint_order))
        ref = self.qpos() if reference is None else reference
        q[self._root_slots[:3]] = trans + self.rest_joints[0]
        cur = ref[self._root_slots[3:]]
        q[self._root_slots[3:]] = cur + (wrist - cur + np.pi) % (2 * np.pi) - np.pi
        q[self._finger_slots] = self._fingers_q[1]
        return q

    def qpos_to_mano(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pose[48], trans[3]) from joint positions: compose each Euler triple, no approximation."""
        q = np.asarray(q, dtype=np.float64)
        euler = np.zeros((16, 3))
        euler[0] = [q[self._index[n]] for n in self._root_names[3:]]
        for j in range(15):
            euler[j + 1] = [q[self._index[n]] for n in self._finger_names[j]]
        pose = euler_xyz_to_axis_angle_np(euler).reshape(48)
        trans = np.array([q[self._index[n]] for n in self._root_names[:3]]) - self.rest_joints[0]
        return pose, trans

    # --- simulation interface ---------------------------------------------------------------------------------
    def qpos(self) -> np.ndarray:
        """Current joint positions (float64 copy)."""
        return np.asarray(self.articulation.get_qpos(), dtype=np.float64)

    def set_state(self, pose: np.ndarray, trans: np.ndarray) -> None:
        """Teleport the hand to (pose, trans) at rest and make that the drive target."""
        q = self.mano_to_qpos(pose, trans, reference=np.zeros(len(self.joint_order)))
        self.articulation.set_qpos(q.astype(np.float32))
        self.articulation.set_qvel(np.zeros(len(q), dtype=np.float32))
        self._apply_target(q)

    def set_target(self, pose: np.ndarray, trans: np.ndarray) -> None:
        """Drive toward MANO (pose[48], trans[3]); the drives act on the following scene steps."""
        self._apply_target(self.mano_to_qpos(pose, trans))

    def _apply_target(self, q: np.ndarray) -> None:
        self.target_qpos = q
        # Only the drive targets that changed are set again (fingers hold still for most steps: 45 of 51 calls
        # saved); the first joint is always set, so PhysX's wake-up on a new target happens as it did.
        changed = np.ones(len(q), bool) if self._sent is None else q != self._sent
        changed[0] = True
        for i in np.flatnonzero(changed):
            self._joint_list[i].set_drive_target(float(q[i]))
        self._sent = q.copy()

    def step(self, n: int = 1) -> None:
        """Advance the scene n physics steps (the hand's drives pull toward the last target)."""
        for _ in range(n):
            self.scene.step()

    def read_mano(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The physical state as MANO parameters (pose[48], shape[10], trans[3])."""
        pose, trans = self.qpos_to_mano(self.qpos())
        return pose, self.shape.copy(), trans

    def link_poses(self) -> np.ndarray:
        """World transforms [16, 4, 4] of the 16 joint links (palm + 15 finger links), MANO joint order."""
        return np.stack(
            [self.link_by_joint[j].entity_pose.to_transformation_matrix() for j in range(NUM_JOINTS)]
        )

    def _layer(self, pose: np.ndarray, trans: np.ndarray):
        """HandLayer output (no vertices) for one (pose, trans) at this hand's shape."""
        return self._layer_batch(np.asarray(pose, dtype=np.float64)[None], np.asarray(trans, dtype=np.float64)[None])

    def _layer_batch(self, pose: np.ndarray, trans: np.ndarray):
        """HandLayer output (no vertices) for pose [T,48], trans [T,3] at this hand's shape."""
        with torch.no_grad():
            return self.layer(
                torch.tensor(np.asarray(pose, dtype=np.float64)),
                torch.tensor(self.shape[None]),  # one row, broadcast: each frame as a batch of one gives it
                torch.tensor(np.asarray(trans, dtype=np.float64)),
                return_vertices=False,
            )

    def layer_transforms(self, pose: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """HandLayer's joint transforms [16, 4, 4] for (pose, trans) at this hand's shape."""
        return self._layer(pose, trans).transforms[0].numpy()

    def keypoints(self, pose: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """HandLayer keypoints [21, 3] for (pose, trans) at this hand's shape."""
        return self._layer(pose, trans).keypoints[0].numpy()

    def keypoints_batch(self, pose: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """HandLayer keypoints [T, 21, 3] for pose [T, 48], trans [T, 3] in one batched call: bit for bit the
        per-frame `keypoints` (tests/test_hand_sim.py), ~30x cheaper for an episode's 70 frames (68.5 -> 2.3 ms)."""
        return self._layer_batch(pose, trans).keypoints.numpy()
