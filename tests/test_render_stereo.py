"""Simulated D415 active stereo on CPU: geometry, matching, registration and accuracy on an analytic box scene."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from render_fixtures import box_scene, rgb_camera

from contactart_data.errors import ContactArtError
from contactart_data.render.stereo import (
    ActiveStereoSensor,
    apply_ir_noise,
    d415,
    disparity_to_depth,
    match_disparity,
    register_depth,
)
from contactart_data.render.stereo_eval import evaluate


def test_d415_preset():
    cfg = d415()
    assert (cfg.ir_width, cfg.ir_height) == (848, 480)
    assert cfg.ir_focal == pytest.approx(609.5)
    assert cfg.baseline == pytest.approx(0.0545)
    assert (cfg.min_depth, cfg.max_depth) == (0.2, 10.0)
    assert d415(1280).ir_focal == pytest.approx(920.0) and d415(1280).ir_height == 720
    assert d415(matcher="d415").matcher.block_size == 7 and d415(matcher="d415").matcher.uniqueness == 15
    with pytest.raises(ContactArtError, match="unknown stereo matcher"):
        d415(matcher="nope")
    attrs = cfg.as_dict()
    assert attrs["baseline"] == pytest.approx(0.0545) and len(attrs["ir_intrinsics"]) == 3


def test_matching_recovers_a_known_disparity():
    rng = np.random.default_rng(0)
    texture = (rng.random((120, 400)) > 0.7).astype(np.uint8) * 200 + 20
    texture = cv2.GaussianBlur(texture, (3, 3), 0.7)
    shift = 23
    left = texture[:, :320].copy()
    right = texture[
        :, shift : shift + 320
    ].copy()  # a point at x in the left image is at x - shift in the right one
    disp = match_disparity(left, right, d415().matcher)
    inner = disp[10:-10, 150:-10]
    assert np.mean(np.abs(inner[inner > 0] - shift) < 0.5) > 0.95
    depth = disparity_to_depth(disp, 600.0, 0.05, 0.2, 10.0)
    assert np.median(depth[10:-10, 150:-10][inner > 0]) == pytest.approx(600 * 0.05 / shift, rel=1e-3)
    with pytest.raises(ContactArtError, match="uint8"):
        match_disparity(left.astype(np.float32), right, d415().matcher)


def test_register_depth_moves_points_between_cameras():
    k = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    depth = np.full((60, 80), 2.0, np.float32)
    same = register_depth(depth, k, k, np.eye(4), (80, 60))
    assert np.allclose(same, 2.0)
    # A camera 0.1 m to the right sees the plane shifted by f * 0.1 / 2 = 5 px to the left.
    shifted = np.eye(4)
    shifted[0, 3] = -0.1
    moved = register_depth(depth, k, k, shifted, (80, 60), fill_holes=False)
    assert np.all(moved[:, 75:] == 0) and np.allclose(moved[:, :75], 2.0)
    # z-buffer: the nearer of two surfaces landing on one pixel wins.
    two = depth.copy()
    two[:, 40:] = 1.0
    assert register_depth(two, k, k, np.eye(4), (80, 60))[:, 45:].max() == pytest.approx(1.0)


def test_ir_noise_knobs():
    img = np.full((50, 60), 100, np.uint8)
    img[:, 30:] = 200
    rng = np.random.default_rng(0)
    off = dataclasses.replace(d415(), speckle_shape=0.0, thermal_sigma=0.0)
    assert np.array_equal(apply_ir_noise(img, off, rng), img)
    noisy = apply_ir_noise(img, d415(), rng)
    assert 0.5 < np.std(noisy[:, :25].astype(float)) < 6  # speckle shape 1333 on 100: sigma about 2.7 levels
    blurred = apply_ir_noise(img, dataclasses.replace(off, blur_sigma=1.5), rng)
    assert 100 < blurred[0, 30] < 200 and blurred[0, 0] == 100


@pytest.fixture(scope="module")
def box_stereo(renderer):
    from contactart_data.render.stereo_eval import run_box_scene

    return run_box_scene(d415(), 640, 480, seed=0)


def test_stereo_depth_looks_like_a_sensor(box_stereo):
    m = box_stereo["metrics"]
    assert m["pixels"] > 20000
    assert m["valid_fraction"] >= 0.90
    assert m["median_abs_rel_error"] <= 0.01
    # Covers 0.4-1.2 m.
    filled = [b for b in m["by_depth"] if b["pixels"] > 500]
    assert filled[0]["bin"].startswith("0.4") and any(b["bin"].startswith("1.0") for b in filled)
    # Errors concentrate at depth edges, and invalid pixels at occlusion boundaries: not uniform noise.
    e = m["edge"]
    assert e["mean_abs_rel_error_near_edge"] > 3 * e["mean_abs_rel_error_interior"]
    assert e["invalid_near_edge"] > 0.02 and e["invalid_interior"] < 0.01
    assert e["invalid_near_edge"] > 5 * e["invalid_interior"]
    # The error grows with depth (disparity quantisation), as a real sensor's does.
    rel = [b["median_rel"] for b in m["by_depth"][:4]]
    assert rel[0] < rel[3]


def test_occlusion_shadow_is_invalid(box_stereo):
    # Left of each box (seen from the left IR camera) the right camera cannot see the floor: a band of holes.
    stereo, label = box_stereo["stereo"], box_stereo["label"]
    box = (label == 1).astype(np.uint8)
    # dilate with anchor (0, 0) marks pixels that have the box within 8 px to their right, i.e. the band left of it.
    left_band = cv2.dilate(box, np.ones((1, 9), np.uint8), anchor=(0, 0)) & (1 - box) & (label == 0)
    right_band = cv2.dilate(box, np.ones((1, 9), np.uint8), anchor=(8, 0)) & (1 - box) & (label == 0)
    invalid_left = np.mean(stereo[left_band.astype(bool)] == 0)
    invalid_right = np.mean(stereo[right_band.astype(bool)] == 0)
    assert invalid_left > 0.5 > invalid_right + 0.3


def test_sensor_ir_mode_restores_the_scene(renderer):
    scene, _ = box_scene()
    mount, cam, k, extr = rgb_camera(scene, 64, 48)
    cfg = d415(212)
    sensor = ActiveStereoSensor(scene, mount, cfg)
    ambient = list(scene.ambient_light)
    left, right = sensor.capture_ir(np.random.default_rng(0))
    assert left.shape == (120, 212) and left.dtype == np.uint8 and left.std() > 5
    assert np.allclose(scene.ambient_light, ambient)
    assert np.allclose(sensor.light.color, 0.0)
    with pytest.raises(ContactArtError, match="only one is allowed"):
        ActiveStereoSensor(scene, mount, cfg)
    out = sensor.capture(k, (64, 48), np.random.default_rng(0), keep_ir=True)
    assert out["stereo_depth"].shape == (48, 64) and out["ir_left"].shape == (120, 212)


def test_evaluate_counts_edges():
    clean = np.ones((40, 40), np.float32)
    clean[:, 20:] = 2.0
    stereo = clean.copy()
    stereo[:, 19:21] = 0.0
    m = evaluate(stereo, clean, np.ones_like(clean, bool))
    assert m["edge"]["invalid_near_edge"] > 0.2 and m["edge"]["invalid_interior"] == 0.0
