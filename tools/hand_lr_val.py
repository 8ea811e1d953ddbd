"""Choose the hand refinement's translation step (`hand.lr_trans`) on val, with no trained model: the refinement
from the initial hand toward the *true* contact points (the `gt_contacts` column of `contactart eval --hands`)
at each candidate step, on the frames with contacts. The step is the refinement's, not a head's, so the true
contacts choose it for every column (issue 16: the earlier choice was made on the tests' store, whose
instances include a train5 test instance).

    .venv/bin/python tools/hand_lr_val.py data/train5 --at v1 --category laptop [--split val]
        [--lr-trans 5e-5,1e-4,3e-4] [--init noisy_gt] [--config recipes/model/contact.yaml]

Prints MPJPE / MPVPE / PA-MPJPE (mm) of Init and of the refinement per step, and the step with the lowest MPJPE.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.model.config import load_config  # noqa: E402
from contactart_data.model.data import load_samples  # noqa: E402
from contactart_data.model.hand_eval import evaluate_hands  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--category", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--lr-trans", default="5e-5,1e-4,3e-4")
    ap.add_argument("--init", default="noisy_gt", help="the initial hand: noisy_gt or mediapipe")
    ap.add_argument("--config", default=str(REPO / "recipes" / "model" / "contact.yaml"))
    args = ap.parse_args()
    cfg = load_config(args.config)
    d = cfg.data
    s = load_samples(args.dataset, args.category, args.split, version=args.at, depth=d.depth, points=d.points,
                     threshold=d.threshold)
    seg = s.tensors["seg_slot"]  # Closest's object points: the true segmentation (no estimator here)
    rows, best = [], None
    for lr in (float(x) for x in args.lr_trans.split(",")):
        hand = dataclasses.replace(cfg.hand, lr_trans=lr, inits=(args.init,)).check()
        out = evaluate_hands(s, dataclasses.replace(cfg, hand=hand), seg, None)["settings"][args.init]
        cols = out["columns"]
        rows.append((lr, cols["init"]["contact"], cols["gt_contacts"]["contact"], out["frames"]))
        if best is None or cols["gt_contacts"]["contact"]["MPJPE"] < best[1]:
            best = (lr, cols["gt_contacts"]["contact"]["MPJPE"])
    print(f"{args.dataset} @ {args.at or 'main'} {args.category} {args.split}, init {args.init}, "
          f"{rows[0][3]} frames with contacts\n")
    print("| lr_trans (m) | Init MPJPE | MPVPE | PA-MPJPE | true contacts MPJPE | MPVPE | PA-MPJPE |")
    print("|---|---|---|---|---|---|---|")
    for lr, init, gt, _ in rows:
        print(f"| {lr:g} | {init['MPJPE']:.1f} | {init['MPVPE']:.1f} | {init['PA-MPJPE']:.1f} | {gt['MPJPE']:.1f} | "
              f"{gt['MPVPE']:.1f} | {gt['PA-MPJPE']:.1f} |")
    print(f"\nlowest MPJPE with the true contacts: lr_trans {best[0]:g} ({best[1]:.1f} mm)")


if __name__ == "__main__":
    main()
