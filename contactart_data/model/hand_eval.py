"""The hand evaluation of the paper's Table 4: an initial hand, then refined towards contact points.

Columns per initial-hand setting (`hand.inits`): `init` (no refinement), `closest` (C = the object points
nearest to the initial hand), `predicted` (C = this checkpoint's predicted contact map: the diffusion prior,
or the Affine or Regression baseline, whichever `contact.head` it was trained with) and `gt_contacts` (C = the
true contact points: what refinement could reach with a perfect contact map). Metrics per frame in mm, camera
frame: MPJPE (21 keypoints), MPVPE (all vertices), PA-MPJPE; reported as means over `contact` frames (at least
one true contact point among the cloud's valid points, the frames where a contact prior has something to say)
and over `all` frames, in both cases only frames with an initial hand (the MediaPipe setting has none where
MediaPipe finds no hand: its `detection_rate` is reported beside).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from contactart_data.conventions.slots import SEG_FIRST_PART
from contactart_data.hand.layer import HandLayer
from contactart_data.hand.resolve import load_hand_model_for
from contactart_data.model.config import ModelConfig
from contactart_data.model.data import Samples, true_contacts, valid_points
from contactart_data.model.hand_refine import (
    calibrate_noise,
    closest_points,
    hand_errors,
    noisy_hands,
    pose_hands,
    refine_hands,
)

HAND_METRICS = ("MPJPE", "MPVPE", "PA-MPJPE")


def _points_where(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """points (B, N, 3) and mask (B, N) -> the masked points packed to the front (B, K, 3) and their mask (B, K),
    K the largest count in the batch."""
    k = max(int(mask.sum(-1).max()), 1)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :k]
    return points.gather(1, order[..., None].expand(-1, -1, 3)), mask.gather(1, order)


def evaluate_hands(samples: Samples, config: ModelConfig, seg: torch.Tensor,
                   contact_map: torch.Tensor | None, batch_size: int = 64) -> dict[str, Any]:
    """Hand errors of every column and initial-hand setting on the samples of one category. seg (S, N): the
    estimator's segmentation (the Closest baseline's object points); contact_map (S, N) in [0, 1] or None
    (no contact head: the `predicted` column is left out)."""
    hc = config.hand
    layer = HandLayer(load_hand_model_for(samples.dataset["hand_model"]), dtype=torch.float32)
    t = samples.tensors
    valid = valid_points(t)
    true_c = true_contacts(t, config.contact.radius)
    contact_frames = true_c.any(-1).numpy()
    keys = list(zip(samples.ids["episode_id"], samples.ids["view"], samples.ids["frame"], strict=True))
    gt_pose, gt_shape, gt_trans = (t[k].double().numpy() for k in ("hand_pose", "hand_shape", "hand_trans"))
    out: dict[str, Any] = {"frames": len(samples), "contact_frames": int(contact_frames.sum()), "settings": {}}
    for init in hc.inits:
        started = time.time()
        extra: dict[str, Any] = {}
        if init == "noisy_gt":
            # calibrated on the frames the table reports (those with contacts), so its Init column reads
            # init_mpjpe
            cal = np.nonzero(contact_frames)[0] if contact_frames.any() else np.arange(len(samples))
            scale = calibrate_noise(layer, gt_pose[cal], gt_shape[cal], gt_trans[cal], [keys[i] for i in cal], hc)
            p0, t0 = noisy_hands(gt_pose, gt_trans, keys, hc, scale, layer.model.side)
            shape0 = t["hand_shape"]
            detected = np.ones(len(samples), dtype=bool)
            extra["noise_scale"] = scale
        else:
            from contactart_data.model.hand_init import mediapipe_hands

            mp = mediapipe_hands(samples.dataset["path"], samples, layer.model, hc.mediapipe_depth,
                                 hc.mediapipe_confidence)
            p0, t0, detected = mp["pose"], mp["trans"], mp["detected"]
            shape0 = torch.from_numpy(mp["shape"]).float()
            extra["detection_rate"] = float(detected.mean())
            extra["detection_rate_contact"] = float(detected[contact_frames].mean()) if contact_frames.any() else None
            extra["seconds_per_frame_detect_fit"] = mp["seconds_per_frame"]
        pose0, trans0 = torch.from_numpy(p0).float(), torch.from_numpy(t0).float()
        reported = contact_frames & detected
        columns: dict[str, dict[str, np.ndarray]] = {}
        seconds: dict[str, float] = {}
        sets = ["init", "closest"] + (["predicted"] if contact_map is not None else []) + ["gt_contacts"]
        for col in sets:
            clock = time.time()
            poses, transes = [], []
            for s in range(0, len(samples), batch_size):
                sl = slice(s, s + batch_size)
                pts = t["points"][sl]
                if col == "init":
                    poses.append(pose0[sl])
                    transes.append(trans0[sl])
                    continue
                is_obj = (seg[sl] >= SEG_FIRST_PART) & valid[sl]          # the estimator's object points
                if col == "closest":
                    verts = pose_hands(layer, pose0[sl], shape0[sl], trans0[sl])[0]
                    c, m = closest_points(verts.detach(), pts, is_obj, hc.closest_k)
                else:
                    chosen = (contact_map[sl] > config.contact.threshold if col == "predicted" else true_c[sl])
                    c, m = _points_where(pts, chosen & valid[sl])
                m = m & torch.from_numpy(detected[sl])[:, None]          # no initial hand: nothing to refine
                free = free_m = None
                if hc.w_free > 0:
                    # the object points (the estimator's segmentation) outside this column's C stay hand.margin
                    # from the hand; Closest's C are some of those points, matched exactly
                    in_c = (pts[:, :, None, :] == c[:, None, :, :]).all(-1).any(-1) if col == "closest" else chosen
                    free, free_m = _points_where(pts, is_obj & ~in_c)
                p, tr = refine_hands(layer, pose0[sl], shape0[sl], trans0[sl], c, m, hc, free, free_m)
                poses.append(p)
                transes.append(tr)
            pose, trans = torch.cat(poses), torch.cat(transes)
            errs = hand_errors(layer, pose, trans, shape0, t["hand_pose"], t["hand_trans"], t["hand_shape"])
            columns[col] = errs
            seconds[col] = (time.time() - clock) / max(len(samples), 1)
        out["settings"][init] = {
            **extra,
            "frames": int(reported.sum()),
            "columns": {col: {"contact": {k: float(v[reported].mean()) if reported.any() else None
                                          for k, v in errs.items()},
                              "all": {k: float(v[detected].mean()) if detected.any() else None
                                      for k, v in errs.items()},
                              "seconds_per_frame": seconds[col]}
                        for col, errs in columns.items()},
            "per_frame": {col: {k: [round(float(x), 3) if d else None for x, d in zip(v, detected, strict=True)]
                                for k, v in errs.items()} for col, errs in columns.items()},
            "seconds": round(time.time() - started, 1),
        }
    return out


__all__ = ["HAND_METRICS", "evaluate_hands"]
