"""Choose a contact head's threshold on val: the per-point F1 of the mean sampled contact map at each threshold.

    .venv/bin/python tools/contact_threshold.py runs/contact/laptop data/train5 --at v1 [--split val]

Prints a row per threshold and the best; pass it to `contactart eval ... --set contact.threshold=T`. The maps
are sampled once (the config's K, sampler and seed) and thresholded many times.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.model.checkpoint import load_checkpoint  # noqa: E402
from contactart_data.model.contact import contact_scores  # noqa: E402
from contactart_data.model.data import load_samples, true_contacts  # noqa: E402
from contactart_data.model.evaluate import evaluate_samples, valid_points  # noqa: E402

THRESHOLDS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--split", default="val")
    args = ap.parse_args()
    net, box, cfg, meta = load_checkpoint(args.checkpoint)
    if net.contact is None:
        sys.exit(f"{args.checkpoint} has no contact head")
    d = cfg.data
    s = load_samples(args.dataset, meta["category"], args.split, version=args.at, depth=d.depth, points=d.points,
                     threshold=d.threshold)
    keep: dict[str, torch.Tensor] = {}
    evaluate_samples(net, box, cfg, s, keep=keep)
    truth, valid = true_contacts(s.tensors, cfg.contact.radius), valid_points(s.tensors)
    print(f"{args.checkpoint} ({cfg.contact.head}) on {args.dataset} {args.split}: {len(s)} clouds, "
          f"{int(truth.sum())} contact points\n\n| threshold | precision | recall | F1 | IoU |\n|---|---|---|---|---|")
    best = None
    for t in THRESHOLDS:
        sc = contact_scores(keep["contact_map"] > t, truth, valid)
        print(f"| {t} | {sc['precision']:.1f} | {sc['recall']:.1f} | {sc['F1']:.1f} | {sc['IoU']:.1f} |")
        if best is None or sc["F1"] > best[1]:
            best = (t, sc["F1"])
    print(f"\nbest F1 {best[1]:.1f} at threshold {best[0]}")


if __name__ == "__main__":
    main()
