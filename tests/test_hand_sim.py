"""SimHand in SAPIEN: tracking a scripted pose sequence, exact read-back, joint limits, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

sapien = pytest.importorskip("sapien")

from contactart_data.hand import JOINT_LIMITS, sample_pose_in_limits  # noqa: E402
from contactart_data.hand.rotations import euler_xyz_to_axis_angle_np  # noqa: E402
from contactart_data.hand.sim_hand import SimHand  # noqa: E402

TIPS = [4, 8, 12, 16, 20]


@pytest.fixture(scope="module")
def hand():
    scene = sapien.Scene()
    scene.set_timestep(1 / 240)
    return SimHand(scene, shape=np.linspace(-1, 1, 10))


def _script(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(5)
    euler = sample_pose_in_limits(rng, n, margin=0.05)
    keys = []
    for i in range(n):
        root = rng.normal(size=3) * 0.6
        keys.append(
            (np.concatenate([root, euler_xyz_to_axis_angle_np(euler[i]).ravel()]), rng.normal(size=3) * 0.1)
        )
    return keys


def _readback_error(hand) -> float:
    """Largest gap between the physical links and HandLayer on the read-back: position (m), and rotation <= 1e-4."""
    pose, _, trans = hand.read_mano()
    diff = hand.layer_transforms(pose, trans) - hand.link_poses()
    assert np.abs(diff[:, :3, :3]).max() < 1e-4
    return float(np.linalg.norm(diff[:, :3, 3], axis=1).max())


def test_simhand_tracks_scripted_sequence_and_reads_back_exactly(hand):
    ramp, hold = 60, 120  # 0.25 s blend to each key pose, then 0.5 s hold
    steady, moving_readback, readback = [], [], []
    prev_pose, prev_trans = hand.read_mano()[0], hand.read_mano()[2]
    steps, step_time = 0, 0.0
    for pose, trans in _script(5):
        for k in range(1, ramp + 1):
            a = k / ramp
            # Interpolating Euler-free: blend axis-angle per joint (small steps, so fine for a script).
            hand.set_target((1 - a) * prev_pose + a * pose, (1 - a) * prev_trans + a * trans)
            t0 = time.perf_counter()
            hand.step()
            step_time += time.perf_counter() - t0
            steps += 1
            moving_readback.append(_readback_error(hand))
        hand.set_target(pose, trans)
        hand.step(hold)
        pose_read, _, trans_read = hand.read_mano()
        err = np.linalg.norm(
            hand.keypoints(pose_read, trans_read)[TIPS] - hand.keypoints(pose, trans)[TIPS], axis=1
        )
        steady.append(err.mean())
        readback.append(_readback_error(hand))
        prev_pose, prev_trans = pose, trans
    print(
        f"\nSimHand: steady-state fingertip error mean {np.mean(steady) * 1e3:.4f} mm (worst key {np.max(steady) * 1e3:.4f} mm); "
        f"read-back vs links {max(readback + moving_readback) * 1e3:.5f} mm; "
        f"{steps / step_time:.0f} steps/s while moving (hand alone, 1/240 s steps)"
    )
    # Measured 2026-12-15 (this VM): steady-state fingertip error mean 9.4e-7 m (0.00094 mm; worst key 2.4e-6 m).
    # Allowed: about 3x the mean.
    assert np.mean(steady) < 3e-6
    assert max(readback + moving_readback) < 0.001


def test_simhand_clips_targets_to_joint_limits(hand):
    pose = np.zeros(48)
    pose[3 * 2 + 2] = JOINT_LIMITS[2, 2, 1] + 0.8  # index2 flexion beyond its limit
    hand.set_target(pose, np.zeros(3))
    hand.step(240)
    read, _, trans = hand.read_mano()
    assert abs(read[3 * 2 + 2] - JOINT_LIMITS[2, 2, 1]) < 0.01
    assert _readback_error(hand) < 0.001
    assert np.abs(trans).max() < 0.001


def test_simhand_colliders_and_gravity(hand):
    from contactart_data.hand import SimHand as exported

    assert exported is SimHand
    names = {link.name for link in hand.articulation.links}
    assert len(hand.articulation.links) == 52 and hand.articulation.dof == 51
    assert "hand_wrist" in names and "hand_index3" in names
    assert all(link.disable_gravity for link in hand.articulation.links)
    for joint, (radius, length) in list(hand.collider_sizes.items())[1:]:
        assert 0.004 < radius < 0.015 and 0.005 < length < 0.06, joint


def test_simhand_pushes_an_object_and_ignores_itself():
    from scipy.spatial.transform import Rotation

    scene = sapien.Scene()
    scene.set_timestep(1 / 240)
    scene.add_ground(0)
    hand = SimHand(scene)
    builder = scene.create_actor_builder()
    builder.add_box_collision(half_size=[0.03, 0.03, 0.03], density=500)
    box = builder.build(name="box")
    box.set_pose(sapien.Pose([-0.06, -0.3, 0.03]))
    pose = np.zeros(48)
    pose[:3] = Rotation.from_euler("x", 90, degrees=True).as_rotvec()  # palm down
    hand.set_state(pose, np.array([0.0, 0.0, 0.2]))
    for k in range(480):  # lower the hand to 5 cm, then sweep it 45 cm along -y through the box
        hand.set_target(
            pose, np.array([0.0, -0.45 * max(0.0, (k - 120) / 360), 0.2 - 0.15 * min(1.0, k / 240)])
        )
        hand.step()
        pairs = {(c.bodies[0].entity.name, c.bodies[1].entity.name) for c in scene.get_contacts()}
        assert not any(a.startswith("hand") and b.startswith("hand") for a, b in pairs)
    assert box.pose.p[1] < -0.45  # pushed along with the hand
    _, _, trans = hand.read_mano()
    assert abs(trans[1] + 0.45) < 0.02  # the hand still reached its target while pushing


@pytest.mark.parametrize("threads", [1, 2])
def test_keypoints_batch_is_per_frame_keypoints_bit_for_bit(hand, threads):
    """record_episode poses an episode's keypoints in one batch (SimHand.keypoints_batch): they must be the
    per-frame `keypoints` exactly, or a seed would no longer reproduce its stored episode; 70 frames as an
    episode has, at 1 and 2 torch threads."""
    import torch

    keys = _script(70)
    pose = np.stack([k[0] for k in keys])
    trans = np.stack([k[1] for k in keys])
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        one = np.stack([hand.keypoints(p, t) for p, t in zip(pose, trans, strict=True)])
        batch = hand.keypoints_batch(pose, trans)
    finally:
        torch.set_num_threads(before)
    assert batch.shape == (70, 21, 3) and np.abs(one).max() > 0.05
    assert np.array_equal(one, batch)
