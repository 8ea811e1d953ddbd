"""A small URDF model: read, write (deterministic text), forward kinematics matching SAPIEN's link frames."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from contactart_data.conventions.frames import axis_angle_to_matrix, make_pose, matrix_to_rpy, rpy_to_matrix
from contactart_data.errors import AssetError

JOINT_TYPES = ("fixed", "revolute", "continuous", "prismatic")
MOVABLE = ("revolute", "continuous", "prismatic")


@dataclass
class Geom:
    """One visual or collision element: a mesh file (size = mesh scale) or a box (size = box size)."""

    kind: str
    origin: np.ndarray
    size: np.ndarray
    filename: str | None = None
    name: str | None = None


@dataclass
class Link:
    """A URDF link: its visual and collision elements, in the link frame."""

    name: str
    visuals: list[Geom] = field(default_factory=list)
    collisions: list[Geom] = field(default_factory=list)


@dataclass
class Joint:
    """A URDF joint: origin = child joint frame in the parent link frame, axis in the joint frame."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0

    @property
    def movable(self) -> bool:
        """Whether the joint has a degree of freedom."""
        return self.type in MOVABLE

    @property
    def rest(self) -> float:
        """Rest value: the lower limit (closed), 0 for continuous joints."""
        return 0.0 if self.type == "continuous" else float(self.lower)


@dataclass
class Robot:
    """A URDF robot: links and joints forming one tree."""

    name: str
    links: list[Link]
    joints: list[Joint]

    def link(self, name: str) -> Link:
        """The link called `name`."""
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(name)

    @property
    def root(self) -> str:
        """Name of the one link that is no joint's child."""
        children = {j.child for j in self.joints}
        roots = [link.name for link in self.links if link.name not in children]
        if len(roots) != 1:
            raise AssetError(f"URDF {self.name!r} must have exactly one root link, found {roots}")
        return roots[0]

    def parent_joint(self, link: str) -> Joint | None:
        """The joint whose child is `link` (None for the root)."""
        for joint in self.joints:
            if joint.child == link:
                return joint
        return None

    def movable_joints(self) -> list[Joint]:
        """Revolute, continuous and prismatic joints, in file order."""
        return [j for j in self.joints if j.movable]


def joint_motion(joint: Joint, q: float) -> np.ndarray:
    """Transform of the child frame relative to the joint frame at joint value q."""
    if joint.type in ("revolute", "continuous"):
        return make_pose(axis_angle_to_matrix(joint.axis, q))
    if joint.type == "prismatic":
        return make_pose(translation=np.asarray(joint.axis) / np.linalg.norm(joint.axis) * q)
    return np.eye(4)


