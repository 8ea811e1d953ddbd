"""Where an estimator's rotation errors lie (issue 14's "say why"): per slot, the spread of R_err over the same
(frame, slot) pairs as `contactart eval` (`evaluate.evaluated_pairs`), the axis of the error rotation in the
part's own frame (NOCS axes: +x front, +z up, docs/conventions.md), and the first slot's R_err by the camera's
azimuth around the object (0 = seen from the front); then, for each slot hinged to the first, the error of its
rotation relative to the first slot split into the turn about the joint axis (the articulation: a layout prior
such as issue 15's D accepts any angle in the joint's range) and the turn off it (the swing, which breaks the
joint).

    .venv/bin/python tools/rotation_errors.py runs/RUN/laptop data/train5-laptop8 --at v1 [--split test]

The error rotation of a pair is R_true^T R_pred (the prediction seen from the true part frame); its axis says
which turn the network gets wrong: a mean |z| near 1 is a yaw about the part's up axis.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.conventions.slots import slot_names  # noqa: E402
from contactart_data.errors import ContactArtError  # noqa: E402
from contactart_data.model.checkpoint import CheckpointError, load_checkpoint  # noqa: E402
from contactart_data.model.data import load_samples  # noqa: E402
from contactart_data.model.estimator import predict  # noqa: E402
from contactart_data.model.evaluate import evaluated_pairs  # noqa: E402
from contactart_data.model.metrics import rotation_error_deg  # noqa: E402

AZIMUTH_BINS = ((0, 45), (45, 90), (90, 135), (135, 180.001))


def error_angles_axes(rot_pred: np.ndarray, rot_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3, 3) each -> the angle (S,) in degrees (`metrics.rotation_error_deg`, the eval's R_err) and the unit
    axis (S, 3) of R_true^T R_pred in the true part frame ((1, 0, 0) where the angle is 0)."""
    rv = Rotation.from_matrix(np.einsum("sji,sjk->sik", rot_true, rot_pred)).as_rotvec()
    norm = np.linalg.norm(rv, axis=1)
    axis = np.where(norm[:, None] > 1e-12, rv / np.maximum(norm, 1e-12)[:, None], [1.0, 0.0, 0.0])
    return rotation_error_deg(rot_pred, rot_true), axis


def camera_azimuth(part_rot: np.ndarray, part_center: np.ndarray) -> np.ndarray:
    """(S,) degrees in [0, 180]: the angle about the part's +z between its +x (front) and the direction to the
    camera (the camera frame's origin), from the part's rotation (S, 3, 3) and centre (S, 3) in the camera frame."""
    cam = np.einsum("sji,sj->si", part_rot, -part_center)       # the camera in the part frame, from its centre
    return np.abs(np.degrees(np.arctan2(cam[:, 1], cam[:, 0])))


def joint_axis(rel_true: np.ndarray, min_deg: float = 10.0) -> np.ndarray | None:
    """The unit axis (3,) of the true relative rotations rel_true (S, 3, 3) (a child part in its parent's
    frame, R_parent^T R_child) that turn by more than `min_deg`, sign-aligned and averaged; None where none
    does (a prismatic joint, or a revolute one never opened)."""
    rv = Rotation.from_matrix(rel_true).as_rotvec()
    ang = np.linalg.norm(rv, axis=1)
    sel = ang > np.radians(min_deg)
    if not sel.any():
        return None
    ax = rv[sel] / ang[sel, None]
    ax = ax * np.sign(ax @ ax[0])[:, None]
    return ax.mean(0) / np.linalg.norm(ax.mean(0))


