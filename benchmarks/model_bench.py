"""Model speed: inference per frame at batch 1, and the training loop against a bare loop in the same run.

    .venv/bin/python benchmarks/model_bench.py [--store data/train5] [--category laptop] [--config
        recipes/model/estimator.yaml] [--steps 40] [--repeats 3] [--threads 2] [--inference 50] [--set KEY=VALUE ...]

- **Inference**: `predict` (network + pose recovery + boxes, the config's recovery) on one cloud of the val
  split at a time, median over --inference clouds after 5 warm-up calls.
- `--set` overrides a config entry as `contactart train --set` does (e.g. `data.train_split=all
  data.points=256 train.batch_size=4` for a smoke run on a small store).
- **TTA** (`--tta N`, default 10; 0 skips it): `tta_predict` (the config's `tta.*`: steps of L_adv into the
  allowed parameters, then the prediction, then the reset) on one val cloud at a time, with a discriminator of
  the config's `adv.*` shape (untrained: the cost does not depend on its weights), median over N clouds after
  2 warm-up calls, beside the same run's inference figure.
- **Contacts + hand** (with a contact head, e.g. `--set contact.head=diffusion`): per frame, the network,
  the contact sampling and the hand refinement, medians over --inference frames with contacts.
- **Training loop vs bare loop**: `train_category` (batch assembly with the RotateUp augmentation, learning-rate
  schedule, loss, optimiser step, progress) timed between its step 5 and step 5 + --steps through its
  `on_step` hook, with eval and checkpoints outside the window; the **bare loop** runs the same network, loss
  and optimiser on the same batches, assembled beforehand and held in memory, and nothing else. Both start
  from the same weights; the ratio is bare time / loop time (1 = data handling costs nothing). Repeats
  alternate loop and bare; figures are medians.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from contactart_data.conventions.seeds import stable_seed  # noqa: E402
from contactart_data.model.config import load_config  # noqa: E402
from contactart_data.model.data import load_samples, true_contacts  # noqa: E402
from contactart_data.model.estimator import build_net, pose_loss, predict  # noqa: E402
from contactart_data.model.evaluate import valid_points  # noqa: E402
from contactart_data.model.train import batch_indices, learning_rate, train_category  # noqa: E402

WARM = 5


def time_loop(config, category: str, steps: int) -> float:
    """Seconds per step of the real training loop between step WARM and WARM + steps."""
    marks: dict[int, float] = {}

    def on_step(step: int) -> None:
        if step in (WARM, WARM + steps):
            marks[step] = time.perf_counter()

    with tempfile.TemporaryDirectory() as runs:
        import dataclasses

        cfg = dataclasses.replace(config, runs_dir=runs, train=dataclasses.replace(
            config.train, eval_every=10**9, checkpoint_every=10**9, steps=10**6))
        train_category(cfg, category, progress=False, log=lambda s: None, stop_after=WARM + steps, on_step=on_step)
    return (marks[WARM + steps] - marks[WARM]) / steps


def time_bare(config, train, steps: int) -> float:
    """Seconds per step of forward/backward/step on the same batches, assembled beforehand."""
    t = config.train
    torch.manual_seed(stable_seed("init", t.seed))
    net = build_net(config, train.tensors["slot_valid"].shape[1])
    opt = torch.optim.Adam(net.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    net.train()
    batches = [train.batch(batch_indices(len(train), t.batch_size, s, t.seed), math.radians(t.rotate_up),
                           ("rotate", t.seed, s)) for s in range(WARM + steps)]
    for s, b in enumerate(batches):
        if s == WARM:
            start = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = learning_rate(config, s)
        out = net(b["points"])
        loss, _ = pose_loss(out, b, config.loss)
        if net.contact is not None:                      # the same contact loss as the real loop
            g = torch.Generator().manual_seed(stable_seed("diffusion", t.seed, s))
            loss = loss + config.contact.weight * net.contact.loss(
                out["point_feat"], true_contacts(b, config.contact.radius), valid_points(b), g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (time.perf_counter() - start) / steps


def time_tta(net, config, val, box, frames: int, inference_s: float) -> None:
    """Per frame at batch 1: `tta_predict` with the config's TTA settings and an untrained discriminator."""
    from contactart_data.model.discriminator import BoxDiscriminator
    from contactart_data.model.tta import tta_predict

    disc = BoxDiscriminator(val.tensors["slot_valid"].shape[1], config.adv.hidden, config.adv.frame,
                            config.adv.spectral_norm)
    t = val.tensors
    times = []
    for k in range(2 + frames):
        i = k % len(val)
        one = {"points": t["points"][i: i + 1], "n_valid": t["n_valid"][i: i + 1]}
        a = time.perf_counter()
        tta_predict(net, disc, one, box, config)
        if k >= 2:
            times.append(time.perf_counter() - a)
    med = 1000 * statistics.median(times)
    tta = config.tta
    print(f"TTA, batch 1 ({tta.steps} steps of L_adv into {tta.params} parameters, lr {tta.lr:g}, unit {tta.unit}): "
          f"median {med:.1f} ms per frame (goal <= 1000), {med / (1000 * inference_s):.1f}x the inference above")


