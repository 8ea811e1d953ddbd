"""Sample keys derived from the part poses, computed in one place for the datasets and the transforms."""

from __future__ import annotations

from typing import Any

import numpy as np

from contactart_data.conventions.nocs import umeyama_targets


def rot6d(rot: np.ndarray) -> np.ndarray:
    """6D rotation (Zhou et al. 2019): the first two columns of R, [..., 6] = (R[:, 0], R[:, 1])."""
    return np.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def set_pose_targets(s: dict[str, Any]) -> dict[str, Any]:
    """The keys derived from the part poses, computed in one place (`conventions.nocs.umeyama_targets`):
    `part_rot6d`, and the Umeyama targets `part_nocs_scale`, `part_nocs_trans`, `nocs_box`, `part_center`.
    The dataset calls it when it builds a sample, and `RotateUp` after it moves the poses."""
    valid = s["slot_valid"]
    scale, trans, box, center = umeyama_targets(s["part_rot"].astype(np.float64), s["part_trans"].astype(np.float64),
                                                s["part_scale"].astype(np.float64), s["box_center"].astype(np.float64),
                                                s["part_extents"].astype(np.float64),
                                                s["nocs_center"].astype(np.float64))
    s["part_rot6d"] = rot6d(s["part_rot"])
    s["part_nocs_scale"] = scale.astype(np.float32)
    s["part_nocs_trans"] = np.where(valid[..., None], trans, 0.0).astype(np.float32)
    s["nocs_box"] = np.where(valid[..., None, None], box, 0.0).astype(np.float32)
    s["part_center"] = np.where(valid[..., None], center, 0.0).astype(np.float32)
    return s
