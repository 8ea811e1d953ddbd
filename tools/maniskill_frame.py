"""Render frames of an exported ManiSkill trajectory with ManiSkill's own renderer and camera.

    python tools/maniskill_frame.py EXPORT_DIR --episode 0 --frames 0,-1 --out frames.npz [--png docs/img/x.png]

Builds the env the json names (contactart_data.interop.maniskill_env), resets it to the episode, sets each chosen
env state (the stored state of that frame, as `replay_trajectory --use-env-states` does) and renders the human
render camera (the episode's first stored view, when it has one). Writes the frames as uint8 [F, H, W, 3] to
--out and, with --png, the last one as an image. Run it in a process of its own: a process that already renders
with contactart's renderer cannot open a second SAPIEN render device (maniskill_env._render_backend).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import torch
from mani_skill.trajectory.utils import dict_to_list_of_dicts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("export", type=Path, help="folder written by `contactart export --to maniskill`")
    parser.add_argument("--episode", type=int, default=0, help="traj index in trajectory.h5")
    parser.add_argument("--frames", default="0,-1", help="comma-separated frame indices (negative from the end)")
    parser.add_argument("--out", type=Path, required=True, help=".npz for the frames")
    parser.add_argument("--png", type=Path, help="also write the last frame as a PNG")
    args = parser.parse_args()
    doc = json.loads((args.export / "trajectory.json").read_text())
    entry = next(e for e in doc["episodes"] if e["episode_id"] == args.episode)
    env = gym.make(doc["env_info"]["env_id"], **{**doc["env_info"]["env_kwargs"], "render_mode": "rgb_array"})
    try:
        env.reset(**entry["reset_kwargs"])
        with h5py.File(args.export / "trajectory.h5") as f:
            states = dict_to_list_of_dicts(f[f"traj_{args.episode}/env_states"])
        picks = [int(x) % len(states) for x in args.frames.split(",")]
        images = []
        for t in picks:
            env.unwrapped.set_state_dict(states[t])
            image = env.render()
            images.append((image.numpy() if isinstance(image, torch.Tensor) else np.asarray(image))[0])
    finally:
        env.close()
    np.savez(args.out, frames=np.stack(images).astype(np.uint8), indices=np.asarray(picks))
    if args.png:
        import imageio.v3 as iio

        args.png.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(args.png, images[-1])
    print(f"rendered frames {picks} of traj_{args.episode} -> {args.out}")


if __name__ == "__main__":
    main()
