"""The differentiable hand layer: MANO's body-model math in one file (read it like smplx's lbs.py).

    v_shaped = v_template + shapedirs . shape                         (shape blendshapes)
    J        = J_regressor @ v_shaped                                 (rest joints, [16, 3])
    R_j      = Rodrigues(pose[3j:3j+3])                               (16 local rotations)
    v_posed  = v_shaped + posedirs . vec(R_1..R_15 - I)               (pose-corrective blendshapes, 135 features)
    G_j      = G_parent(j) . [R_j | J_j - J_parent(j)]                (forward kinematics along the kintree)
    A_j      = G_j . [I | -J_j]                                       (rest-to-posed transform of joint j)
    v        = sum_j weights[:, j] A_j v_posed + trans                (linear blend skinning)
    joints   = G_j[:3, 3] + trans;  keypoints = reorder(joints ++ v[tip_ids])

The full pose is absolute axis-angle (48 values, the first 3 the global rotation about the wrist joint); the
PCA input adds MANO's hands_mean to coeffs @ hands_components[:k], as manopth does with flat_hand_mean=False.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from contactart_data.conventions.keypoints import KEYPOINT_FROM_JOINTS_AND_TIPS, NUM_JOINTS
from contactart_data.errors import HandModelError
from contactart_data.hand.model import NUM_BETAS, HandModel
from contactart_data.hand.resolve import load_hand_model
from contactart_data.hand.rotations import axis_angle_to_matrix


@dataclass
class HandOutput:
    """Layer outputs, all in metres in the world frame: vertices is None when not requested."""

    vertices: torch.Tensor | None  # [B, V, 3]
    joints: torch.Tensor  # [B, 16, 3], MANO joint order
    keypoints: torch.Tensor  # [B, 21, 3], conventions.keypoints order
    transforms: torch.Tensor  # [B, 16, 4, 4]: joint frames (rotation = chain rotation, origin = posed joint)


class HandLayer(torch.nn.Module):
    """MANO-compatible hand layer: (pose, shape, trans) -> vertices, joints, 21 keypoints; batched, CPU/GPU, f32/f64."""

    def __init__(self, model: HandModel | None = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.model = model if model is not None else load_hand_model()
        m = self.model
        parents = m.kintree_table[0].astype(np.int64).copy()
        parents[0] = -1
        self.parents = [int(p) for p in parents]
        # Joints grouped by depth in the tree: FK then runs one batched step per level (3 for MANO's tree).
        # This needs each level's parents to be the previous level in order (or all the root), as in MANO.
        depth = [0] * len(self.parents)
        for j in range(1, len(self.parents)):
            depth[j] = depth[self.parents[j]] + 1
        levels = [[j for j in range(len(depth)) if depth[j] == d] for d in range(max(depth) + 1)]
        for d in range(1, len(levels)):
            parents_d = [self.parents[j] for j in levels[d]]
            if parents_d != levels[d - 1] and set(parents_d) != {0}:
                raise HandModelError(f"kinematic tree level {d} is not a chain continuation: {parents_d}")
        flat = [j for level in levels for j in level]
        self._level_bounds, start = [], 1
        for level in levels[1:]:
            self._level_bounds.append((start, start + len(level)))
            start += len(level)
        self.register_buffer("level_order", torch.tensor(flat), persistent=False)
        self.register_buffer(
            "level_parent", torch.tensor([flat.index(self.parents[j]) for j in flat[1:]]), persistent=False
        )
        self.register_buffer(
            "level_inverse", torch.tensor([flat.index(j) for j in range(len(flat))]), persistent=False
        )

        def buf(name: str, arr: np.ndarray) -> None:
            self.register_buffer(name, torch.tensor(np.array(arr), dtype=dtype), persistent=False)

        v = m.num_vertices
        buf("v_template", m.v_template)
        buf("shapedirs", m.shapedirs)
        # [135, V*3] so that pose features [B,135] @ posedirs gives offsets, as smplx stores it.
        buf("posedirs", m.posedirs.reshape(v * 3, -1).T)
        buf("J_regressor", m.J_regressor)
        buf("weights", m.weights)
        buf("hands_components", m.hands_components)
        buf("hands_mean", m.hands_mean)
        # Precomputed for the keypoint-only path: rest joints and their shape directions.
        buf("J_template", m.J_regressor @ m.v_template)
        buf("J_shapedirs", np.einsum("jv,vkl->jkl", m.J_regressor, m.shapedirs))
        tips = np.asarray(m.tip_ids)
        buf("tip_template", m.v_template[tips])
        buf("tip_shapedirs", m.shapedirs[tips])
        buf("tip_posedirs", m.posedirs[tips].reshape(len(tips) * 3, -1).T)
        buf("tip_weights", m.weights[tips])
        self.register_buffer("tip_ids", torch.tensor(np.array(m.tip_ids), dtype=torch.long), persistent=False)
        self.register_buffer("faces", torch.tensor(np.array(m.f), dtype=torch.long), persistent=False)
        self.register_buffer(
            "kp_order", torch.as_tensor(KEYPOINT_FROM_JOINTS_AND_TIPS, dtype=torch.long), persistent=False
        )

    def pca_to_pose(self, pca: torch.Tensor) -> torch.Tensor:
        """[B, 3+k] (global rotation + k PCA coefficients) -> full axis-angle pose [B, 48]."""
        k = pca.shape[-1] - 3
        if pca.ndim != 2 or not 0 <= k <= 45:
            raise HandModelError(f"PCA pose must be [B, 3+k] with k <= 45, got {tuple(pca.shape)}")
        fingers = self.hands_mean + pca[:, 3:] @ self.hands_components[:k]
        return torch.cat([pca[:, :3], fingers], dim=1)

    def forward(
        self,
        pose: torch.Tensor | None = None,
        shape: torch.Tensor | None = None,
        trans: torch.Tensor | None = None,
        *,
        pca: torch.Tensor | None = None,
        rotmats: torch.Tensor | None = None,
        return_vertices: bool = True,
    ) -> HandOutput:
        """Pose the hand: give exactly one of pose [B,48] axis-angle, pca [B,3+k] or rotmats [B,16,3,3]; shape
        [B,10], or [1,10] for one hand shape across the batch."""
        if sum(x is not None for x in (pose, pca, rotmats)) != 1:
            raise HandModelError("give exactly one of pose, pca or rotmats")
        if pca is not None:
            pose = self.pca_to_pose(pca)
        if pose is not None:
            if pose.ndim != 2 or pose.shape[1] != 3 * NUM_JOINTS:
                raise HandModelError(f"pose must be [B, 48] axis-angle, got {tuple(pose.shape)}")
            rotmats = axis_angle_to_matrix(pose.reshape(-1, NUM_JOINTS, 3))
        if rotmats.ndim != 4 or rotmats.shape[1:] != (NUM_JOINTS, 3, 3):
            raise HandModelError(f"rotmats must be [B, 16, 3, 3], got {tuple(rotmats.shape)}")
        batch, dtype, device = rotmats.shape[0], rotmats.dtype, rotmats.device
        if shape is None:
            shape = torch.zeros(batch, NUM_BETAS, dtype=dtype, device=device)
        if trans is None:
            trans = torch.zeros(batch, 3, dtype=dtype, device=device)
        if shape.shape not in ((batch, NUM_BETAS), (1, NUM_BETAS)) or trans.shape != (batch, 3):
            raise HandModelError(
                f"shape must be [B, 10] or [1, 10] and trans [B, 3] with B={batch}, got {tuple(shape.shape)}, "
                f"{tuple(trans.shape)}"
            )

        # 1. Shape blendshapes and rest joints. The keypoint-only path shapes just the joints and 5 tip vertices.
        if return_vertices:
            v_shaped = self.v_template + torch.einsum("bl,vkl->bvk", shape, self.shapedirs)
            joints_rest = torch.einsum("jv,bvk->bjk", self.J_regressor, v_shaped)
            posedirs, weights = self.posedirs, self.weights
        else:
            v_shaped = self.tip_template + torch.einsum("bl,vkl->bvk", shape, self.tip_shapedirs)
            joints_rest = self.J_template + torch.einsum("bl,jkl->bjk", shape, self.J_shapedirs)
            posedirs, weights = self.tip_posedirs, self.tip_weights
        # One shape [1, 10] for the whole batch is shaped once and broadcast: each frame then gets bit for bit
        # what a batch of one gives (a [B, 10] einsum rounds differently from a [1, 10] one; test_hand_sim.py).
        v_shaped, joints_rest = v_shaped.expand(batch, -1, -1), joints_rest.expand(batch, -1, -1)

        # 2. Pose-corrective blendshapes from the 15 non-root rotations.
        eye = torch.eye(3, dtype=dtype, device=device)
        pose_feature = (rotmats[:, 1:] - eye).reshape(batch, -1)
        v_posed = v_shaped + (pose_feature @ posedirs).reshape(batch, -1, 3)

        # 3. Forward kinematics along the kintree, one tree level at a time (3 batched steps for MANO's tree).
        rot_l, rest_l = rotmats[:, self.level_order], joints_rest[:, self.level_order]
        rel = rest_l[:, 1:] - rest_l[:, self.level_parent]
        rot_g, pos_g = [rot_l[:, :1]], [rest_l[:, :1]]
        for lo, hi in self._level_bounds:
            rp, tp = rot_g[-1], pos_g[-1]  # the previous level holds the parents, in order
            rot_g.append(rp @ rot_l[:, lo:hi])
            pos_g.append(tp + (rp @ rel[:, lo - 1 : hi - 1, :, None])[..., 0])
        rot_g = torch.cat(rot_g, dim=1)[:, self.level_inverse]  # back to joint order
        posed_joints = torch.cat(pos_g, dim=1)[:, self.level_inverse]

        # 4. Linear blend skinning with rest-to-posed transforms A_j = [G_R | G_t - G_R J_j].
        a_t = posed_joints - (rot_g @ joints_rest[..., None])[..., 0]
        blend_r = torch.einsum("vj,bjmn->bvmn", weights, rot_g)
        blend_t = torch.einsum("vj,bjm->bvm", weights, a_t)
        verts = (blend_r @ v_posed[..., None])[..., 0] + blend_t + trans[:, None]

        joints = posed_joints + trans[:, None]
        g = _rigid(rot_g, joints)
        tip_verts = verts[:, self.tip_ids] if return_vertices else verts
        keypoints = torch.cat([joints, tip_verts], dim=1)[:, self.kp_order]
        return HandOutput(
            vertices=verts if return_vertices else None, joints=joints, keypoints=keypoints, transforms=g
        )


def _rigid(rot: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] and [..., 3] -> homogeneous [..., 4, 4]."""
    top = torch.cat([rot, t[..., None]], dim=-1)
    bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype, device=rot.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


