"""NOCS, box and pose helpers (contactart_data.conventions): numbers, corner order, numpy/torch agreement."""

from __future__ import annotations

import numpy as np
import pytest

from contactart_data.conventions import nocs
from contactart_data.conventions.frames import (
    axis_angle_to_matrix,
    invert_pose,
    make_pose,
    matrix_to_rpy,
    pose_from_pq,
    rpy_to_matrix,
    transform_points,
)

CENTER = np.array([0.1, -0.2, 0.3])
EXTENTS = np.array([0.2, 0.4, 0.6])
POSE = make_pose(axis_angle_to_matrix([1.0, 2.0, 3.0], 0.7), [1.0, 2.0, 3.0])


def test_corner_order_is_documented_bit_order():
    corners = nocs.box_corners(CENTER, EXTENTS)
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners[0], CENTER - EXTENTS / 2)
    np.testing.assert_allclose(corners[1], CENTER + EXTENTS / 2 * [-1, -1, 1])
    np.testing.assert_allclose(corners[4], CENTER + EXTENTS / 2 * [1, -1, -1])
    np.testing.assert_allclose(corners[7], CENTER + EXTENTS / 2)
    lengths = np.linalg.norm(corners[nocs.BOX_EDGES[:, 0]] - corners[nocs.BOX_EDGES[:, 1]], axis=1)
    assert sorted(np.round(lengths, 9)) == sorted([0.2] * 4 + [0.4] * 4 + [0.6] * 4)
    for face, axis, sign in zip(nocs.BOX_FACES, [0, 0, 1, 1, 2, 2], [-1, 1] * 3, strict=True):
        assert np.allclose(corners[face, axis], CENTER[axis] + sign * EXTENTS[axis] / 2)


def test_nocs_formula_and_round_trip():
    scale = nocs.nocs_scale(EXTENTS)
    assert scale == pytest.approx(np.sqrt(0.04 + 0.16 + 0.36))
    posed = nocs.pose_box(CENTER, EXTENTS, POSE)
    n = nocs.points_to_nocs(posed, CENTER, scale, POSE)
    expected = ((posed - POSE[:3, 3]) @ POSE[:3, :3] - CENTER) / scale + 0.5  # R^T (p - t), row vectors
    np.testing.assert_allclose(n, expected, atol=1e-12)
    np.testing.assert_allclose(n.min(axis=0), 0.5 - EXTENTS / scale / 2, atol=1e-12)
    np.testing.assert_allclose(n.max(axis=0), 0.5 + EXTENTS / scale / 2, atol=1e-12)
    np.testing.assert_allclose(nocs.nocs_to_points(n, CENTER, scale, POSE), posed, atol=1e-12)
    assert nocs.points_in_box(posed, CENTER, EXTENTS, POSE, tol=1e-9).all()
    assert not nocs.points_in_box(posed * 1.1, CENTER, EXTENTS, POSE, tol=1e-9).all()


def test_torch_matches_numpy():
    torch = pytest.importorskip("torch")
    pts = np.random.default_rng(0).normal(size=(5, 3))
    scale = nocs.nocs_scale(EXTENTS)
    want = nocs.points_to_nocs(pts, CENTER, scale, POSE)
    got = nocs.points_to_nocs(
        torch.tensor(pts), torch.tensor(CENTER), torch.tensor(scale), torch.tensor(POSE)
    )
    assert isinstance(got, torch.Tensor)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    corners = nocs.pose_box(torch.tensor(CENTER), torch.tensor(EXTENTS), torch.tensor(POSE))
    np.testing.assert_allclose(corners.numpy(), nocs.pose_box(CENTER, EXTENTS, POSE), atol=1e-12)
    # Batched poses broadcast over the leading dimension.
    batch = np.stack([POSE, np.eye(4)])
    out = nocs.points_to_nocs(np.stack([pts, pts]), CENTER, scale, batch)
    np.testing.assert_allclose(out[0], want, atol=1e-12)


def test_pose_helpers():
    rpy = np.array([0.3, -0.4, 2.0])
    np.testing.assert_allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-12)
    np.testing.assert_allclose(invert_pose(POSE) @ POSE, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(
        pose_from_pq([0, 0, 0], [np.cos(0.35), 0, 0, np.sin(0.35)])[:3, :3],
        axis_angle_to_matrix([0, 0, 1], 0.7),
        atol=1e-12,
    )
    part = nocs.part_pose(POSE @ make_pose(translation=[0.1, 0, 0]), make_pose(translation=[0.1, 0, 0]))
    np.testing.assert_allclose(part, POSE, atol=1e-12)
    np.testing.assert_allclose(transform_points(np.zeros((1, 3)), POSE)[0], POSE[:3, 3])
