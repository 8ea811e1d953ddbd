"""Compare hand-refinement objectives on val with the *true* contacts and no trained model (issue 16): each
variant of `hand.*` refines the same noisy initial hands (noisy_gt, calibrated to hand.init_mpjpe on the frames
with contacts, as `contactart eval --hands` does) toward the frames' true contact points; `w_free` gets the
object points (true segmentation) outside the contacts.

    .venv/bin/python tools/hand_objective_val.py data/train5 --at v1 --category laptop \\
        --variant chamfer=two_way --variant chamfer=points_to_hand,lr_trans=3e-4 \\
        --variant chamfer=points_to_hand,margin=0.02,w_free=10

Prints, per variant, MPJPE / MPVPE / PA-MPJPE (mm, means over the frames with contacts), the share of those
frames whose MPJPE fell, and the largest rise on one frame. An empty variant is the config's default.
`--worst N` then lists, per variant, the N frames whose MPJPE rose most (initial and refined MPJPE, the wrist's
error, the frame's contact points and their spread) and how the frames that rose differ from the others.
`--landscape` evaluates the refinement's own objective at the initial, the refined and the true hand of each
frame, and splits the frames whose MPJPE rose into those where the objective scores the refined hand below the
truth (the objective's minimum is not the true hand: no optimiser fixes them) and those where it scores the
truth lower (the optimiser stopped above a better hand: a local minimum or too few iterations).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.hand.layer import HandLayer  # noqa: E402
from contactart_data.hand.resolve import load_hand_model_for  # noqa: E402
from contactart_data.model.config import load_config  # noqa: E402
from contactart_data.model.data import load_samples, true_contacts  # noqa: E402
from contactart_data.model.evaluate import valid_points  # noqa: E402
from contactart_data.model.hand_eval import _points_where  # noqa: E402
from contactart_data.model.hand_refine import (  # noqa: E402
    calibrate_noise,
    hand_errors,
    noisy_hands,
    refine_hands,
    refinement_objective,
)

REPO = Path(__file__).resolve().parents[1]


def _variant(text: str, fields: dict) -> dict:
    out = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in fields:
            sys.exit(f"--variant: unknown hand.{key}")
        kind = type(fields[key])
        out[key] = value if kind is str else kind(float(value)) if kind is int else float(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--category", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--variant", action="append", default=None, help="comma-separated hand.KEY=VALUE (repeatable)")
    ap.add_argument("--worst", type=int, default=0, help="per variant, list the N frames whose MPJPE rose most")
    ap.add_argument("--landscape", action="store_true",
                    help="the objective at the initial, refined and true hands (see above)")
    ap.add_argument("--config", default=str(REPO / "recipes" / "model" / "contact.yaml"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    hc, d = cfg.hand, cfg.data
    variants = [_variant(v, dataclasses.asdict(hc)) for v in (args.variant or [""])]
    s = load_samples(args.dataset, args.category, args.split, version=args.at, depth=d.depth, points=d.points,
                     threshold=d.threshold)
    t = s.tensors
    layer = HandLayer(load_hand_model_for(s.dataset["hand_model"]), dtype=torch.float32)
    c_true = true_contacts(t, cfg.contact.radius)
    idx = torch.nonzero(c_true.any(-1))[:, 0]
    keys = list(zip(s.ids["episode_id"], s.ids["view"], s.ids["frame"], strict=True))
    gp, gs, gt = (t[k].double().numpy() for k in ("hand_pose", "hand_shape", "hand_trans"))
    cal = idx.numpy()
    scale = calibrate_noise(layer, gp[cal], gs[cal], gt[cal], [keys[i] for i in cal], hc)
    p0, t0 = noisy_hands(gp, gt, keys, hc, scale, layer.model.side)
    p0, t0 = torch.from_numpy(p0).float()[idx], torch.from_numpy(t0).float()[idx]
    sh = t["hand_shape"][idx]
    truth = (sh, t["hand_pose"][idx], t["hand_trans"][idx], sh)
    before = hand_errors(layer, p0, t0, *truth)
    c, m = _points_where(t["points"][idx], c_true[idx])
    obj = (t["seg_slot"] >= 2) & valid_points(t)
    free, free_m = _points_where(t["points"][idx], obj[idx] & ~c_true[idx])
    print(f"{args.dataset} @ {args.at or 'main'} {args.category} {args.split}: {len(idx)} frames with contacts "
          f"({int(m.sum())} true contact points), init MPJPE {before['MPJPE'].mean():.1f} / MPVPE "
          f"{before['MPVPE'].mean():.1f} / PA-MPJPE {before['PA-MPJPE'].mean():.1f} mm\n")
    print("| variant | MPJPE | MPVPE | PA-MPJPE | frames improved | largest rise | s |\n|---|---|---|---|---|---|---|")
    rises = []
    for v in variants:
        h = dataclasses.replace(hc, **v).check()
        tic = time.perf_counter()
        fr = (free, free_m) if h.w_free > 0 else (None, None)
        pose, trans = refine_hands(layer, p0, sh, t0, c, m, h, *fr)
        e = hand_errors(layer, pose, trans, *truth)
        a, b = e["MPJPE"], before["MPJPE"]
        name = ", ".join(f"{k}={x}" for k, x in v.items()) or "default"
        print(f"| {name} | {a.mean():.1f} | {e['MPVPE'].mean():.1f} | {e['PA-MPJPE'].mean():.1f} | "
              f"{(a < b).mean():.2f} | +{(a - b).max():.1f} | {time.perf_counter() - tic:.0f} |", flush=True)
        rises.append((name, a, pose, trans))
        if args.landscape:
            j = {k: refinement_objective(layer, ph, th, sh, p0, t0, c, m, h, *fr)
                 for k, (ph, th) in {"init": (p0, t0), "refined": (pose, trans), "truth": truth[1:3]}.items()}
            rose, prefers = a > b, j["refined"] <= j["truth"]
            print(f"|   landscape: objective init {np.median(j['init']):.4g}, refined {np.median(j['refined']):.4g}, "
                  f"truth {np.median(j['truth']):.4g} (medians); refined <= truth on {prefers.mean():.2f} of the "
                  f"frames; of the {int(rose.sum())} that rose, {int((rose & prefers).sum())} where the objective "
                  f"prefers the refined hand to the truth, {int((rose & ~prefers).sum())} where the optimiser "
                  f"stopped above the truth; refined > init on {(j['refined'] > j['init']).mean():.2f} |", flush=True)
    if args.worst:
        # where the error sits: the wrist (keypoint 0) position, and the spread of each frame's contact points
        n_c = m.sum(-1).numpy()
        kp_true = layer(pose=truth[1], shape=sh, trans=truth[2], return_vertices=False).keypoints
        kp_init = layer(pose=p0, shape=sh, trans=t0, return_vertices=False).keypoints
        wrist0 = (kp_init[:, 0] - kp_true[:, 0]).norm(dim=-1).numpy() * 1000
        spread = torch.stack([(c[i][m[i]] - c[i][m[i]].mean(0)).norm(dim=-1).max() * 1000
                              for i in range(len(c))]).numpy()
        b = before["MPJPE"]
    for name, a, pose, trans in rises if args.worst else []:
        kp = layer(pose=pose.float(), shape=sh, trans=trans.float(), return_vertices=False).keypoints
        wrist1 = (kp[:, 0] - kp_true[:, 0]).norm(dim=-1).numpy() * 1000
        print(f"\n{name}: the {args.worst} largest rises (MPJPE mm; wrist error mm; contact points and their "
              f"largest distance from their centroid, mm); median over all frames: {int(np.median(n_c))} points, "
              f"{float(np.median(spread)):.0f} mm spread\n")
        print("| frame | init | refined | wrist init | wrist refined | contact points | spread |\n|---|---|---|---|---|---|---|")
        for i in np.argsort(b - a)[: args.worst]:
            print(f"| {keys[int(idx[i])]} | {b[i]:.1f} | {a[i]:.1f} | {wrist0[i]:.1f} | {wrist1[i]:.1f} | "
                  f"{int(n_c[i])} | {spread[i]:.0f} |")
        worse = a > b
        if worse.any():
            print(f"\nframes that rose ({int(worse.sum())}): median {int(np.median(n_c[worse]))} contact points "
                  f"(others {int(np.median(n_c[~worse]))}), median init {float(np.median(b[worse])):.1f} mm "
                  f"(others {float(np.median(b[~worse])):.1f})")


if __name__ == "__main__":
    main()
