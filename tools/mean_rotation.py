"""A rotation baseline with no network (issue 14's "say why"): each slot's rotation predicted as the training
split's mean rotation of that slot in the camera frame (the chordal mean, projected to SO(3)), scored by the
same R_err as `contactart eval` over the same (frame, slot) pairs (`evaluate.evaluated_pairs`). An estimator
whose R_err is near this one has learned the camera's usual view of the category and little of the cloud.

    .venv/bin/python tools/mean_rotation.py data/train5 --at v1 [--split test] [--results runs/estimator/eval-test/results.json]

`--results` adds the R_err of a `contactart eval` results file beside each category.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.conventions.categories import CATEGORIES  # noqa: E402
from contactart_data.errors import ContactArtError  # noqa: E402
from contactart_data.model.data import load_samples  # noqa: E402
from contactart_data.model.evaluate import evaluated_pairs  # noqa: E402
from contactart_data.model.metrics import rotation_error_deg  # noqa: E402


def mean_rotation(rot: torch.Tensor) -> np.ndarray:
    """rot (S, 3, 3) -> the rotation nearest (Frobenius) to their mean, (3, 3) float64."""
    u, _, vt = np.linalg.svd(rot.double().mean(0).numpy())
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--split", default="test")
    ap.add_argument("--categories", nargs="*", default=None)
    ap.add_argument("--results", default=None, help="a contactart eval results.json to print beside")
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = json.loads(Path(args.results).read_text()) if args.results else None
    ours = results["categories"] if results else {}
    print(f"| category | pairs | mean-rotation R_err (deg) | median |{' eval R_err |' if ours else ''}\n"
          f"|---|---|---|---|{'---|' if ours else ''}")
    errs_all = []
    for cat in args.categories or CATEGORIES:
        try:
            train = load_samples(args.dataset, cat, "train", version=args.at)
            test = load_samples(args.dataset, cat, args.split, version=args.at)
        except ContactArtError as exc:
            if "no " + cat + " samples" in str(exc):
                continue
            sys.exit(f"error: {exc}")
        tr, te = train.tensors, test.tensors
        pairs = evaluated_pairs(te)
        errs = []
        for k in range(pairs.shape[1]):
            if not pairs[:, k].any():
                continue
            r_mean = mean_rotation(tr["part_rot"][tr["slot_valid"][:, k], k])
            truth = te["part_rot"][pairs[:, k], k].double().numpy()
            errs.append(rotation_error_deg(np.broadcast_to(r_mean, truth.shape), truth))
        e = np.concatenate(errs)
        errs_all.append(float(e.mean()))
        extra = f" {ours[cat]['R_err']:.2f} |" if cat in ours else (" - |" if ours else "")
        print(f"| {cat} | {len(e)} | {e.mean():.2f} | {np.median(e):.2f} |{extra}")
    if errs_all:
        avg = f" {results['Average']['R_err']:.2f} |" if results else ""
        print(f"| Average | | {np.mean(errs_all):.2f} | |{avg}")


if __name__ == "__main__":
    main()
