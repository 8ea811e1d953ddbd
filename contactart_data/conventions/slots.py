"""Segmentation labels and part slots: the fixed, meaningful part index a category-level model learns.

Stored segmentation (`views/*/segmentation`, the point clouds' `seg`) labels a pixel by *link*:
0 background, 1 hand, 2 + link index in the episode's `link_names`. A link index means different things on
different instances (PartNet links are numbered arbitrarily, drawers come in 1 to 4, a trashcan may have a
pedal), so a category-level network needs *slots*: one fixed index per kind of part, the same on every instance
of a category. Slots come from the asset metadata's `role` (and, for drawers, their height):

| category | slots |
|---|---|
| laptop | base, lid |
| microwave | body, door |
| safe | body, door |
| trashcan | body, lid, pedal |
| drawer (storage furniture) | body, drawer_0 ... drawer_3 (bottom to top), door |

The `seg_slot` labels of the loaders follow the stored labels' layout: 0 background, 1 hand, 2 + slot.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from contactart_data.conventions.categories import check_category
from contactart_data.errors import AssetError

SEG_BACKGROUND, SEG_HAND, SEG_FIRST_PART = 0, 1, 2

MAX_DRAWERS = 4
SLOTS: dict[str, tuple[str, ...]] = {
    "laptop": ("base", "lid"),
    "microwave": ("body", "door"),
    "safe": ("body", "door"),
    "trashcan": ("body", "lid", "pedal"),
    "drawer": ("body", *(f"drawer_{i}" for i in range(MAX_DRAWERS)), "door"),
}
# The asset role that fills each slot (drawer_i: the i-th drawer from the bottom).
_ROLE_OF_SLOT = {"base": "base", "body": "base", "lid": "lid", "door": "door", "pedal": "pedal"}


def slot_names(category: str) -> tuple[str, ...]:
    """The slots of a category, in slot order."""
    return SLOTS[check_category(category)]


def part_slots(meta: dict[str, Any]) -> dict[str, int]:
    """{link name: slot index} for every part of an asset (metadata as in meta.json).

    Raises AssetError naming the part when a part has no slot in its category (a role the category does not
    have, a second part for one slot, a fifth drawer)."""
    category = meta["category"]
    names = slot_names(category)
    where = f"asset {meta.get('id', '?')} ({category})"
    out: dict[str, int] = {}
    drawers: list[tuple[float, str]] = []
    for part in meta["parts"]:
        role, link = part["role"], part["link"]
        if role == "drawer" and any(n.startswith("drawer_") for n in names):
            drawers.append((float(part["box"]["center"][2]), link))
            continue
        slot = next((i for i, n in enumerate(names) if _ROLE_OF_SLOT.get(n) == role), None)
        if slot is None:
            raise AssetError(f"{where}: part {link!r} has role {role!r}, which no {category} slot takes "
                             f"(slots: {', '.join(names)})")
        taken = next((k for k, v in out.items() if v == slot), None)
        if taken is not None:
            raise AssetError(f"{where}: parts {taken!r} and {link!r} both map to slot {names[slot]!r}")
        out[link] = slot
    if len(drawers) > MAX_DRAWERS:
        extra = sorted(drawers)[MAX_DRAWERS][1]
        raise AssetError(f"{where}: part {extra!r} is drawer {MAX_DRAWERS + 1} from the bottom; {category} has "
                         f"{MAX_DRAWERS} drawer slots")
    first = names.index("drawer_0") if drawers else 0
    # Bottom to top by the height of the drawer box's centre in the rest frame (+z up); ties by link name.
    for rank, (_, link) in enumerate(sorted(drawers)):
        out[link] = first + rank
    return out


def link_slot_table(link_names: list[str], meta: dict[str, Any]) -> np.ndarray:
    """[L] int64: the slot of each link of an episode (`link_names` order), -1 for a link that is no part."""
    slots = part_slots(meta)
    return np.array([slots.get(name, -1) for name in link_names], dtype=np.int64)


def seg_to_slot(seg: np.ndarray, link_slots: np.ndarray) -> np.ndarray:
    """Link segmentation labels (0 background, 1 hand, 2 + link) to slot labels (0, 1, 2 + slot); a link that
    is no part becomes background."""
    seg = np.asarray(seg)
    lut = np.concatenate([[SEG_BACKGROUND, SEG_HAND],
                          np.where(link_slots >= 0, link_slots + SEG_FIRST_PART, SEG_BACKGROUND)])
    return lut[np.clip(seg, 0, len(lut) - 1)].astype(np.int64)
