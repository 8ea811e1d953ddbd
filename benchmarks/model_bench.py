"""Model speed: inference per frame at batch 1, and the training loop against a bare loop in the same run.

    .venv/bin/python benchmarks/model_bench.py [--store data/train5] [--category laptop] [--config
        recipes/model/estimator.yaml] [--steps 40] [--repeats 3] [--threads 2] [--inference 50] [--set KEY=VALUE ...]

- **Inference**: `predict` (network + pose recovery + boxes, the config's recovery) on one cloud of the val
  split at a time, median over --inference clouds after 5 warm-up calls.
- `--set` overrides a config entry as `contactart train --set` does (e.g. `data.train_split=all
  data.points=256 train.batch_size=4` for a smoke run on a small store).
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
from contactart_data.model.data import load_samples  # noqa: E402
from contactart_data.model.estimator import build_net, pose_loss, predict  # noqa: E402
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
        loss, _ = pose_loss(net(b["points"]), b, config.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (time.perf_counter() - start) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default=str(REPO / "data/train5"))
    ap.add_argument("--category", default="laptop")
    ap.add_argument("--config", default=str(REPO / "recipes/model/estimator.yaml"))
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--inference", type=int, default=50, help="timed inference calls (after 5 warm-up calls)")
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
