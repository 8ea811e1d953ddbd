"""Asset metadata: parts, joints, rest poses, boxes, NOCS normalisation and interaction targets, as JSON."""

from __future__ import annotations

import contextlib
import importlib.resources
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import jsonschema
import numpy as np

from contactart_data.assets.mesh import link_mesh
from contactart_data.assets.urdf import Robot, link_poses
from contactart_data.conventions.nocs import nocs_scale, tight_box
from contactart_data.conventions.slots import part_slots
from contactart_data.errors import AssetError

SCHEMA_VERSION = 1
META_FILE = "meta.json"
URDF_FILE = "object.urdf"
ROLES = ("base", "lid", "door", "drawer", "handle", "pedal", "other")
FRAME = {
    "up": "+z",
    "front": "+x",
    "origin": "centre of the bottom face of the object's axis-aligned box at rest",
    "units": "m, rad",
    "rest": "every joint at its lower limit (closed); continuous joints at 0",
}
# Package data through importlib.resources: an installed wheel has no checkout around it to climb into.
SCHEMA_PATH = importlib.resources.files("contactart_data") / "schemas" / "asset_meta.schema.json"


@lru_cache(maxsize=1)
def schema() -> dict:
    """The asset metadata JSON Schema (schemas/asset_meta.schema.json)."""
    if not SCHEMA_PATH.is_file():
        raise AssetError(f"missing asset metadata schema {SCHEMA_PATH}")
    return json.loads(SCHEMA_PATH.read_text())


def validate_meta(meta: dict) -> None:
    """Raise AssetError with the first schema violation of `meta`."""
    try:
        jsonschema.validate(meta, schema())
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "(top)"
        raise AssetError(f"asset metadata invalid at {where}: {exc.message}") from None


def _r(values, nd: int = 9):
    """Rounded plain-Python floats, so JSON text is stable and short."""
    arr = np.asarray(values, dtype=np.float64)
    out = np.round(arr, nd) + 0.0  # + 0.0 turns -0.0 into 0.0
    return out.tolist()


def target_dict(kind: str, center, extents, approach) -> dict:
    """An interaction target: a box (rest frame) the hand grasps and the direction the hand moves in."""
    approach = np.asarray(approach, dtype=np.float64)
    return {
        "kind": kind,
        "center": _r(center),
        "extents": _r(extents),
        "approach": _r(approach / np.linalg.norm(approach)),
    }


def describe(
    robot: Robot,
    base_dir: Path,
    *,
    asset_id: str,
    category: str,
    source: dict,
    roles: dict[str, str],
    semantics: dict[str, str] | None = None,
    targets: dict[str, dict] | None = None,
    collision: dict | None = None,
) -> dict:
    """Metadata of the asset whose URDF model is `robot` and whose mesh files lie under `base_dir`;
    `collision`: its collision method and fidelity (`assets.fidelity`)."""
    semantics = semantics or {}
    targets = targets or {}
    rest = link_poses(robot)
    parts, all_points = [], []
    for link in robot.links:
        mesh = link_mesh(robot, link.name, base_dir)
        if mesh is None:
            continue
        pose = rest[link.name]
        points = np.asarray(mesh.vertices) @ pose[:3, :3].T + pose[:3, 3]
        all_points.append(points)
        center, extents = tight_box(points)
        joint = robot.parent_joint(link.name)
        joint_info = None
        if joint is not None:
            frame = rest[joint.parent] @ joint.origin
            joint_info = {
                "name": joint.name,
                "type": joint.type,
                "parent": joint.parent,
                "axis": _r(frame[:3, :3] @ joint.axis) if joint.movable else None,
                "origin": _r(frame[:3, 3]),
                "limits": [float(joint.lower), float(joint.upper)]
                if joint.type in ("revolute", "prismatic")
                else None,
                "rest": float(joint.rest),
            }
        parts.append(
            {
                "link": link.name,
                "role": roles.get(link.name, "other"),
                "semantic": semantics.get(link.name),
                "meshes": [g.filename for g in link.visuals if g.kind == "mesh"],
                "joint": joint_info,
                "rest_pose": _r(pose),
                "box": {"center": _r(center), "extents": _r(extents)},
                "nocs": {"center": _r(center), "scale": round(float(nocs_scale(extents)), 9)},
                "interaction_target": targets.get(link.name),
            }
        )
    if not parts:
        raise AssetError(f"asset {asset_id} has no link with a visual mesh")
    lo = np.min([p.min(axis=0) for p in all_points], axis=0)
    hi = np.max([p.max(axis=0) for p in all_points], axis=0)
    meta = {
        "schema_version": SCHEMA_VERSION,
        "id": asset_id,
        "category": category,
        "source": source,
        "urdf": URDF_FILE,
        "frame": FRAME,
        "bbox": {"min": _r(lo), "max": _r(hi)},
        "rest_qpos": {j.name: float(j.rest) for j in robot.movable_joints()},
        "parts": parts,
    }
    if collision is not None:
        meta["collision"] = collision
    validate_meta(meta)
    part_slots(meta)  # every part must take one of its category's slots: fail at import, naming the part
    return meta


def meta_text(meta: dict) -> str:
    """The JSON text written for `meta` (stable key order and float formatting)."""
    return json.dumps(meta, indent=2) + "\n"


def load_asset_meta(path: str | Path) -> dict:
    """Read and validate an asset's meta.json (`path` is the asset folder or the file)."""
    path = Path(path)
    if path.is_dir():
        path = path / META_FILE
    if not path.is_file():
        raise AssetError(f"missing asset metadata {path}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise AssetError(f"cannot parse {path}: {exc}") from None
    validate_meta(meta)
    return meta


def list_assets(root: str | Path) -> list[dict]:
    """Metadata of every asset folder directly under `root` (or `root` itself), sorted by id."""
    root = Path(root)
    if not root.is_dir():
        raise AssetError(f"no such asset folder {root}")
    if (root / META_FILE).is_file():
        return [load_asset_meta(root)]
    metas = [load_asset_meta(d) for d in sorted(root.iterdir()) if (d / META_FILE).is_file()]
    return sorted(metas, key=lambda m: m["id"])


@contextlib.contextmanager
def staged_dir(final: Path) -> Iterator[Path]:
    """Yield a temporary folder beside `final`; on success it replaces `final`, on error nothing is left."""
    final = Path(final)
    parent_existed = final.parent.exists()
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    tmp.chmod(0o755)  # mkdtemp makes it private; the asset folder should not be
    try:
        yield tmp
        if final.exists():
            old = final.with_name(f".{final.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if not parent_existed:
            with contextlib.suppress(OSError):
                final.parent.rmdir()
        raise
