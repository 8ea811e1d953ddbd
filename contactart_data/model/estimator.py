"""The category-level part-pose estimator of the paper's Sec 4.1 and its ANCSH-style baseline.

A PointNet++ backbone feeds three MLP heads: per-point segmentation over (background, hand, slot 0..P-1),
per-point part NOCS (one 3-vector per slot; the point's slot picks it, as NOCS and ANCSH do), and, for
method `contactart`, a 6D rotation per slot from the global feature. Pose: R from the 6D head, then s and T in
closed form (Umeyama with R fixed) from the points weighted by the predicted probability of the slot, which
keeps the posed boxes differentiable. Method `ancsh` has no rotation head: R, s and T come from RANSAC-Umeyama
between the predicted NOCS and the points of the predicted part.

Shapes: B batch, N points, P slots.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from contactart_data.conventions.slots import SEG_FIRST_PART, SEG_HAND
from contactart_data.model.config import ContactConfig, LossConfig, ModelConfig, NetConfig, PoseConfig
from contactart_data.model.contact import ContactHead
from contactart_data.model.geometry import (
    box_from_extents,
    gated_nocs_rotation,
    posed_boxes,
    ransac_scale_translation,
    ransac_umeyama,
    robust_scale_translation,
    rot6d_to_matrix,
    scale_translation,
)
from contactart_data.model.pointnet2 import PointNet2

# m: contact.hand_feature's range. The 2 cm contact map lies well inside it; beyond 10 cm a point is "far".
HAND_REACH = 0.1


def _head(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, hidden, 1, bias=False), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True),
                         nn.Conv1d(hidden, c_out, 1))


class PartPoseNet(nn.Module):
    """points (B, N, 3) in the camera frame (m) -> seg_logits (B, N, 2 + P), nocs (B, N, P, 3), with a
    rotation head rot6d (B, P, 6), and with a contact head point_feat (B, N, C) for it. The input is centred on its centroid (translation-free features)."""

    def __init__(self, num_slots: int, net: NetConfig, rotation_head: bool = True,
                 contact: ContactConfig | None = None):
        super().__init__()
        self.num_slots = num_slots
        self.backbone = PointNet2([(n, r, k, tuple(m)) for n, r, k, m in net.sa], [tuple(m) for m in net.fp])
        c = self.backbone.point_channels
        self.seg_head = _head(c, net.head_hidden, SEG_FIRST_PART + num_slots)
        self.nocs_head = _head(c, net.head_hidden, 3 * num_slots)
        self.rot_head = (nn.Sequential(nn.Linear(self.backbone.global_channels, net.rot_hidden),
                                       nn.BatchNorm1d(net.rot_hidden), nn.ReLU(inplace=True),
                                       nn.Linear(net.rot_hidden, 6 * num_slots))
                         if rotation_head else None)
        # The contact prior (paper Sec 4.3) on the per-point features: its loss reaches the backbone (Eq 8).
        self.contact = (ContactHead(c + int(contact.hand_feature), contact)
                        if contact is not None and contact.head != "none" else None)

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        x = points - points.mean(1, keepdim=True)
        feats, glob = self.backbone(x)
        f = feats.transpose(1, 2)
        b, n = points.shape[:2]
        out = {"seg_logits": self.seg_head(f).transpose(1, 2),
               "nocs": self.nocs_head(f).transpose(1, 2).reshape(b, n, self.num_slots, 3)}
        if self.rot_head is not None:
            out["rot6d"] = self.rot_head(glob).reshape(b, self.num_slots, 6)
        if self.contact is not None:
            if self.contact.config.hand_feature:
                feats = torch.cat([feats, hand_proximity(points, out["seg_logits"].detach())[..., None]], -1)
            out["point_feat"] = feats                                  # (B, N, C): the contact head's condition
        return out


def hand_distance(points: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
    """(B, N) m: each point's distance to the nearest point of its cloud marked in `hand` (B, N) bool (inf where
    none is). points (B, N, 3) m; memory B x N x N floats."""
    return torch.cdist(points.float(), points.float()).masked_fill(~hand[:, None, :], float("inf")).amin(-1)


def hand_proximity(points: torch.Tensor, seg_logits: torch.Tensor, reach: float = HAND_REACH) -> torch.Tensor:
    """(B, N) in [0, 1]: each point's distance to the nearest point the segmentation calls hand, over `reach` m
    and clipped to 1 (1 also where no point is hand). points (B, N, 3) m, seg_logits (B, N, 2 + P)."""
    d = hand_distance(points, seg_logits.argmax(-1) == SEG_HAND)
    return (d / reach).clamp(max=1.0).to(points.dtype)


def build_net(config: ModelConfig, num_slots: int) -> PartPoseNet:
    return PartPoseNet(num_slots, config.net, rotation_head=config.method == "contactart", contact=config.contact)


def pose_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], weights: LossConfig
              ) -> tuple[torch.Tensor, dict[str, float]]:
    """The paper's Eq 1, with means where it writes sums (the weights absorb the constant):
    lambda_seg CE(seg) + lambda_rot |r - r*|_2 over the instance's slots + lambda_nocs |n - n*|_2 over object
    points (seg_slot >= 2: the hand is label 1 here, not background, model-spec §1.5)."""
    seg = batch["seg_slot"]
    logits = out["seg_logits"].reshape(-1, out["seg_logits"].shape[-1])
    class_weight = None
    if weights.seg_hand != 1.0:   # hand points weigh seg_hand in the (weighted-mean) CE; 1 = the paper's plain CE
        class_weight = torch.ones(logits.shape[-1], dtype=logits.dtype, device=logits.device)
        class_weight[SEG_HAND] = weights.seg_hand
    l_seg = nn.functional.cross_entropy(logits, seg.reshape(-1), weight=class_weight)
    obj = seg >= SEG_FIRST_PART
    slot = (seg - SEG_FIRST_PART).clamp_min(0)
    nocs = out["nocs"].gather(2, slot[..., None, None].expand(-1, -1, 1, 3)).squeeze(2)   # (B, N, 3)
    err = (nocs - batch["nocs"]).norm(dim=-1)
    l_nocs = (err * obj).sum() / obj.sum().clamp_min(1)
    total = weights.seg * l_seg + weights.nocs * l_nocs
    parts = {"seg": float(l_seg.detach()), "nocs": float(l_nocs.detach())}
    if "rot6d" in out:
        valid = batch["slot_valid"]
        r_err = (out["rot6d"] - batch["part_rot6d"]).norm(dim=-1)
        l_rot = (r_err * valid).sum() / valid.sum().clamp_min(1)
        total = total + weights.rot * l_rot
        parts["rot"] = float(l_rot.detach())
    parts["total"] = float(total.detach())
    return total, parts


def slot_nocs(nocs: torch.Tensor) -> torch.Tensor:
    """(B, N, P, 3) -> (B, P, N, 3)."""
    return nocs.permute(0, 2, 1, 3)


def recover_poses(points: torch.Tensor, nocs: torch.Tensor, weights: torch.Tensor, rot: torch.Tensor,
                  canon_box: torch.Tensor, pose: PoseConfig | None = None,
                  generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Poses and boxes with R given: points (B, N, 3), nocs (B, P, N, 3), weights (B, P, N), rot (B, P, 3, 3),
    canon_box (B, P, 8, 3) in NOCS -> rot, scale (B, P), trans (B, P, 3), boxes (B, P, 8, 3), center (B, P, 3).
    s and T by `pose.recovery` (None: the plain differentiable fit). The oracle row and the estimator both go
    through here."""
    if pose is None or pose.recovery == "plain":
        s, t = scale_translation(points, nocs, weights, rot)
    elif pose.recovery == "trimmed":
        s, t = robust_scale_translation(points, nocs, weights, rot, iters=pose.robust_iters)
    else:
        s, t = ransac_scale_translation(points, nocs, weights, rot, pose.recovery_hypotheses,
                                        pose.recovery_threshold, generator)
    boxes = posed_boxes(canon_box, rot, s, t)
    return {"rot": rot, "scale": s, "trans": t, "boxes": boxes, "center": boxes.mean(-2)}


