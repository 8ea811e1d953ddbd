"""Record benchmark: episodes per minute and real-time factor per category, against bare `scene.step()`.

Run: .venv/bin/python benchmarks/record_bench.py [--episodes 3] [--categories laptop,drawer,...]
The baseline steps the same scene (object + physical hand, same sim rate) with no operator, no read-back and no
recording, for the same number of steps, in the same run. Figures are medians over the episodes.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time

from contactart_data.assets import generate_instance, load_asset_meta
from contactart_data.hand import load_hand_model
from contactart_data.record.episode import record_episode
from contactart_data.record.scene import RecordScene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--categories", default="laptop,drawer,safe,microwave,trashcan")
    parser.add_argument("--sim-hz", type=float, default=240.0)
    args = parser.parse_args()
    model = load_hand_model()
    print(f"record_bench  {time.strftime('%Y-%m-%d')}  {platform.node()}  {os.cpu_count()} cpus  "
          f"sim {args.sim_hz:.0f} Hz, record 15 fps, median of {args.episodes} episodes per category")
    print(f"{'category':10s} {'ep/min':>7s} {'RTF':>6s} {'record steps/s':>15s} {'bare steps/s':>13s} {'ratio':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        for category in args.categories.split(","):
            rows = []
            for k in range(args.episodes):
                folder = generate_instance(category, k, tmp)
                meta = load_asset_meta(folder)
                ep = record_episode(folder, meta, model, 1000 + k, sim_hz=args.sim_hz)
                steps = round(ep.sim_seconds * args.sim_hz)
                scene = RecordScene(folder, meta, model, ep.arrays["sim/hand_shape"], args.sim_hz)
                t = time.perf_counter()
                scene.step(steps)
                bare = steps / (time.perf_counter() - t)
                rows.append((60.0 / ep.wall_seconds, ep.sim_seconds / ep.wall_seconds, steps / ep.wall_seconds, bare))
            med = [statistics.median(r[i] for r in rows) for i in range(4)]
            print(f"{category:10s} {med[0]:7.1f} {med[1]:6.2f} {med[2]:15.0f} {med[3]:13.0f} {med[2] / med[3]:6.2f}")


if __name__ == "__main__":
    main()
