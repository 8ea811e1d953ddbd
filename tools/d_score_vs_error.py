"""How well a checkpoint's discriminator D tells its estimator's boxes from the truth, and whether its score
follows the pose error (docs/results.md, issue 15: "Why TTA fails where it fails").

    python tools/d_score_vs_error.py CHECKPOINT DATASET --category laptop [--split val] [--at v1]

Prints D's score (1: looks like ground truth, 0: looks estimated) of the true boxes, of the true poses with the
category-mean box (what the estimator's boxes are built from), of the estimator's boxes with the true and with
the predicted mask (TTA's), and of the estimates with the true R (s and T refitted) or with the true s and T;
then the Spearman correlation between D's score of a frame's estimate and the frame's mean rotation error, and
D's mean score by error band; last, D's score of the true boxes turned as a whole about the first slot's up
and front axes (what D can see at all). One thread, a few seconds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from contactart_data.hand.rotations import axis_angle_to_matrix  # noqa: E402
from contactart_data.model.checkpoint import load_checkpoint, load_discriminator, resolve_checkpoint  # noqa: E402
from contactart_data.model.data import load_samples  # noqa: E402
from contactart_data.model.estimator import (  # noqa: E402
    differentiable_boxes,
    part_probabilities,
    predicted_visible,
    slot_nocs,
)
from contactart_data.model.evaluate import true_slot_mask  # noqa: E402
from contactart_data.model.geometry import posed_boxes, rot6d_to_matrix, scale_translation  # noqa: E402
from contactart_data.model.metrics import MIN_POINTS, rotation_error_deg  # noqa: E402

TURNS_DEG = (0, 15, 30, 60, 90)


def _rank(x: torch.Tensor) -> torch.Tensor:
    return x.argsort().argsort().double()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--category", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--at", default=None, help="dataset version (tag, branch or snapshot)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ck = resolve_checkpoint(args.checkpoint)
    net, mean_box, cfg, _ = load_checkpoint(ck)
    disc = load_discriminator(ck)
    net.eval()
    s = load_samples(args.dataset, args.category, args.split, version=args.at, depth=cfg.data.depth,
                     points=cfg.data.points, threshold=cfg.data.threshold)
    b = s.batch(range(len(s)))
    with torch.no_grad():
        out = net(b["points"])
        fake = differentiable_boxes(out, b["points"], mean_box)
        mask_gt = true_slot_mask(b)
        mask_pred = predicted_visible(out, b["n_valid"], MIN_POINTS)
        canon = mean_box.expand(len(s), -1, -1, -1)
        mean_posed = posed_boxes(canon, b["part_rot"], b["part_nocs_scale"], b["part_nocs_trans"])
        # Which part of an estimate D keys on: the estimate with its rotation replaced by the truth (s and T
        # refitted with the true R, as the estimator would have fitted them), and the estimated R with the
        # true s and T.
        prob = part_probabilities(out)
        rot_true = b["part_rot"].to(prob)
        s_fit, t_fit = scale_translation(b["points"], slot_nocs(out["nocs"]), prob, rot_true)
        true_r = posed_boxes(canon, rot_true, s_fit, t_fit)
        est_r = posed_boxes(canon, rot6d_to_matrix(out["rot6d"]), b["part_nocs_scale"], b["part_nocs_trans"])
        rows = {"true boxes": disc(b["boxes"], mask_gt),
                "true poses, category-mean box": disc(mean_posed, mask_gt),
                "true R, fitted s and T, true mask": disc(true_r, mask_gt),
                "estimated R, true s and T, true mask": disc(est_r, mask_gt),
                "estimates, true mask": disc(fake, mask_gt),
                "estimates, predicted mask (TTA's)": disc(fake, mask_pred)}
    print(f"{args.category} {args.split}: {len(s)} clouds, D of {ck}")
    for name, v in rows.items():
        print(f"  {name:36s} mean {float(v.mean()):.3f}  median {float(v.median()):.3f}")
    err = torch.from_numpy(rotation_error_deg(rot6d_to_matrix(out["rot6d"]).double().numpy(),
                                              b["part_rot"].double().numpy()))
    m = mask_gt.double()
    frame_err = (err * m).sum(1) / m.sum(1).clamp_min(1)
    score = rows["estimates, predicted mask (TTA's)"].double()
    ok = m.sum(1) > 0
    rho = float(torch.corrcoef(torch.stack([_rank(score[ok]), _rank(frame_err[ok])]))[0, 1])
    print(f"  Spearman(D score of the estimate, frame R_err) = {rho:.3f} over {int(ok.sum())} frames")
    for lo, hi in ((0, 20), (20, 45), (45, 90), (90, 181)):
        sel = ok & (frame_err >= lo) & (frame_err < hi)
        mean = f"{float(score[sel].mean()):.3f}" if sel.any() else "-"
        print(f"  frame R_err in [{lo}, {hi})°: {int(sel.sum()):4d} frames, D's score {mean}")
    # What D can see at all: the true boxes turned as a whole about the first slot's own up axis (+z, a yaw)
    # and about its front axis (+x, a tilt), by the same angles. A layout prior cannot correct an error it
    # scores as high as the truth.
    print("  the true boxes turned as a whole about the first slot's centre, D's mean score:")
    with torch.no_grad():
        centre = b["boxes"][:, :1].mean(dim=2, keepdim=True)                  # (B, 1, 1, 3)
        for name, col in (("up (+z, yaw)", 2), ("front (+x, tilt)", 0)):
            axis = b["part_rot"][:, 0, :, col]                                 # (B, 3), camera frame
            got = []
            for deg in TURNS_DEG:
                turn = axis_angle_to_matrix(axis * torch.tensor(float(deg)).deg2rad())
                turned = torch.einsum("bij,bpkj->bpki", turn, b["boxes"] - centre) + centre
                got.append(f"{deg}° {float(disc(turned, mask_gt).mean()):.3f}")
            print(f"    about its {name:17s} " + ", ".join(got))


if __name__ == "__main__":
    main()
