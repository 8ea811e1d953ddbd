"""Contact geometry shared by the stages that need it: object surface samples, their distance to the posed hand
mesh, and how PhysX contacts agree with the resulting labels. Record uses it for its QA gate on physics/label
agreement, the label stage for the stored labels, the viewer to pose samples (docs/labels.md)."""

from __future__ import annotations

from contactart_data.contact.distance import point_mesh_distance
from contactart_data.contact.samples import (
    EXACT_WITHIN,
    auto_sample_count,
    contact_distances,
    episode_agreement,
    hand_vertices,
    label_precision,
    physics_agreement,
    posed_samples,
    surface_sample_seed,
    surface_samples,
)

__all__ = [
    "EXACT_WITHIN",
    "auto_sample_count",
    "contact_distances",
    "episode_agreement",
    "hand_vertices",
    "label_precision",
    "physics_agreement",
    "point_mesh_distance",
    "posed_samples",
    "surface_sample_seed",
    "surface_samples",
]
