"""The label stage: per-point contact maps (and, with rendered views, labelled partial point clouds)."""

from __future__ import annotations

from contactart_data.contact import physics_agreement, point_mesh_distance, posed_samples, surface_samples
from contactart_data.label.stage import LabelOptions, label_contacts

__all__ = [
    "LabelOptions",
    "label_contacts",
    "physics_agreement",
    "point_mesh_distance",
    "posed_samples",
    "surface_samples",
]
