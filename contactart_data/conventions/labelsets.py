"""Names of label sets: their parameters, so that label sets of different settings never mix in one episode.

- object-level contact maps: `object_s<samples>_t<threshold mm>mm`, e.g. `object_sauto_t5mm`;
- labelled point clouds of one view: `pc_v<view>_<depth>_n<points>_t<threshold mm>mm`, e.g. `pc_v0_stereo_n1024_t5mm`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from contactart_data.errors import ContactArtError

DEPTH_KINDS = ("stereo", "clean")

# A point-cloud set's `contact_dist` is the exact distance of the clean point to the hand surface up to
# `cloud_exact_within(threshold)` and a lower bound beyond (the distance to the hand's bounding box, or the
# nearest vertex less the longest edge: contact.point_mesh_distance). The models widen the contact region to
# `contact.radius` (2 cm by default: the hand hides its own contact patch), so the exact range must cover it.
# Sets written before 2026-12-24 were exact only to max(1 cm, 2 x threshold) and do not say so: on train5's
# laptop test clouds (clean), 66% of the points under 2 cm by their stored distance were >= 2 cm from the hand
# (1582 of 2413), some 7 cm; 3 cm leaves room above the default radius.
CLOUD_EXACT_WITHIN = 0.03  # m
LEGACY_CLOUD_EXACT_WITHIN = 0.01  # m: sets without an `exact_within` attribute


def cloud_exact_within(threshold: float) -> float:
    """The range (m) within which a new point-cloud set's `contact_dist` is exact (its `exact_within` attribute)."""
    return max(CLOUD_EXACT_WITHIN, 2 * threshold)


def stored_cloud_exact_within(attrs: dict) -> float:
    """The exact range of a stored point-cloud set: its `exact_within` attribute, or for sets written before it
    existed, max(1 cm, 2 x threshold), the range the labeller used then."""
    if "exact_within" in attrs:
        return float(attrs["exact_within"])
    return max(LEGACY_CLOUD_EXACT_WITHIN, 2 * float(attrs["threshold"]))

_OBJECT = re.compile(r"^object_s(?P<samples>auto|\d+)_t(?P<mm>[0-9.e+-]+)mm$")
_CLOUD = re.compile(r"^pc_v(?P<view>[^_]+)_(?P<depth>[a-z]+)_n(?P<points>\d+)_t(?P<mm>[0-9.e+-]+)mm$")


@dataclass(frozen=True)
class LabelSetName:
    """The parameters a label-set name encodes; `view`, `depth` and `points` are None for object-level sets."""

    kind: str  # "object_contact" | "pointcloud"
    threshold: float  # metres
    surface_samples: int | str | None = None  # object sets: a count or "auto"
    view: str | None = None
    depth: str | None = None
    points: int | None = None


def _mm(threshold: float) -> str:
    return f"{threshold * 1000:g}"


def object_set_name(threshold: float, surface_samples: int | str) -> str:
    """Name of an object-level contact label set."""
    return f"object_s{surface_samples}_t{_mm(threshold)}mm"


def pointcloud_set_name(view: str, depth: str, points: int, threshold: float) -> str:
    """Name of the point-cloud label set of one view and depth kind."""
    return f"pc_v{view}_{depth}_n{points}_t{_mm(threshold)}mm"


def parse_set_name(name: str) -> LabelSetName:
    """The parameters of a label-set name; ContactArtError for a name neither builder makes."""
    m = _CLOUD.match(name)
    if m:
        return LabelSetName("pointcloud", float(m["mm"]) / 1000, view=m["view"], depth=m["depth"],
                            points=int(m["points"]))
    m = _OBJECT.match(name)
    if m:
        samples: int | str = m["samples"] if m["samples"] == "auto" else int(m["samples"])
        return LabelSetName("object_contact", float(m["mm"]) / 1000, surface_samples=samples)
    raise ContactArtError(f"not a label-set name: {name!r} (expected object_s..._t...mm or pc_v..._n..._t...mm)")
