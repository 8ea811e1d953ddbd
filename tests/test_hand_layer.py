"""HandLayer against an independent numpy forward pass; gradients; backends; PCA and keypoint-only paths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from contactart_data.conventions.keypoints import KEYPOINT_FROM_JOINTS_AND_TIPS, PARENTS
from contactart_data.errors import HandModelError
from contactart_data.hand import HandLayer, standin_hand_model
from contactart_data.hand.model import model_from_arrays


def numpy_forward(m, pose, shape, trans):
    """Plain-numpy MANO forward pass for one hand, written from the MANO paper's equations (loops, no torch)."""
    v_shaped = m.v_template + m.shapedirs @ shape
    j_rest = m.J_regressor @ v_shaped
    rots = []
    for j in range(16):
        w = pose[3 * j : 3 * j + 3]
        angle = np.linalg.norm(w)
        if angle < 1e-12:
            rots.append(np.eye(3))
            continue
        k = w / angle
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rots.append(np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx)
    feature = np.concatenate([(rots[j] - np.eye(3)).ravel() for j in range(1, 16)])
    v_posed = v_shaped + m.posedirs @ feature
    world = [None] * 16
    for j in range(16):
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = j_rest[j] - (j_rest[PARENTS[j]] if j > 0 else 0.0)
        world[j] = local if j == 0 else world[PARENTS[j]] @ local
    verts = np.zeros_like(v_posed)
    for j in range(16):
        skin = world[j].copy()
        skin[:3, 3] -= world[j][:3, :3] @ j_rest[j]
        verts += m.weights[:, j : j + 1] * (v_posed @ skin[:3, :3].T + skin[:3, 3])
    verts += trans
    joints = np.stack([world[j][:3, 3] for j in range(16)]) + trans
    keypoints = np.concatenate([joints, verts[m.tip_ids]])[list(KEYPOINT_FROM_JOINTS_AND_TIPS)]
    return verts, joints, keypoints


def tiny_model(seed: int = 0, v: int = 40):
    """A small random MANO-shaped model (for gradcheck and the random-model comparison)."""
    rng = np.random.default_rng(seed)
    weights = rng.random((v, 16)) ** 4
    reg = rng.random((16, v))
    arrays = {
        "v_template": rng.normal(size=(v, 3)) * 0.05,
        "shapedirs": rng.normal(size=(v, 3, 10)) * 0.005,
        "posedirs": rng.normal(size=(v, 3, 135)) * 0.005,
        "J_regressor": reg / reg.sum(1, keepdims=True),
        "weights": weights / weights.sum(1, keepdims=True),
        "kintree_table": np.array([PARENTS, list(range(16))]),
        "f": rng.integers(0, v, size=(20, 3)),
        "hands_components": np.linalg.qr(rng.normal(size=(45, 45)))[0],
        "hands_mean": rng.normal(size=45) * 0.1,
    }
    return model_from_arrays(arrays, "test", "right", [0, 1, 2, 3, 4], "tiny model")


@pytest.mark.parametrize("which", ["standin", "random"])
def test_layer_matches_numpy(which):
    model = standin_hand_model() if which == "standin" else tiny_model(v=300)
    rng = np.random.default_rng(1)
    b = 6
    pose = rng.normal(size=(b, 48)) * 0.6
    shape = rng.normal(size=(b, 10)) * 1.5
    trans = rng.normal(size=(b, 3)) * 0.2
    worst = {}
    for dtype in (torch.float32, torch.float64):
        layer = HandLayer(model, dtype=dtype)
        out = layer(
            torch.tensor(pose, dtype=dtype),
            torch.tensor(shape, dtype=dtype),
            torch.tensor(trans, dtype=dtype),
        )
        diff = 0.0
        for i in range(b):
            v, j, k = numpy_forward(model, pose[i], shape[i], trans[i])
            diff = max(
                diff,
                np.abs(out.vertices[i].double().numpy() - v).max(),
                np.abs(out.joints[i].double().numpy() - j).max(),
                np.abs(out.keypoints[i].double().numpy() - k).max(),
            )
        worst[dtype] = diff
    print(
        f"\n{which}: max |layer - numpy| float32 {worst[torch.float32]:.2e} m, float64 {worst[torch.float64]:.2e} m"
    )
    assert worst[torch.float32] < 1e-5
    assert worst[torch.float64] < 1e-10


