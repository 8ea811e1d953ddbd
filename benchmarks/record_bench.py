"""Record benchmark: episodes per minute and real-time factor per category, against bare `scene.step()`.

Run: .venv/bin/python benchmarks/record_bench.py [--episodes 3] [--categories laptop,drawer,...]
Two baselines, in the same run, for the same number of steps: "bare" steps the same scene (object + physical hand,
same sim rate) with the hand at rest, no operator, no read-back and no recording; "replay" drives the hand through
the episode's own joint targets (captured while recording), set on the 51 drives before each step, and nothing
else. Figures are medians over the episodes.

--clock cpu times everything (the episode too) by the process's CPU time instead of the wall clock: on a machine
shared with other work a wall-clock ratio moves with the neighbours' load (2026-12-24: 0.12-0.39 between runs of
the same tree), CPU time much less. Run it with OMP_NUM_THREADS=1 so that CPU time is one core's time.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time

import numpy as np

from contactart_data.assets import generate_instance, load_asset_meta
from contactart_data.hand import load_hand_model
from contactart_data.hand.sim_hand import SimHand
from contactart_data.record.episode import record_episode
from contactart_data.record.scene import GRASP_GAINS, PRESS_GAINS, RecordScene


def replay(scene: RecordScene, targets: list[np.ndarray], clock=time.perf_counter) -> float:
    """Steps/s of the engine doing the episode's motion: the hand teleported to the first target, then each
    later target set on the 51 drives (one call each) and one physics step, with nothing else."""
    hand = scene.hand
    hand.articulation.set_qpos(targets[0].astype(np.float32))
    joints = [hand.joints[n] for n in hand.joint_order]
    t = clock()
    for q in targets[1:]:
        for joint, value in zip(joints, q.tolist(), strict=True):
            joint.set_drive_target(value)
        scene.scene.step()
    return (len(targets) - 1) / (clock() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--categories", default="laptop,drawer,safe,microwave,trashcan")
    parser.add_argument("--sim-hz", type=float, default=240.0)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="wall: perf_counter; cpu: this process's CPU time (steadier on a loaded machine)")
    args = parser.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    model = load_hand_model()
    print(f"record_bench  {time.strftime('%Y-%m-%d')}  {platform.node()}  {os.cpu_count()} cpus  "
          f"sim {args.sim_hz:.0f} Hz, record 15 fps, median of {args.episodes} episodes per category, "
          f"{args.clock} clock, load {os.getloadavg()[0]:.1f}")
    # Two baselines, in the same run: "bare" steps the same scene with the hand at rest and no drive targets (the
    # baseline of every figure before 2026-12-21: bodies at rest cost PhysX less), "replay" drives the hand
    # through the episode's own joint targets, one set per physics step, captured while recording.
    print(f"{'category':10s} {'ep/min':>7s} {'RTF':>6s} {'record steps/s':>15s} {'bare steps/s':>13s} {'ratio':>6s} "
          f"{'replay steps/s':>15s} {'ratio':>6s}")
    captured: list[np.ndarray] = []
    apply_target = SimHand._apply_target

    def capturing(self, q):
        captured.append(np.array(q, dtype=np.float64))
        apply_target(self, q)

    SimHand._apply_target = capturing
    with tempfile.TemporaryDirectory() as tmp:
        for category in args.categories.split(","):
            rows = []
            for k in range(args.episodes):
                folder = generate_instance(category, k, tmp)
                meta = load_asset_meta(folder)
                captured.clear()
                t = clock()
                ep = record_episode(folder, meta, model, 1000 + k, sim_hz=args.sim_hz)
                seconds = clock() - t  # = ep.wall_seconds (+ the result's assembly) on the wall clock
                targets = list(captured)
                gains = PRESS_GAINS if ep.attrs["operator"].get("grasp") == "press" else GRASP_GAINS
                steps = round(ep.sim_seconds * args.sim_hz)
                scene = RecordScene(folder, meta, model, ep.arrays["sim/hand_shape"], args.sim_hz)
                t = clock()
                scene.step(steps)
                bare = steps / (clock() - t)
                scene = RecordScene(folder, meta, model, ep.arrays["sim/hand_shape"], args.sim_hz, gains=gains)
                replayed = replay(scene, targets, clock)
                rows.append((60.0 / seconds, ep.sim_seconds / seconds, steps / seconds, bare, replayed))
            med = [statistics.median(r[i] for r in rows) for i in range(5)]
            print(f"{category:10s} {med[0]:7.1f} {med[1]:6.2f} {med[2]:15.0f} {med[3]:13.0f} {med[2] / med[3]:6.2f} "
                  f"{med[4]:15.0f} {med[2] / med[4]:6.2f}")


if __name__ == "__main__":
    main()