def time_contacts(net, config, val, calls: int) -> None:
    """Per frame at batch 1: the network, contact sampling (contact.samples maps of contact.sample_steps
    steps) and hand refinement (hand.iters steps) from a noisy initial hand towards the frame's predicted
    contacts, or its true ones where the (untrained) network predicts none, so the refinement always runs."""
    from contactart_data.hand.layer import HandLayer
    from contactart_data.hand.resolve import load_hand_model_for
    from contactart_data.model.hand_eval import _points_where
    from contactart_data.model.hand_refine import noisy_hands, refine_hands

    layer = HandLayer(load_hand_model_for(val.dataset["hand_model"]))
    t = val.tensors
    frames = torch.nonzero(true_contacts(t, config.contact.radius).any(-1))[:, 0].tolist() or [0]
    keys = [(val.ids["episode_id"][i], val.ids["view"][i], val.ids["frame"][i]) for i in range(len(val))]
    p0, t0 = noisy_hands(t["hand_pose"].double().numpy(), t["hand_trans"].double().numpy(), keys, config.hand, 1.0)
    p0, t0 = torch.from_numpy(p0).float(), torch.from_numpy(t0).float()
    g = torch.Generator().manual_seed(0)
    net_s, samp_s, ref_s = [], [], []
    for k in range(WARM + calls):
        i = frames[k % len(frames)]
        x = t["points"][i: i + 1]
        a = time.perf_counter()
        with torch.no_grad():
            out = net(x)
        b = time.perf_counter()
        pred = net.contact.sample(out["point_feat"], g) > config.contact.threshold
        c = time.perf_counter()
        chosen = pred if pred.any() else true_contacts({kk: v[i: i + 1] for kk, v in t.items()}, config.contact.radius)
        pts, m = _points_where(x, chosen)
        refine_hands(layer, p0[i: i + 1], t["hand_shape"][i: i + 1], t0[i: i + 1], pts, m, config.hand)
        d = time.perf_counter()
        if k >= WARM:
            net_s.append(b - a)
            samp_s.append(c - b)
            ref_s.append(d - c)
    med = [1000 * statistics.median(v) for v in (net_s, samp_s, ref_s)]
    print(f"contacts + hand, batch 1 ({config.contact.head}, K={config.contact.samples}, "
          f"{config.contact.sampler} {config.contact.sample_steps} steps; refinement {config.hand.iters} steps): "
          f"network {med[0]:.1f} ms, sampling {med[1]:.1f} ms, refinement {med[2]:.1f} ms; sampling + refinement "
          f"{med[1] + med[2]:.0f} ms per frame (goal <= 2000), {(med[1] + med[2]) / med[0]:.1f}x the network")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default=str(REPO / "data/train5"))
    ap.add_argument("--category", default="laptop")
    ap.add_argument("--config", default=str(REPO / "recipes/model/estimator.yaml"))
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--inference", type=int, default=50, help="timed inference calls (after 5 warm-up calls)")
    ap.add_argument("--tta", type=int, default=10, help="timed TTA frames (after 2 warm-up frames); 0 skips it")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="override a config entry (repeatable), applied after --store and --threads")
    args = ap.parse_args()
    config = load_config(args.config, [f"data.dataset={args.store}", f"train.threads={args.threads}",
                                       *args.overrides])
    torch.set_num_threads(args.threads)
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.node()}, {args.threads} threads, "
          f"torch {torch.__version__}, {args.config} on {args.store} ({args.category})")
    d = config.data
    val = load_samples(d.dataset, args.category, d.val_split, version=d.version, depth=d.depth, points=d.points)
    train = load_samples(d.dataset, args.category, d.train_split, version=d.version, depth=d.depth,
                         points=d.points)
    torch.manual_seed(0)
    net = build_net(config, val.tensors["slot_valid"].shape[1]).eval()
    from contactart_data.model.data import mean_nocs_box

    box = mean_nocs_box(train)
    times = []
    for i in range(WARM + args.inference):
        x = val.tensors["points"][i % len(val): i % len(val) + 1]
        t0 = time.perf_counter()
        predict(net, x, box, config)
        if i >= WARM:
            times.append(time.perf_counter() - t0)
    print(f"inference, batch 1 ({config.method}, recovery {config.pose.recovery}): median "
          f"{1000 * statistics.median(times):.1f} ms per frame (p90 {1000 * sorted(times)[int(0.9 * len(times))]:.1f})")
    if args.tta > 0 and net.rot_head is not None:
        time_tta(net, config, val, box, args.tta, statistics.median(times))
    if net.contact is not None:
        time_contacts(net, config, val, args.inference)
    loop, bare = [], []
    torch.set_num_threads(args.threads)
    for _ in range(args.repeats):
        loop.append(time_loop(config, args.category, args.steps))
        torch.set_num_threads(args.threads)
        bare.append(time_bare(config, train, args.steps))
    ml, mb = statistics.median(loop), statistics.median(bare)
    bs = config.train.batch_size
    print(f"training loop: {bs / ml:.1f} samples/s ({1000 * ml:.0f} ms/step, batch {bs}); bare loop on the same "
          f"batches in memory: {bs / mb:.1f} samples/s ({1000 * mb:.0f} ms/step); loop / bare = {mb / ml:.3f}")
    print("per repeat (loop ms, bare ms): " + ", ".join(f"({1000 * a:.0f}, {1000 * b:.0f})"
                                                       for a, b in zip(loop, bare, strict=True)))


if __name__ == "__main__":
    main()
