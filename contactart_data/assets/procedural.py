"""Seeded procedural instances: parameters -> parts -> URDF, OBJ/MTL meshes, collisions and meta.json."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from contactart_data.assets.categories import GENERATORS, Spec, joint_origin, recentre
from contactart_data.assets.fidelity import asset_fidelity
from contactart_data.assets.mesh import bounds, mtl_text, obj_text
from contactart_data.assets.meta import (
    META_FILE,
    URDF_FILE,
    describe,
    meta_text,
    staged_dir,
    target_dict,
)
from contactart_data.assets.urdf import Geom, Joint, Link, Robot, link_poses, urdf_text
from contactart_data.conventions.categories import check_category
from contactart_data.conventions.frames import make_pose
from contactart_data.errors import AssetError

# 2: cylinder prims collide as their own mesh, not as their bounding box (version 1).
GENERATOR_VERSION = 2


def instance_id(category: str, seed: int) -> str:
    """Folder name and id of a procedural instance, e.g. 'laptop-0003'."""
    return f"{category}-{seed:04d}"


def sample_params(category: str, seed: int) -> dict:
    """The shape parameters of instance `seed` of `category` (independent streams per category)."""
    sample, _ = GENERATORS[check_category(category, AssetError)]
    if int(seed) < 0:
        raise AssetError(f"seed must be >= 0, got {seed}")
    rng = np.random.default_rng([zlib.crc32(category.encode()), int(seed)])
    return sample(rng)


def build_spec(category: str, params: dict) -> Spec:
    """Parts and joints of an instance, with the origin at the bottom centre of its rest box."""
    _, build = GENERATORS[check_category(category, AssetError)]
    return recentre(build(params))


def collision_file(part: str, index: int) -> str:
    """The collision mesh of a cylinder prim (`index` in its part's prims), relative to the asset folder."""
    return f"meshes/{part}_collision_{index}.obj"


def spec_robot(spec: Spec, name: str) -> Robot:
    """URDF model of a spec: one OBJ visual per link; one collision per prim: a box for a box prim, the prim's
    own 24-sided mesh for a cylinder (convex, so physics collides exactly the visual surface)."""
    links = []
    for part in spec.parts:
        visuals = [Geom("mesh", np.eye(4), np.ones(3), f"meshes/{part.name}.obj", part.name)]
        collisions = []
        for i, prim in enumerate(part.prims):
            if prim.kind == "box":
                lo, hi = bounds([prim])
                collisions.append(Geom("box", make_pose(translation=(lo + hi) / 2), hi - lo))
            else:
                # Version 1 gave cylinders their bounding box: on a 22 mm knob its edges stand 9 mm proud of
                # the visual surface, and 97% of the PhysX contacts without a contact label within 1 cm on
                # procedural drawers and safes were on those edges (physics agreement 0.50-0.81 there).
                collisions.append(Geom("mesh", np.eye(4), np.ones(3), collision_file(part.name, i)))
        links.append(Link(part.name, visuals, collisions))
    joints = [
        Joint(
            j.name,
            j.type,
            j.parent,
            j.child,
            joint_origin(j),
            np.asarray(j.axis, dtype=np.float64),
            j.lower,
            j.upper,
        )
        for j in spec.joints
    ]
    return Robot(name, links, joints)


def generate_instance(category: str, seed: int, out_dir: str | Path) -> Path:
    """Write instance `seed` of `category` to out_dir/<category>-<seed>/ and return that folder."""
    params = sample_params(category, seed)
    spec = build_spec(category, params)
    asset_id = instance_id(category, seed)
    robot = spec_robot(spec, asset_id)
    final = Path(out_dir) / asset_id
    with staged_dir(final) as tmp:
        (tmp / "meshes").mkdir()
        (tmp / "meshes" / "materials.mtl").write_text(mtl_text(spec.materials))
        for part in spec.parts:
            (tmp / "meshes" / f"{part.name}.obj").write_text(obj_text(part.prims, "materials.mtl"))
            for i, prim in enumerate(part.prims):
                if prim.kind != "box":
                    prim.mesh().export(tmp / collision_file(part.name, i), file_type="obj")
        (tmp / URDF_FILE).write_text(urdf_text(robot))
        rest = link_poses(robot)
        targets = {}
        for part in spec.parts:
            if part.target is not None:
                kind, prim, approach = part.target
                lo, hi = bounds([prim]) + rest[part.name][:3, 3]
                targets[part.name] = target_dict(kind, (lo + hi) / 2, hi - lo, approach)
        meta = describe(
            robot,
            tmp,
            asset_id=asset_id,
            category=category,
            source={
                "kind": "procedural",
                "generator": category,
                "version": GENERATOR_VERSION,
                "seed": int(seed),
                "params": params,
            },
            roles={part.name: part.role for part in spec.parts},
            targets=targets,
            collision={"method": "primitives", "params": None, "fidelity": asset_fidelity(
                robot, tmp, {part.name: float(sum(p.mesh().volume for p in part.prims)) for part in spec.parts})},
        )
        (tmp / META_FILE).write_text(meta_text(meta))
    return final
