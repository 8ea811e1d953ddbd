"""Articulated object assets: five procedural categories and PartNet-Mobility import, with metadata.

An asset is a folder with object.urdf, meshes and meta.json (schemas/asset_meta.schema.json); frames, NOCS
and box conventions are in docs/conventions.md and `contactart_data.conventions.nocs`.
"""

from __future__ import annotations

from contactart_data.assets.check import drive_joints, load_articulation, sapien_link_poses
from contactart_data.assets.meta import (
    ROLES,
    describe,
    list_assets,
    load_asset_meta,
    validate_meta,
)
from contactart_data.assets.partnet import CATEGORY_MAP, import_partnet
from contactart_data.assets.procedural import generate_instance, instance_id, sample_params
from contactart_data.assets.urdf import link_poses, read_urdf

__all__ = [
    "CATEGORY_MAP",
    "ROLES",
    "describe",
    "drive_joints",
    "generate_instance",
    "import_partnet",
    "instance_id",
    "link_poses",
    "list_assets",
    "load_articulation",
    "load_asset_meta",
    "read_urdf",
    "sample_params",
    "sapien_link_poses",
    "validate_meta",
]