def link_poses(robot: Robot, qpos: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Pose of every link frame in the root frame; joints missing from `qpos` sit at their rest value."""
    qpos = qpos or {}
    poses = {robot.root: np.eye(4)}
    pending = list(robot.joints)
    while pending:
        progressed = False
        for joint in list(pending):
            if joint.parent in poses:
                q = qpos.get(joint.name, joint.rest)
                poses[joint.child] = poses[joint.parent] @ joint.origin @ joint_motion(joint, q)
                pending.remove(joint)
                progressed = True
        if not progressed:
            raise AssetError(
                f"URDF {robot.name!r}: joints {[j.name for j in pending]} are not connected to the root"
            )
    return poses


def _floats(text: str | None, n: int, default: float, what: str) -> np.ndarray:
    if text is None:
        return np.full(n, default, dtype=np.float64)
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        values = np.zeros(0)
    if values.shape != (n,):
        raise AssetError(f"bad {what} {text!r}: expected {n} numbers")
    return values


def _origin(element: ET.Element | None) -> np.ndarray:
    if element is None:
        return np.eye(4)
    xyz = _floats(element.get("xyz"), 3, 0.0, "origin xyz")
    rpy = _floats(element.get("rpy"), 3, 0.0, "origin rpy")
    return make_pose(rpy_to_matrix(rpy), xyz)


def _geom(element: ET.Element, where: str) -> Geom:
    origin = _origin(element.find("origin"))
    geometry = element.find("geometry")
    mesh = None if geometry is None else geometry.find("mesh")
    box = None if geometry is None else geometry.find("box")
    if mesh is not None:
        filename = mesh.get("filename")
        if not filename:
            raise AssetError(f"{where}: mesh without a filename")
        scale = _floats(mesh.get("scale"), 3, 1.0, "mesh scale")
        return Geom("mesh", origin, scale, filename.removeprefix("package://"), element.get("name"))
    if box is not None:
        return Geom("box", origin, _floats(box.get("size"), 3, 0.0, "box size"), None, element.get("name"))
    raise AssetError(f"{where}: only mesh and box geometry are supported")


def read_urdf(path: str | Path) -> Robot:
    """Parse a URDF file into a `Robot`; raise AssetError naming the first problem."""
    path = Path(path)
    if not path.is_file():
        raise AssetError(f"missing URDF {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise AssetError(f"cannot parse URDF {path}: {exc}") from None
    links = []
    for el in root.findall("link"):
        name = el.get("name")
        link = Link(name)
        link.visuals = [_geom(v, f"{path}: link {name} visual") for v in el.findall("visual")]
        link.collisions = [_geom(c, f"{path}: link {name} collision") for c in el.findall("collision")]
        links.append(link)
    names = {link.name for link in links}
    joints = []
    for el in root.findall("joint"):
        name, kind = el.get("name"), el.get("type")
        if kind not in JOINT_TYPES:
            raise AssetError(
                f"{path}: joint {name} has unsupported type {kind!r} (supported: {', '.join(JOINT_TYPES)})"
            )
        parent, child = el.find("parent"), el.find("child")
        if (
            parent is None
            or child is None
            or parent.get("link") not in names
            or child.get("link") not in names
        ):
            raise AssetError(f"{path}: joint {name} does not name an existing parent and child link")
        axis_el = el.find("axis")
        axis = np.array([1.0, 0.0, 0.0]) if axis_el is None else _floats(axis_el.get("xyz"), 3, 0.0, "axis")
        limit = el.find("limit")
        lower = float(limit.get("lower", 0.0)) if limit is not None else 0.0
        upper = float(limit.get("upper", 0.0)) if limit is not None else 0.0
        if kind in MOVABLE and np.linalg.norm(axis) < 1e-9:
            raise AssetError(f"{path}: joint {name} has a zero axis")
        if kind in ("revolute", "prismatic") and not upper > lower:
            raise AssetError(f"{path}: joint {name} has an empty range [{lower}, {upper}]")
        if kind in MOVABLE:
            axis = axis / np.linalg.norm(axis)
        joints.append(
            Joint(
                name,
                kind,
                parent.get("link"),
                child.get("link"),
                _origin(el.find("origin")),
                axis,
                lower,
                upper,
            )
        )
    robot = Robot(root.get("name", path.parent.name), links, joints)
    link_poses(robot)  # checks the tree is connected
    return robot


def fmt(value: float) -> str:
    """Deterministic float text: 10 significant digits, no negative zero."""
    value = float(value)
    if abs(value) < 1e-12:
        value = 0.0
    return f"{value:.10g}"


def _vec(values) -> str:
    return " ".join(fmt(v) for v in values)


def _origin_text(pose: np.ndarray) -> str:
    rpy = matrix_to_rpy(pose[:3, :3])
    return f'<origin xyz="{_vec(pose[:3, 3])}" rpy="{_vec(rpy)}"/>'


def _geom_text(tag: str, geom: Geom, indent: str) -> list[str]:
    name = f' name="{geom.name}"' if geom.name else ""
    if geom.kind == "mesh":
        body = f'<mesh filename="{geom.filename}" scale="{_vec(geom.size)}"/>'
    else:
        body = f'<box size="{_vec(geom.size)}"/>'
    return [
        f"{indent}<{tag}{name}>",
        f"{indent}  {_origin_text(geom.origin)}",
        f"{indent}  <geometry>{body}</geometry>",
        f"{indent}</{tag}>",
    ]


def urdf_text(robot: Robot) -> str:
    """The URDF text of `robot`: same input, same bytes."""
    lines = ['<?xml version="1.0"?>', f'<robot name="{robot.name}">']
    for link in robot.links:
        if not link.visuals and not link.collisions:
            lines.append(f'  <link name="{link.name}"/>')
            continue
        lines.append(f'  <link name="{link.name}">')
        for geom in link.visuals:
            lines += _geom_text("visual", geom, "    ")
        for geom in link.collisions:
            lines += _geom_text("collision", geom, "    ")
        lines.append("  </link>")
    for joint in robot.joints:
        lines.append(f'  <joint name="{joint.name}" type="{joint.type}">')
        lines.append(f'    <parent link="{joint.parent}"/>')
        lines.append(f'    <child link="{joint.child}"/>')
        lines.append(f"    {_origin_text(joint.origin)}")
        if joint.movable:
            lines.append(f'    <axis xyz="{_vec(joint.axis)}"/>')
        if joint.type in ("revolute", "prismatic"):
            lines.append(
                f'    <limit lower="{fmt(joint.lower)}" upper="{fmt(joint.upper)}" effort="1000" velocity="10"/>'
            )
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