# id(model) -> (model, layer); holding the model keeps its id from being reused by another object.
_POSED_LAYERS: dict[int, tuple[HandModel, HandLayer]] = {}


def _posed_layer(model: HandModel) -> HandLayer:
    cached = _POSED_LAYERS.get(id(model))
    if cached is None or cached[0] is not model:
        cached = _POSED_LAYERS[id(model)] = (model, HandLayer(model, dtype=torch.float64))
    return cached[1]


def posed_vertices(model: HandModel, pose: np.ndarray, shape: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Hand mesh vertices [T, V, 3] (float64, metres) of MANO parameters pose [T,48], shape [10], trans [T,3].

    The one helper every stage uses to pose the recorded hand (render, labels, viewer)."""
    layer = _posed_layer(model)
    pose = np.asarray(pose, dtype=np.float64).reshape(-1, 48)
    shape = np.broadcast_to(np.asarray(shape, dtype=np.float64).reshape(-1, 10), (len(pose), 10)).copy()
    with torch.no_grad():
        out = layer(torch.as_tensor(pose), torch.as_tensor(shape),
                    torch.as_tensor(np.asarray(trans, dtype=np.float64).reshape(-1, 3)))
    return out.vertices.numpy()


# (id(model), shape bytes) -> (model, joints, keypoints); holding the model keeps its id from being reused.
_REST: dict[tuple[int, bytes], tuple[HandModel, np.ndarray, np.ndarray]] = {}


def rest_hand(model: HandModel, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joints [16, 3] and keypoints [21, 3] (float64, metres) of shape [10] at zero pose and zero translation.

    joints[0] is the rest wrist J0, the centre MANO's global rotation turns about: x = Rg (v - J0) + J0 + t.
    The one definition for the label stage, the loaders' transforms and the video operator (full-mesh float64
    path, as the label stage has always used; cached per model and shape)."""
    shape = np.asarray(shape, dtype=np.float64).reshape(10)
    key = (id(model), shape.tobytes())
    cached = _REST.get(key)
    if cached is None or cached[0] is not model:
        layer = _posed_layer(model)
        with torch.no_grad():
            out = layer(torch.zeros(1, 48, dtype=torch.float64), torch.as_tensor(shape[None].copy()))
        if len(_REST) > 4096:  # bounded: one entry per (model, shape) seen
            _REST.clear()
        cached = _REST[key] = (model, out.joints[0].numpy(), out.keypoints[0].numpy())
    return cached[1].copy(), cached[2].copy()


def rest_wrist(model: HandModel, shape: np.ndarray) -> np.ndarray:
    """The rest wrist J0 [3] (float64) of shape [10]: see `rest_hand`."""
    return rest_hand(model, shape)[0][0]