def twist_swing(rel: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swing-twist split of rotations rel (S, 3, 3) about a unit axis (3,): rel = swing @ twist, twist a turn
    about the axis. Returns the twist's signed angle (S,) in radians and the swing's angle (S,) in degrees."""
    q = Rotation.from_matrix(rel).as_quat()                              # x, y, z, w
    tw = np.concatenate([(q[:, :3] @ axis)[:, None] * axis, q[:, 3:]], 1)
    tw /= np.maximum(np.linalg.norm(tw, axis=1, keepdims=True), 1e-12)   # a 180 deg swing has no twist: identity
    tw[np.all(tw == 0, axis=1), 3] = 1.0
    twist = Rotation.from_quat(tw)
    return twist.as_rotvec() @ axis, np.degrees((Rotation.from_quat(q) * twist.inv()).magnitude())


def articulation_errors(rel_pred: np.ndarray, rel_true: np.ndarray, axis: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(S,) degrees each: the error of the predicted relative rotation about the joint axis (the articulation
    angle's error, wrapped to [0, 180]) and its swing off the axis."""
    t_pred, swing = twist_swing(rel_pred, axis)
    t_true, _ = twist_swing(rel_true, axis)
    return np.degrees(np.abs(np.angle(np.exp(1j * (t_pred - t_true))))), swing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a checkpoint or run/category folder of `contactart train`")
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    torch.set_num_threads(1)
    try:
        net, box, cfg, meta = load_checkpoint(args.checkpoint)
        cat = meta["category"]
        samples = load_samples(args.dataset, cat, args.split, version=args.at)
    except (CheckpointError, ContactArtError, FileNotFoundError) as exc:
        ap.exit(2, f"error: {exc}\n")
    gen = torch.Generator().manual_seed(0)
    # Per frame and slot (F, P, ...); the evaluated (frame, slot) pairs are the mask's, in row-major order.
    fp, ft, fc, fm = [], [], [], []
    for start in range(0, len(samples), 64):
        b = samples.batch(range(start, min(len(samples), start + 64)))
        res = predict(net, b["points"], box, cfg, generator=gen)
        fp.append(res["rot"].double().numpy())
        ft.append(b["part_rot"].double().numpy())
        fc.append(b["part_center"].double().numpy())
        fm.append(evaluated_pairs(b).numpy())
    fp, ft, fc, fm = (np.concatenate(x) for x in (fp, ft, fc, fm))
    pred, true, center, slot = fp[fm], ft[fm], fc[fm], np.nonzero(fm)[1]
    ang, axis = error_angles_axes(pred, true)
    print(f"{cat}, {args.split} split of {args.dataset}: {len(ang)} pairs\n")
    print("| slot | pairs | median R_err | mean | < 10° | < 20° | > 90° | > 150° | error axis, errors > 60°: "
          "mean abs x / y / z |\n|---|---|---|---|---|---|---|---|---|")
    for k, name in enumerate(slot_names(cat)):
        a, x = ang[slot == k], axis[slot == k]
        if not len(a):
            continue
        big = a > 60
        axes = " / ".join(f"{v:.2f}" for v in np.abs(x[big]).mean(0)) if big.any() else "-"
        print(f"| {name} | {len(a)} | {np.median(a):.1f} | {a.mean():.1f} | {np.mean(a < 10):.2f} | "
              f"{np.mean(a < 20):.2f} | {np.mean(a > 90):.2f} | {np.mean(a > 150):.2f} | {axes} |")
    first = slot == 0
    az = camera_azimuth(true[first], center[first])
    print(f"\n{slot_names(cat)[0]} by the camera's azimuth around it (0 = from the front):\n\n"
          "| azimuth | pairs | median R_err | mean |\n|---|---|---|---|")
    for lo, hi in AZIMUTH_BINS:
        k = (az >= lo) & (az < hi)
        if k.any():
            print(f"| {lo:.0f}-{min(hi, 180):.0f}° | {int(k.sum())} | {np.median(ang[first][k]):.1f} | "
                  f"{ang[first][k].mean():.1f} |")
    rows = []
    for k, name in enumerate(slot_names(cat)[1:], start=1):
        both = fm[:, 0] & fm[:, k]
        rel_t = np.einsum("sji,sjk->sik", ft[both, 0], ft[both, k])
        axis = joint_axis(rel_t) if both.any() else None
        if axis is None:
            continue
        rel_p = np.einsum("sji,sjk->sik", fp[both, 0], fp[both, k])
        about, swing = articulation_errors(rel_p, rel_t, axis)
        rows.append(f"| {name} in {slot_names(cat)[0]} | {int(both.sum())} | "
                    f"{' / '.join(f'{v:.2f}' for v in axis)} | {np.median(about):.1f} | {about.mean():.1f} | "
                    f"{np.median(swing):.1f} | {swing.mean():.1f} |")
    if rows:
        print("\nRelative rotation of a hinged slot in the first slot's frame (frames with both): its error about "
              "the joint axis (the articulation angle) and off it (the swing), degrees:\n\n"
              "| slot | frames | joint axis (first slot's frame) | about the axis: median | mean | swing: median "
              "| mean |\n|---|---|---|---|---|---|---|")
        print("\n".join(rows))


if __name__ == "__main__":
    main()
