"""How diverse the training contacts are (issue 16): a contact prior learned from near-identical grasps is
trivial, so these figures sit beside the hand results.

Per category, over the frames with at least one contact point (`data.true_contacts`: within `radius` of the
hand surface, among the valid points):

- **where**: per (episode, slot), the centroid of the slot's contact points in the part's NOCS (the unit-box
  frame of that part, so instances of different size compare), averaged over the episode's contact frames;
  `spread` is the RMS distance of the episodes' centroids from their mean, per slot, in NOCS units (a NOCS box
  spans 1 along its longest side); `box_share` the spread over the RMS distance of uniformly random points in
  the slot's mean NOCS box from its centre (1 = contacts as scattered as the whole part, 0 = one spot);
- **hands**: the variety of hand poses at contact: the standard deviation over the episodes (each episode's
  mean over its contact frames) of the 45 finger angles (degrees, mean over angles), and of the wrist position
  in the contacted part's NOCS (NOCS units);
- **counts**: episodes, contact frames, and the contact points per contact frame.

Shapes: S samples, N points, P slots.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from contactart_data.conventions.slots import SEG_FIRST_PART
from contactart_data.model.data import Samples, true_contacts
from contactart_data.model.hand_refine import pose_to_euler


def contact_diversity(samples: Samples, radius: float | None = 0.02) -> dict[str, Any]:
    """The figures of the module docstring for one category's samples, contacts by `true_contacts(radius)`."""
    t = samples.tensors
    contact = true_contacts(t, radius).numpy()
    seg = t["seg_slot"].numpy() - SEG_FIRST_PART
    nocs = t["nocs"].double().numpy()
    episodes = np.array(samples.ids["episode_id"])
    frames = contact.any(-1)
    slots = samples.dataset["slots"]
    where: dict[str, Any] = {}
    per_episode_slot: dict[tuple[str, int], list[np.ndarray]] = {}
    wrist_nocs: dict[str, list[np.ndarray]] = {}
    # wrist (keypoint 0) in the NOCS of the slot holding most of the frame's contacts: p = s R n + T
    rot, scale, trans = (t[k].double().numpy() for k in ("part_rot", "part_nocs_scale", "part_nocs_trans"))
    wrist = t["hand_joints"][:, 0].double().numpy()
    for i in np.nonzero(frames)[0]:
        on = contact[i] & (seg[i] >= 0)
        if not on.any():
            continue
        counts = np.bincount(seg[i][on], minlength=len(slots))
        for k in np.nonzero(counts)[0]:
            per_episode_slot.setdefault((episodes[i], int(k)), []).append(nocs[i][on & (seg[i] == k)].mean(0))
        k = int(counts.argmax())
        w = rot[i, k].T @ (wrist[i] - trans[i, k]) / max(scale[i, k], 1e-9)
        wrist_nocs.setdefault(episodes[i], []).append(w)
    mean_box = _mean_box_extents(samples)
    for k, name in enumerate(slots):
        cents = np.array([np.mean(v, 0) for (e, kk), v in per_episode_slot.items() if kk == k])
        if len(cents) == 0:
            where[name] = {"episodes": 0, "spread": None, "box_share": None}
            continue
        spread = float(np.sqrt(((cents - cents.mean(0)) ** 2).sum(-1).mean()))
        uniform = float(np.sqrt((mean_box[k] ** 2).sum() / 12.0))        # RMS of U(box) about its centre
        where[name] = {"episodes": len(cents), "spread": spread,
                       "box_share": spread / uniform if uniform > 0 else None}
    # finger angles at contact, per episode
    _, euler = pose_to_euler(t["hand_pose"].double().numpy())
    eps = sorted({episodes[i] for i in np.nonzero(frames)[0]})
    ep_euler = np.array([euler[frames & (episodes == e)].mean(0).ravel() for e in eps]) if eps else np.zeros((0, 45))
    ep_wrist = np.array([np.mean(wrist_nocs[e], 0) for e in eps if e in wrist_nocs])
    return {
        "category": samples.category,
        "episodes": len(set(episodes.tolist())),
        "contact_episodes": len(eps),
        "frames": int(len(samples)),
        "contact_frames": int(frames.sum()),
        "contact_points_per_frame": float(contact[frames].sum(-1).mean()) if frames.any() else 0.0,
        "where": where,
        "finger_std_deg": float(np.degrees(ep_euler.std(0)).mean()) if len(ep_euler) > 1 else None,
        "wrist_spread_nocs": (float(np.sqrt(((ep_wrist - ep_wrist.mean(0)) ** 2).sum(-1).mean()))
                              if len(ep_wrist) > 1 else None),
    }


def _mean_box_extents(samples: Samples) -> np.ndarray:
    """(P, 3): the mean NOCS box extents of each slot over the instances that have it."""
    boxes = samples.tensors["nocs_box"].double().numpy()              # (S, P, 8, 3)
    valid = samples.tensors["slot_valid"].numpy()
    ext = boxes.max(2) - boxes.min(2)
    out = np.zeros(ext.shape[1:])
    for k in range(ext.shape[1]):
        if valid[:, k].any():
            out[k] = ext[valid[:, k], k].mean(0)
    return out


def diversity_markdown(rows: list[dict[str, Any]]) -> str:
    """A table of `contact_diversity` results, one row per (category, slot)."""
    lines = ["| category | slot | episodes with contact on it | spread (NOCS) | share of a uniform spread | "
             "contact frames | points per contact frame | finger-angle std (deg) | wrist spread (NOCS) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        first = True
        for slot, w in r["where"].items():
            f = (lambda x, d=3: "-" if x is None else f"{x:.{d}f}")  # noqa: E731
            lines.append(
                f"| {r['category'] if first else ''} | {slot} | {w['episodes']} of {r['episodes']} | {f(w['spread'])} "
                f"| {f(w['box_share'], 2)} | "
                + (f"{r['contact_frames']} of {r['frames']} | {r['contact_points_per_frame']:.1f} | "
                   f"{f(r['finger_std_deg'], 1)} | {f(r['wrist_spread_nocs'])} |" if first else "| | | |"))
            first = False
    return "\n".join(lines) + "\n"


__all__ = ["contact_diversity", "diversity_markdown"]
