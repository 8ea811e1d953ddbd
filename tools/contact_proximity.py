"""How much of the contact map the input cloud gives away (issue 16): the rule "an object point within r of a point
segmented as hand is in contact", scored per point against the true contact map (`data.true_contacts` at
contact.radius, 2 cm) of a split. With the *true* segmentation (no model): an upper bound for a rule a contact head
could learn from its input, beside the heads' scores (docs/results.md). With `--checkpoint`, the segmentation that
checkpoint's estimator predicts: the rule as a contact baseline that reads no ground truth.

    .venv/bin/python tools/contact_proximity.py data/train5-laptop --at v1 --category laptop [--split val]
    .venv/bin/python tools/contact_proximity.py data/train5 --at v1 --category drawer --checkpoint runs/cx-s0/drawer
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.conventions.slots import SEG_FIRST_PART, SEG_HAND  # noqa: E402
from contactart_data.errors import ContactArtError  # noqa: E402
from contactart_data.model.contact import contact_scores  # noqa: E402
from contactart_data.model.data import load_samples, true_contacts, valid_points  # noqa: E402
from contactart_data.model.estimator import hand_distance  # noqa: E402

RADII = (0.005, 0.01, 0.015, 0.02, 0.03, 0.05)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--category", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--radius", type=float, default=0.02, help="the contact map's radius (contact.radius), m")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--depth", default="stereo")
    ap.add_argument("--checkpoint", default=None, help="segment with this checkpoint's estimator, not the truth")
    args = ap.parse_args()
    torch.set_num_threads(1)
    try:
        s = load_samples(args.dataset, args.category, args.split, version=args.at, depth=args.depth,
                         points=args.points)
        true = true_contacts(s.tensors, args.radius)
    except ContactArtError as exc:
        sys.exit(f"error: {exc}")
    t = s.tensors
    valid = valid_points(t)
    pts, seg = t["points"].float(), t["seg_slot"]
    source = "true segmentation"
    if args.checkpoint:
        from contactart_data.model.checkpoint import load_checkpoint
        from contactart_data.model.evaluate import evaluate_samples

        try:
            net, box, cfg, _ = load_checkpoint(args.checkpoint)
        except ContactArtError as exc:
            sys.exit(f"error: {exc}")
        keep: dict[str, torch.Tensor] = {}
        evaluate_samples(net, box, cfg, s, keep=keep)
        seg, source = keep["seg"], f"the segmentation of {args.checkpoint}"
    hand, obj = (seg == SEG_HAND) & valid, (seg >= SEG_FIRST_PART) & valid
    d = torch.cat([hand_distance(p[None], h[None]) for p, h in zip(pts, hand, strict=True)])  # a cloud at a time
    print(f"{args.dataset} @ {args.at or 'main'} {args.category} {args.split} ({args.depth}, {args.points} points): "
          f"{len(pts)} clouds, {int(true.sum())} true contact points at {args.radius * 100:g} cm, "
          f"{float(hand.sum(-1).float().mean()):.0f} hand points per cloud ({source})\n")
    if args.checkpoint:
        true_hand = (t["seg_slot"] == SEG_HAND) & valid
        hit = int((hand & true_hand).sum())
        on = {"background": seg < SEG_HAND, "hand": seg == SEG_HAND, "a part": seg >= SEG_FIRST_PART}
        print(f"hand points: {int(true_hand.sum())} true, {int(hand.sum())} segmented as hand; recall "
              f"{100 * hit / max(int(true_hand.sum()), 1):.1f}%, precision {100 * hit / max(int(hand.sum()), 1):.1f}%")
        print("true contact points segmented as: " + ", ".join(
            f"{k} {100 * int((m & true).sum()) / max(int(true.sum()), 1):.1f}%" for k, m in on.items()) + "\n")
    print("| rule radius (cm) | precision | recall | F1 | IoU | predicted points |\n|---|---|---|---|---|---|")
    for r in RADII:
        sc = contact_scores(obj & (d < r), true, valid)
        print(f"| {r * 100:g} | {sc['precision']:.1f} | {sc['recall']:.1f} | {sc['F1']:.1f} | {sc['IoU']:.1f} | "
              f"{sc['pred_points']} |")


if __name__ == "__main__":
    main()
