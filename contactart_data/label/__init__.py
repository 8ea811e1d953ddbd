"""The label stage: per-point contact maps (and, with rendered views, labelled partial point clouds)."""

from __future__ import annotations

from contactart_data.label.contact import physics_agreement, posed_samples, surface_samples
from contactart_data.label.distance import point_mesh_distance
from contactart_data.label.stage import label_contacts, labelset_name

__all__ = [
    "label_contacts",
    "labelset_name",
    "physics_agreement",
    "point_mesh_distance",
    "posed_samples",
    "surface_samples",
]