def slot_members(seg_slot: torch.Tensor, num_slots: int, n_valid: torch.Tensor | None = None) -> torch.Tensor:
    """(B, P, N) bool: point n is labelled slot k (`seg_slot` (B, N) in the loaders' labels: 0 background,
    1 hand, 2 + k slot k), counting only the first `n_valid` points when given (the rest repeat them)."""
    slots = torch.arange(num_slots, device=seg_slot.device)[None, :, None]
    member = (seg_slot - SEG_FIRST_PART).unsqueeze(1) == slots
    if n_valid is not None:
        member = member & (torch.arange(seg_slot.shape[1], device=seg_slot.device)[None, None]
                           < n_valid[:, None, None])
    return member


def canonical_boxes(out: dict[str, torch.Tensor], mean_box: torch.Tensor, pose: PoseConfig) -> torch.Tensor:
    """(B, P, 8, 3) NOCS boxes: the category's mean box, or the min/max of the predicted NOCS of the points
    segmented as the part (the mean box where a part has fewer than 8 such points)."""
    b, n, p, _ = out["nocs"].shape
    mean = mean_box.to(out["nocs"]).expand(b, -1, -1, -1)
    if pose.box == "category_mean":
        return mean
    nocs = slot_nocs(out["nocs"])                                          # (B, P, N, 3)
    member = slot_members(out["seg_logits"].argmax(-1), p)
    big = torch.finfo(nocs.dtype).max
    lo = torch.where(member[..., None], nocs, big).amin(2)
    hi = torch.where(member[..., None], nocs, -big).amax(2)
    box = box_from_extents((hi - lo).clamp_min(0), (hi + lo) / 2)
    enough = (member.sum(-1) >= 8)[..., None, None]
    return torch.where(enough, box, mean)


