"""Fitting hand parameters to keypoints: random in-limit poses, and a smooth sequence with warm starts."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from contactart_data.errors import HandModelError
from contactart_data.hand import HandLayer, fit_to_keypoints, sample_pose_in_limits, standin_hand_model
from contactart_data.hand.rotations import euler_xyz_to_axis_angle_np


@pytest.fixture(scope="module")
def layer():
    return HandLayer(standin_hand_model(), dtype=torch.float64)


def _keypoints(layer, pose, shape, trans):
    with torch.no_grad():
        return layer(
            torch.tensor(pose), torch.tensor(shape), torch.tensor(trans), return_vertices=False
        ).keypoints.numpy()


def test_fit_recovers_random_in_limit_poses(layer):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rng = np.random.default_rng(7)
        n = 10
        euler = sample_pose_in_limits(rng, n)
        pose = np.concatenate(
            [
                Rotation.random(n, random_state=3).as_rotvec(),
                euler_xyz_to_axis_angle_np(euler).reshape(n, 45),
            ],
            1,
        )
        shape = rng.normal(size=(n, 10))
        trans = rng.normal(size=(n, 3)) * 0.2
        target = _keypoints(layer, pose, shape, trans)
        errors = []
        start = time.perf_counter()
        for i in range(n):
            fit = fit_to_keypoints(target[i], layer=layer)
            assert fit.pose.shape == (48,) and fit.shape.shape == (10,) and fit.trans.shape == (3,)
            got = _keypoints(layer, fit.pose[None], fit.shape[None], fit.trans[None])[0]
            errors.append(np.linalg.norm(got - target[i], axis=1) * 1e3)
        per_frame = (time.perf_counter() - start) / n
    finally:
        torch.set_num_threads(threads)
    errors = np.array(errors)
    print(
        f"\nfit: mean {errors.mean():.3f} mm, p95 {np.percentile(errors, 95):.3f} mm, worst {errors.max():.3f} mm, "
        f"{per_frame:.3f} s/frame on 1 thread"
    )
    # Measured 2026-12-15 (this VM, stand-in hand, 1 thread): mean 0.378 mm, p95 0.849 mm, worst 1.245 mm.
    # Allowed: about 3x that (the fit is deterministic here; the margin is for other CPUs and torch builds).
    assert errors.mean() <= 1.15
    assert errors.max() <= 3.75


def test_fit_sequence_warm_start_and_known_shape(layer):
    rng = np.random.default_rng(11)
    t = 10
    a, b = sample_pose_in_limits(rng, 2, margin=0.1)
    alphas = np.linspace(0.0, 0.5, t)[:, None, None]  # up to ~0.1 rad per joint per frame
    euler = (1 - alphas) * a + alphas * b
    root = Rotation.from_rotvec([0.3, -0.2, 0.5]) * Rotation.from_rotvec(
        np.outer(np.linspace(0, 0.4, t), [0, 1, 0])
    )
    pose = np.concatenate([root.as_rotvec(), euler_xyz_to_axis_angle_np(euler).reshape(t, 45)], 1)
    shape = rng.normal(size=10)
    trans = np.outer(np.linspace(0, 0.05, t), [1.0, 0.5, 0.0])
    target = _keypoints(layer, pose, np.tile(shape, (t, 1)), trans)
    fit = fit_to_keypoints(target, shape=shape, layer=layer)
    assert fit.pose.shape == (t, 48) and fit.trans.shape == (t, 3)
    assert np.array_equal(fit.shape, shape)
    got = _keypoints(layer, fit.pose, np.tile(fit.shape, (t, 1)), fit.trans)
    errors = np.linalg.norm(got - target, axis=2) * 1e3
    print(f"\nsequence fit: mean {errors.mean():.3f} mm, worst {errors.max():.3f} mm")
    # Smoothness toward the constant-velocity prediction costs a little accuracy on noise-free data.
    assert errors.mean() <= 2.0 and errors.max() <= 5.0


def test_fit_rejects_bad_keypoints(layer):
    with pytest.raises(HandModelError, match=r"\[21, 3\]"):
        fit_to_keypoints(np.zeros((20, 3)), layer=layer)
    bad = np.zeros((21, 3))
    bad[3, 1] = np.nan
    with pytest.raises(HandModelError, match="NaN"):
        fit_to_keypoints(bad, layer=layer)


def test_fit_noisy_sequence_denoises(layer):
    """With 3 mm keypoint noise (MediaPipe-like), priors and smoothness pull the fit toward the clean hand."""
    rng = np.random.default_rng(3)
    t = 12
    a, b = sample_pose_in_limits(rng, 2, margin=0.1)
    alphas = np.linspace(0.0, 1.0, t)[:, None, None]
    pose = np.concatenate(
        [
            Rotation.from_rotvec(np.outer(np.linspace(0, 0.5, t), [0, 1, 0.3])).as_rotvec(),
            euler_xyz_to_axis_angle_np((1 - alphas) * a + alphas * b).reshape(t, 45),
        ],
        1,
    )
    shape = rng.normal(size=10)
    clean = _keypoints(
        layer, pose, np.tile(shape, (t, 1)), np.outer(np.linspace(0, 0.05, t), [1.0, 0.0, 0.0])
    )
    noisy = clean + rng.normal(size=clean.shape) * 0.003
    fit = fit_to_keypoints(noisy, layer=layer)
    got = _keypoints(layer, fit.pose, np.tile(fit.shape, (t, 1)), fit.trans)
    input_error = np.linalg.norm(noisy - clean, axis=2).mean() * 1e3
    fit_error = np.linalg.norm(got - clean, axis=2).mean() * 1e3
    jitter_in = np.linalg.norm(np.diff(noisy, 2, axis=0), axis=2).mean() * 1e3
    jitter_fit = np.linalg.norm(np.diff(got, 2, axis=0), axis=2).mean() * 1e3
    print(
        f"\nnoisy fit: input {input_error:.2f} mm -> fit {fit_error:.2f} mm from clean; jitter {jitter_in:.2f} -> {jitter_fit:.2f} mm"
    )
    assert fit_error < 0.85 * input_error
    assert jitter_fit < 0.7 * jitter_in
