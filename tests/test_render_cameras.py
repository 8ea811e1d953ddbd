"""Camera convention and placement: OpenCV <-> SAPIEN round trip, exact clean depth, seeded presets."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from render_fixtures import BOXES, analytic_box_depth, box_scene, rgb_camera

from contactart_data.conventions.camera import (
    SAPIEN_FROM_OPENCV,
    backproject,
    extrinsics_from_sapien_pose,
    look_at,
    project,
    sapien_pose_from_extrinsics,
)
from contactart_data.errors import ContactArtError
from contactart_data.render.cameras import Camera, load_camera_file, sample_cameras
from contactart_data.render.scene import linear_depth

W, H = 320, 240


def _box_distance(points: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest box surface or the floor (z = 0)."""
    best = np.abs(points[:, 2])
    for centre, half, _ in BOXES:
        q = np.abs(points - np.asarray(centre)) - np.asarray(half)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        best = np.minimum(best, np.abs(outside + inside))
    return best


@pytest.fixture(scope="module")
def box_render(renderer):
    scene, _ = box_scene()
    mount, cam, k, extr = rgb_camera(scene, W, H)
    scene.update_render()
    cam.take_picture()
    zbuf = cam.get_picture("GbufferDepth").reshape(H, W)
    return {"cam": cam, "k": k, "extr": extr, "depth": linear_depth(zbuf, cam.near, cam.far), "mount": mount}