def part_probabilities(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, P, N): each point's predicted probability of each part slot, the softmax over all classes with the
    background and hand columns dropped (so a point the network calls hand weighs little in every part's fit)."""
    return out["seg_logits"].softmax(-1)[..., SEG_FIRST_PART:].transpose(1, 2)


@torch.no_grad()
def predict(net: PartPoseNet, points: torch.Tensor, mean_box: torch.Tensor, config: ModelConfig,
            out: dict[str, torch.Tensor] | None = None, generator: torch.Generator | None = None
            ) -> dict[str, torch.Tensor]:
    """Part poses and boxes of a batch of clouds (B, N, 3) -> the keys of `recover_poses` plus `seg` (B, N).
    The network runs on its own device; the pose recovery (seeded RANSAC included) on the CPU."""
    if out is None:
        device = next(net.parameters()).device
        out = net(points.to(device))
    out = {k: v.cpu() for k, v in out.items()}
    points = points.cpu()
    prob = part_probabilities(out)
    nocs = slot_nocs(out["nocs"])
    canon = canonical_boxes(out, mean_box, config.pose)
    if config.method == "contactart":
        rot = rot6d_to_matrix(out["rot6d"])
        if config.pose.rotation == "nocs_gated":
            rot = gated_nocs_rotation(points, nocs, prob, rot, config.pose.rotation_gate, config.pose.rotation_iters)
        res = recover_poses(points, nocs, prob, rot, canon, config.pose, generator)
    else:
        res = _ransac_poses(points, nocs, out["seg_logits"].argmax(-1) - SEG_FIRST_PART, canon, config.pose,
                            generator)
    res["seg"] = out["seg_logits"].argmax(-1)
    return res


def _ransac_poses(points: torch.Tensor, nocs: torch.Tensor, label: torch.Tensor, canon: torch.Tensor,
                  pose: PoseConfig, generator: torch.Generator | None) -> dict[str, torch.Tensor]:
    b, p = nocs.shape[:2]
    rot = torch.eye(3, dtype=points.dtype).repeat(b, p, 1, 1)
    s = points.new_zeros(b, p)
    t = points.mean(1, keepdim=True).repeat(1, p, 1)
    for i in range(b):
        for k in range(p):
            m = label[i] == k
            if int(m.sum()) == 0:
                continue
            r_, s_, t_, _ = ransac_umeyama(nocs[i, k][m].double(), points[i][m].double(), pose.ransac_hypotheses,
                                           pose.ransac_threshold, generator)
            rot[i, k], s[i, k], t[i, k] = r_.to(rot), s_.to(s), t_.to(t)
    boxes = posed_boxes(canon, rot, s, t)
    return {"rot": rot, "scale": s, "trans": t, "boxes": boxes, "center": boxes.mean(-2)}


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


__all__: list[Any] = ["PartPoseNet", "build_net", "canonical_boxes", "count_parameters", "part_probabilities",
                      "pose_loss", "predict", "recover_poses"]


def predicted_visible(out: dict[str, torch.Tensor], n_valid: torch.Tensor | None = None,
                      min_points: int = 10) -> torch.Tensor:
    """(B, P) bool: slot k holds >= min_points of the points segmented by the network (no ground truth)."""
    return slot_members(out["seg_logits"].argmax(-1), out["nocs"].shape[2], n_valid).sum(-1) >= min_points


def differentiable_boxes(out: dict[str, torch.Tensor], points: torch.Tensor, mean_box: torch.Tensor
                         ) -> torch.Tensor:
    """(B, P, 8, 3) boxes from the network's outputs, differentiable in all of them: R from the 6D head, s and T
    from the plain probability-weighted fit, the category-mean NOCS box (what D judges in training and TTA)."""
    prob = part_probabilities(out)
    rot = rot6d_to_matrix(out["rot6d"])
    s, t = scale_translation(points, slot_nocs(out["nocs"]), prob, rot)
    canon = mean_box.to(points).expand(points.shape[0], -1, -1, -1)
    return posed_boxes(canon, rot, s, t)