def test_keypoint_only_path_and_transforms_agree_with_full():
    layer = HandLayer(standin_hand_model(), dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    pose = torch.randn(4, 48, generator=gen, dtype=torch.float64) * 0.5
    shape = torch.randn(4, 10, generator=gen, dtype=torch.float64)
    trans = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    full = layer(pose, shape, trans)
    fast = layer(pose, shape, trans, return_vertices=False)
    assert fast.vertices is None
    assert torch.allclose(full.keypoints, fast.keypoints, atol=1e-12)
    assert torch.allclose(full.transforms[:, :, :3, 3], full.joints)
    rot = full.transforms[:, :, :3, :3]
    assert torch.allclose(
        rot @ rot.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(rot), atol=1e-12
    )
    # A rigid hand (all weight on the wrist) would move its vertices with the wrist transform.
    assert full.vertices.shape == (4, standin_hand_model().num_vertices, 3)


def test_pca_input_matches_axis_angle():
    model = standin_hand_model()
    layer = HandLayer(model, dtype=torch.float64)
    coeffs = torch.randn(3, 3 + 12, dtype=torch.float64)
    full = layer.pca_to_pose(coeffs)
    expected = np.concatenate(
        [coeffs[:, :3].numpy(), model.hands_mean + coeffs[:, 3:].numpy() @ model.hands_components[:12]], 1
    )
    assert np.allclose(full.numpy(), expected)
    assert torch.allclose(layer(pca=coeffs).vertices, layer(full).vertices)


def test_gradients_flow_and_gradcheck():
    layer = HandLayer(standin_hand_model())
    pose = (torch.randn(2, 48) * 0.3).requires_grad_()
    shape = torch.randn(2, 10).requires_grad_()
    trans = torch.randn(2, 3).requires_grad_()
    out = layer(pose, shape, trans)
    (out.vertices.sum() + out.keypoints.pow(2).sum()).backward()
    for name, t in (("pose", pose), ("shape", shape), ("trans", trans)):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name

    small = HandLayer(tiny_model(v=20), dtype=torch.float64)
    inputs = (
        (torch.randn(2, 48, dtype=torch.float64) * 0.5).requires_grad_(),
        torch.randn(2, 10, dtype=torch.float64).requires_grad_(),
        torch.randn(2, 3, dtype=torch.float64).requires_grad_(),
    )

    def f(p, s, t):
        o = small(p, s, t)
        return o.vertices, o.keypoints

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6)
    # Zero pose is a removable singularity of Rodrigues: the gradient must still be finite there.
    zero = torch.zeros(1, 48, dtype=torch.float64, requires_grad=True)
    small(zero).vertices.sum().backward()
    assert torch.isfinite(zero.grad).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_layer_runs_on_gpu():
    layer = HandLayer(standin_hand_model()).cuda()
    pose = torch.randn(8, 48) * 0.3
    out_gpu = layer(pose.cuda(), torch.zeros(8, 10).cuda(), torch.zeros(8, 3).cuda())
    out_cpu = HandLayer(standin_hand_model())(pose)
    assert torch.allclose(out_gpu.vertices.cpu(), out_cpu.vertices, atol=1e-5)


def test_bad_input_shapes_raise():
    layer = HandLayer(standin_hand_model())
    with pytest.raises(HandModelError, match=r"\[B, 48\]"):
        layer(torch.zeros(2, 45))
    with pytest.raises(HandModelError, match="shape must be"):
        layer(torch.zeros(2, 48), torch.zeros(2, 9))
    with pytest.raises(HandModelError, match="exactly one"):
        layer()


def test_left_hand_limits_mirror_the_right():
    from scipy.spatial.transform import Rotation

    from contactart_data.hand.limits import JOINT_LIMITS, joint_limits

    left = joint_limits("left")
    rng = np.random.default_rng(0)
    mirror = np.diag([-1.0, 1.0, 1.0])
    for j in range(1, 16):
        e = rng.uniform(JOINT_LIMITS[j, :, 0], JOINT_LIMITS[j, :, 1])
        r = Rotation.from_euler("XYZ", e).as_matrix()
        e_left = Rotation.from_matrix(mirror @ r @ mirror).as_euler("XYZ")
        assert np.all(e_left >= left[j, :, 0] - 1e-9) and np.all(e_left <= left[j, :, 1] + 1e-9), j