def test_pose_extrinsics_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        eye, target = rng.normal(size=3), rng.normal(size=3)
        pose = look_at(eye, target)
        extr = extrinsics_from_sapien_pose(pose)
        assert np.allclose(sapien_pose_from_extrinsics(extr), pose, atol=1e-12)
        # The target lies on the OpenCV optical axis (+z), in front of the camera.
        cam = extr[:3, :3] @ target + extr[:3, 3]
        assert cam[2] > 0 and np.allclose(cam[:2], 0, atol=1e-9)
    # OpenCV x right, y down, z forward = SAPIEN -y, -z, +x.
    assert np.allclose(SAPIEN_FROM_OPENCV @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(SAPIEN_FROM_OPENCV @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(SAPIEN_FROM_OPENCV @ [0, 1, 0], [0, 0, -1])


def test_convention_matches_sapien_matrices(box_render):
    cam, k, extr = box_render["cam"], box_render["k"], box_render["extr"]
    assert np.allclose(cam.get_intrinsic_matrix(), k, atol=1e-4)
    assert np.allclose(cam.get_extrinsic_matrix(), extr[:3], atol=1e-5)
    # SAPIEN's model matrix is the OpenGL camera (x right, y up, z back) in the world.
    assert np.allclose(cam.get_model_matrix(), np.linalg.inv(extr) @ np.diag([1, -1, -1, 1]), atol=1e-5)
    # A known world point (top-front-centre of box 0) projects to the same pixel with both.
    point = np.array([[0.12, 0.0, 0.30]])
    uv, z = project(point, k, extr)
    p_cam = cam.get_extrinsic_matrix() @ np.append(point[0], 1.0)
    uv_sapien = (cam.get_intrinsic_matrix() @ p_cam)[:2] / p_cam[2]
    assert np.allclose(uv[0], uv_sapien, atol=1e-3) and z[0] > 0
    # ... and that pixel's rendered depth is that point's depth.
    u, v = int(uv[0, 0]), int(uv[0, 1] + 1)  # one pixel below the top edge: on the front face
    assert abs(box_render["depth"][v, u] - z[0]) < 0.01


def test_clean_depth_is_exact_on_interior_pixels(box_render):
    depth, k, extr = box_render["depth"], box_render["k"], box_render["extr"]
    analytic, label = analytic_box_depth(BOXES, k, extr, (W, H))
    lab = (label + 1).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    interior = (cv2.erode(lab, kernel) == cv2.dilate(lab, kernel)) & (label >= 1)
    assert interior.sum() > 2000
    err = np.abs(depth - analytic)[interior]
    assert err.max() < 1e-3, (
        f"max clean-depth error {err.max() * 1000:.3f} mm on {interior.sum()} interior pixels"
    )
    assert np.all(depth[label < 0] == 0)  # nothing hit: 0


def test_backprojected_depth_lands_on_boxes(box_render):
    depth, k, extr = box_render["depth"], box_render["k"], box_render["extr"]
    _, label = analytic_box_depth(BOXES, k, extr, (W, H))
    points = backproject(depth, k, extr)
    on = (depth > 0) & (label >= 1)
    dist = _box_distance(points[on])
    assert np.median(dist) < 2e-3
    assert np.percentile(dist, 95) < 5e-3


def test_sampling_is_per_view_and_seeded():
    args = dict(seed=3, episode_id="ep", width=64, height=48, centre=np.zeros(3), extent=0.5)
    for preset in ("hemisphere", "ring", "egocentric"):
        four = sample_cameras(preset, range(4), **args)
        eight = sample_cameras(preset, range(8), **args)
        for v in range(4):
            assert np.array_equal(four[v].extrinsics, eight[v].extrinsics)
            assert np.array_equal(four[v].intrinsics, eight[v].intrinsics)
        other = sample_cameras(preset, range(4), **{**args, "seed": 4})
        assert not np.allclose(other[0].extrinsics, four[0].extrinsics)


def test_hemisphere_views_look_at_the_object():
    cams = sample_cameras("hemisphere", range(32), 0, "ep", 64, 48, np.array([0, 0, 0.2]), 0.5)
    for cam in cams.values():
        dist = np.linalg.norm(cam.position - np.array([0, 0, 0.2]))
        assert 0.5 - 1e-9 <= dist <= 1.5 + 1e-9
        assert cam.position[2] > 0.2  # upper hemisphere
        uv, z = project(np.array([[0, 0, 0.2]]), cam.intrinsics, cam.extrinsics)
        assert z[0] > 0 and 0 <= uv[0, 0] < 64 and 0 <= uv[0, 1] < 48
        assert 0.95 < cam.sampled["focal_scale"] < 1.05
    # round trip through the stored attributes
    cam = cams[0]
    again = Camera.from_attrs(json.loads(json.dumps(cam.attrs())))
    assert np.allclose(again.extrinsics, cam.extrinsics) and np.allclose(again.intrinsics, cam.intrinsics)


def test_egocentric_is_behind_the_hand_at_head_height():
    hand = np.array([0.4, 0.0, 0.3])
    cams = sample_cameras("egocentric", range(8), 0, "ep", 64, 48, np.array([0, 0, 0.2]), 0.4, hand=hand)
    for cam in cams.values():
        assert np.linalg.norm(cam.position[:2]) > np.linalg.norm(
            hand[:2]
        )  # farther from the object than the hand
        assert cam.position[2] > hand[2] + 0.25


def test_camera_file(tmp_path):
    path = tmp_path / "cams.json"
    extr = extrinsics_from_sapien_pose(look_at(np.array([1.0, 0, 0.5]), np.zeros(3)))
    path.write_text(
        json.dumps(
            {
                "width": 80,
                "height": 60,
                "cameras": [
                    {"eye": [1, 1, 1], "target": [0, 0, 0], "fov_y": 0.8},
                    {"extrinsics": extr.tolist(), "intrinsics": [[70, 0, 40], [0, 70, 30], [0, 0, 1]]},
                ],
            }
        )
    )
    cams = load_camera_file(path, 640, 480)
    assert len(cams) == 2 and cams[0].width == 80
    assert np.allclose(cams[1].extrinsics, extr)
    picked = sample_cameras(str(path), [1], 0, "ep", 640, 480, np.zeros(3), 1.0)
    assert np.allclose(picked[1].intrinsics[0, 0], 70)
    with pytest.raises(ContactArtError, match="holds 2 cameras"):
        sample_cameras(str(path), [2], 0, "ep", 640, 480, np.zeros(3), 1.0)
    bad = tmp_path / "bad.json"
    bad.write_text('{"cameras": [{"eye": [1, 2]}]}')
    with pytest.raises(ContactArtError, match="malformed"):
        load_camera_file(bad, 64, 48)
    with pytest.raises(ContactArtError, match="not found"):
        load_camera_file(tmp_path / "nope.json", 64, 48)
