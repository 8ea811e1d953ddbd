"""Model-ready samples on every category: part slots, Umeyama pose targets and joint parameters in the camera
frame, checked against the geometry (clean depth), before and after `RotateUp`.

One episode per category (trashcan 0 has a pedal, drawer 5 has four drawers), one 160x120 view, clean depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from contactart_data import PointCloudDataset
from contactart_data.conventions.frames import axis_angle_to_matrix
from contactart_data.conventions.nocs import box_corners
from contactart_data.conventions.slots import SLOTS
from contactart_data.label import LabelOptions, label_contacts
from contactart_data.loaders import RotateUp
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.render.stage import RenderOptions, render_dataset

POINTS = 512
INSTANCE = {"laptop": 0, "drawer": 5, "safe": 0, "microwave": 0, "trashcan": 0}


@pytest.fixture(scope="module")
def every_category(tmp_path_factory, renderer):
    path = tmp_path_factory.mktemp("slots") / "ds"
    for category, index in INSTANCE.items():
        record_dataset(path, category, RecordOptions(episodes_per_instance=1, fps=5.0, keep_failed=True),
                       instances=[index], progress=False)
    render_dataset(path, RenderOptions(views=1, width=160, height=120, stereo="none"), progress=False)
    label_contacts(path, LabelOptions(points=POINTS, depth="clean"), progress=False)
    return path


def _samples(path, transform=None, every=4):
    ds = PointCloudDataset(path, split="all", depth="clean", points=POINTS, transform=transform, seed=5)
    return ds, [ds[i] for i in range(0, len(ds), every)]


def test_slots_cover_every_category(every_category):
    ds, samples = _samples(every_category)
    assert ds.max_parts == {c: len(s) for c, s in SLOTS.items()}
    seen = {}
    for s in samples:
        cat, valid = s["category_name"], s["slot_valid"].numpy()
        seen.setdefault(cat, valid)
        n = int(s["n_valid"])
        seg_slot = s["seg_slot"].numpy()[:n]
        # a point's slot label is 2 + slot, and slot_visible says which slots have points
        assert np.array_equal(s["slot_visible"].numpy(), np.isin(np.arange(len(valid)) + 2, seg_slot))
        assert not (s["slot_visible"].numpy() & ~valid).any()
        assert np.array_equal(seg_slot < 2, s["seg"].numpy()[:n] < 2)  # background and hand keep their labels
    names = {c: [SLOTS[c][k] for k in np.flatnonzero(v)] for c, v in seen.items()}
    assert names == {"laptop": ["base", "lid"], "drawer": ["body", "drawer_0", "drawer_1", "drawer_2", "drawer_3"],
                     "safe": ["body", "door"], "microwave": ["body", "door"], "trashcan": ["body", "lid", "pedal"]}


def _check_pose_targets(s) -> int:
    """s R nocs + T gives the clean points of each part (< 1 mm); nocs_box through (s, R, T) is `boxes` (1e-5);
    part_center is the mean of the box corners; part_rot6d is R's first two columns. Returns parts checked."""
    checked = 0
    R = s["part_rot"].double()
    assert torch.allclose(s["part_rot6d"], torch.cat([s["part_rot"][..., 0], s["part_rot"][..., 1]], -1))
    for k in np.flatnonzero(s["slot_valid"].numpy()):
        scale, T = s["part_nocs_scale"][k].double(), s["part_nocs_trans"][k].double()
        box = scale * s["nocs_box"][k].double() @ R[k].T + T
        assert torch.allclose(box, s["boxes"][k].double(), atol=1e-5), k
        assert torch.allclose(s["part_center"][k].double(), s["boxes"][k].double().mean(0), atol=1e-5)
        mask = (s["seg_slot"] == 2 + int(k)).numpy()
        mask[int(s["n_valid"]):] = False
        if mask.any():
            p = scale * s["nocs"][mask].double() @ R[k].T + T
            assert (p - s["points"][mask].double()).norm(dim=-1).max() < 1e-3, k
            checked += 1
    return checked


def _check_joints(s) -> int:
    """Moving each joint by its state about the returned axis and pivot takes the part, placed at rest by its
    parent (the body, slot 0, in every asset here), to its posed box (< 1 mm); prismatic joints only translate."""
    R, t = s["part_rot"].double(), s["part_trans"].double()
    checked = 0
    for k in np.flatnonzero(s["slot_valid"].numpy()):
        kind = int(s["joint_type"][k])
        if kind == 0:
            continue
        rest = box_corners(s["box_center"][k].double(), s["part_extents"][k].double()) @ R[0].T + t[0]
        axis, pivot, q = s["joint_axis"][k].double(), s["joint_pivot"][k].double(), float(s["joint_state"][k])
        assert abs(float(axis.norm()) - 1) < 1e-5
        lo, hi = s["joint_limits"][k].tolist()
        assert lo - 1e-4 <= q <= hi + 1e-4, (k, q, lo, hi)
        if kind == 1:
            M = torch.as_tensor(axis_angle_to_matrix(axis.numpy(), q))
            moved = (rest - pivot) @ M.T + pivot
        else:
            moved = rest + q * axis
            assert torch.allclose(R[k], R[0], atol=1e-5)  # a drawer does not turn
        assert (moved - s["boxes"][k].double()).norm(dim=-1).max() < 1e-3, (s["category_name"], k, kind)
        checked += 1
    return checked


@pytest.mark.parametrize("transform", [None, "rotate"])
def test_pose_targets_and_joints_on_every_category(every_category, transform):
    _, samples = _samples(every_category, RotateUp() if transform else None)
    parts = {}
    joints = {}
    for s in samples:
        parts[s["category_name"]] = parts.get(s["category_name"], 0) + _check_pose_targets(s)
        joints[s["category_name"]] = joints.get(s["category_name"], 0) + _check_joints(s)
    assert set(parts) == set(SLOTS) and min(parts.values()) > 0 and min(joints.values()) > 0, (parts, joints)
    # prismatic joints were among those checked, and moved
    drawer = [s for s in samples if s["category_name"] == "drawer"]
    assert any((s["joint_type"] == 2).any() and s["joint_state"].abs().max() > 0.01 for s in drawer)
