"""Episodes out as a ManiSkill3 trajectory file: `trajectory.h5` + `trajectory.json` in ManiSkill's layout.

Per episode k (docs/interop.md has the field-by-field mapping), with T recorded frames:

    traj_k/env_states/articulations/object  float32 [T, 13 + 2J]  root pose (x y z qw qx qy qz), root linear and
                                                                  angular velocity (0: fixed base), qpos, qvel
    traj_k/env_states/articulations/hand    float32 [T, 13 + 2H]  the same for the physical hand (H = 51)
    traj_k/actions                          float32 [T-1, H]      pd_joint_pos targets: the next frame's hand qpos
    traj_k/obs                              float32 [T, D]        the env's "state" observation of each state row
    traj_k/terminated, truncated, success   bool [T-1]            after each action (ManiSkill: terminated = success)

ManiSkill's convention is one more state row than actions (the state after reset, then one per step), so T frames
give T-1 steps. The recorded drive targets are not stored (the record stage interpolates them at the physics
rate), so the action of step t is the hand's joint positions at frame t+1: `replay_trajectory` without
`--use-env-states` then follows the recording approximately, with `--use-env-states` exactly.

The json holds `env_info` (env id `contactart_data.interop.maniskill_env:ContactArt-Replay-v1`, its kwargs, the
step limit) and `episodes` (`episode_id`, `episode_seed`, `control_mode`, `elapsed_steps`, `reset_kwargs`, plus
`contactart_episode`, the store's episode id). Each episode's asset is unpacked from the store into
`assets/<asset_id>/` beside the files; the env is given its absolute path (move the folder and re-export).

This module needs h5py only; the env itself (maniskill_env.py) needs mani_skill.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data.errors import InteropError
from contactart_data.store import Dataset, EpisodeReader

TRAJECTORY = "trajectory"
CONTROL_MODE = "pd_joint_pos"
OBS_MODE = "state"
ENV_ENTRY = "contactart_data.interop.maniskill_env:ContactArt-Replay-v1"
MAX_EPISODE_STEPS = 100_000
# ManiSkill seeds numpy's legacy RandomState, which takes seeds below 2**32; our seeds are 63-bit.
_SEED_MOD = 2**31


def _import_h5py():
    try:
        import h5py
    except ImportError:
        raise InteropError("ManiSkill export needs h5py: pip install 'contactart-data[maniskill]'") from None
    return h5py


def episode_spec(ds: Dataset, ep: EpisodeReader, asset_dir: Path) -> dict[str, Any]:
    """The env's episode spec (maniskill_env.py's docstring) for a stored episode whose asset is at asset_dir."""
    a = ep.attrs
    meta = ds.asset_meta(a["asset_id"])
    spec: dict[str, Any] = {
        "asset_dir": str(Path(asset_dir).resolve()),
        "urdf": meta["urdf"],
        "joint_names": list(a["joint_names"]),
        "rest_qpos": dict(meta.get("rest_qpos", {})),
        "target_joint": a.get("target_joint"),
        "qlimits": np.asarray(a.get("qlimits", []), dtype=np.float64).tolist(),
        "min_opening": float(a.get("qa", {}).get("config", {}).get("min_opening", 0.2)),
        "hand_shape": np.asarray(ep["sim/hand_shape"], dtype=np.float64).tolist(),
        "hand_model": a.get("hand_model") or ds.hand_model,
    }
    views = ep.view_ids()
    if views:
        v = ep.view_attrs(views[0])
        spec["camera"] = {k: v[k] for k in ("intrinsics", "extrinsics", "width", "height")}
    return spec


def _opening(qpos: np.ndarray, spec: dict[str, Any]) -> np.ndarray:
    """Fraction of its range the target joint has opened, per frame: record/qa.py's NOT_OPENED rule."""
    if spec.get("target_joint") not in spec["joint_names"]:
        return np.zeros(len(qpos))
    j = spec["joint_names"].index(spec["target_joint"])
    lo, hi = np.asarray(spec["qlimits"], dtype=np.float64).reshape(-1, 2)[j]
    return (qpos[:, j] - lo) / max(hi - lo, 1e-6)


def episode_trajectory(ep: EpisodeReader, spec: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of one traj_k group (module docstring), from the stored episode."""
    a = ep.attrs
    if not ep.has_array("sim/hand_qpos"):
        raise InteropError(
            f"episode {ep.episode_id} has no sim/hand_qpos (not recorded with the physical hand): "
            "ManiSkill needs the hand's joint state"
        )
    names = ["sim/link_pose", "sim/qpos", "sim/hand_qpos"] + (["sim/qvel"] if ep.has_array("sim/qvel") else [])
    arr = ep.read_arrays(names)
    t = int(a["n_frames"])
    if t < 2:
        raise InteropError(f"episode {ep.episode_id} has {t} frame(s): a ManiSkill trajectory needs 2 or more")
    qpos = np.asarray(arr["sim/qpos"], dtype=np.float64)
    qvel = np.asarray(arr.get("sim/qvel", np.zeros_like(qpos)), dtype=np.float64)
    hand_q = np.asarray(arr["sim/hand_qpos"], dtype=np.float64)
    # Hand joint velocities are not stored: the backward difference over a frame (0 at the first frame).
    hand_v = np.zeros_like(hand_q)
    hand_v[1:] = (hand_q[1:] - hand_q[:-1]) * float(a["fps"])
    root = np.asarray(arr["sim/link_pose"], dtype=np.float64)[:, 0]  # the object's root link, world frame
    zeros6 = np.zeros((t, 6))
    hand_root = np.tile([0.0, 0, 0, 1, 0, 0, 0], (t, 1))  # SimHand's base sits at the world origin
    obj_state = np.concatenate([root, zeros6, qpos, qvel], axis=1)
    hand_state = np.concatenate([hand_root, zeros6, hand_q, hand_v], axis=1)
    success = _opening(qpos, spec)[1:] >= spec["min_opening"]
    truncated = np.zeros(t - 1, dtype=bool)
    truncated[-1] = not success[-1]  # the recording ended: a time limit, unless it ended in success
    # The env's "state" observation: agent qpos, qvel, then extra (object root pose, qpos, qvel), as ManiSkill
    # flattens {"agent": ..., "extra": ...} (checked against the env in tests/test_interop_maniskill.py).
    obs = np.concatenate([hand_q, hand_v, root, qpos, qvel], axis=1)
    return {
        "env_states/articulations/object": obj_state.astype(np.float32),
        "env_states/articulations/hand": hand_state.astype(np.float32),
        "actions": hand_q[1:].astype(np.float32),
        "obs": obs.astype(np.float32),
        "terminated": success.copy(),
        "truncated": truncated,
        "success": success,
    }


def _episode_entry(k: int, ep: EpisodeReader, spec: dict[str, Any], success: bool) -> dict[str, Any]:
    """The json's episodes[k]; `success` is the traj group's last success value."""
    seed = int(ep.attrs["seed"]) % _SEED_MOD
    return {
        "episode_id": k,
        "episode_seed": seed,
        "control_mode": CONTROL_MODE,
        "elapsed_steps": int(ep.attrs["n_frames"]) - 1,
        "success": bool(success),  # read by success_only loaders
        "reset_kwargs": {"seed": seed, "options": {"reconfigure": True, "episode": spec}},
        "contactart_episode": ep.episode_id,
        "contactart_seed": int(ep.attrs["seed"]),
    }


def export_maniskill(
    ds: Dataset, episode_ids: list[str], out: Path, *, progress: Any = None
) -> dict[str, Any]:
    """Write out/trajectory.h5 + out/trajectory.json (+ out/assets/) for `episode_ids`; resumes a partial export.

    Episodes go into out/trajectory.h5.partial one traj group at a time, each marked complete when written, so a
    re-run keeps the finished ones; the json is written last and both files take their final names together.
    `progress(episode_id)` is called after each episode. Returns the json document."""
    h5py = _import_h5py()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    readers = [ds.episode(e) for e in episode_ids]
    rates = {(float(r.attrs["fps"]), float(r.attrs["sim_hz"])) for r in readers}
    if len(rates) > 1:
        raise InteropError(
            f"episodes record at different rates (fps, sim_hz) {sorted(rates)}: one ManiSkill file has one "
            "control rate; export them separately (--episodes)"
        )
    fps, sim_hz = rates.pop()
    if abs(sim_hz / fps - round(sim_hz / fps)) > 1e-9 or fps != int(fps) or sim_hz != int(sim_hz):
        raise InteropError(f"ManiSkill needs integer rates with sim_freq a multiple of control_freq: "
                           f"fps {fps}, sim_hz {sim_hz}")
    partial = out / f"{TRAJECTORY}.h5.partial"
    entries = []
    with h5py.File(partial, "a") as f:
        for k, ep in enumerate(readers):
            asset_dir = ds.export_asset(ep.attrs["asset_id"], out / "assets")
            spec = episode_spec(ds, ep, asset_dir)
            name = f"traj_{k}"
            g = f.get(name)
            if g is not None and g.attrs.get("contactart_episode") == ep.episode_id and g.attrs.get("complete"):
                entries.append(_episode_entry(k, ep, spec, g["success"][-1]))
                if progress:
                    progress(ep.episode_id)
                continue
            arrays = episode_trajectory(ep, spec)
            if g is not None:
                del f[name]
            g = f.create_group(name)
            g.attrs["contactart_episode"] = ep.episode_id
            for key, value in arrays.items():
                g.create_dataset(key, data=value)
            g.attrs["complete"] = True
            f.flush()
            entries.append(_episode_entry(k, ep, spec, arrays["success"][-1]))
            if progress:
                progress(ep.episode_id)
        for name in [n for n in f if n.startswith("traj_") and int(n[5:]) >= len(readers)]:
            del f[name]  # left over from an earlier, longer selection
    doc = {
        "env_info": {
            "env_id": ENV_ENTRY,
            "env_kwargs": {
                "episode": entries[0]["reset_kwargs"]["options"]["episode"],
                "sim_freq": int(sim_hz),
                "control_freq": int(fps),
                "obs_mode": OBS_MODE,
                "control_mode": CONTROL_MODE,
                "reward_mode": "sparse",
                "sim_backend": "physx_cpu",
                "render_mode": "rgb_array",
            },
            "max_episode_steps": MAX_EPISODE_STEPS,
        },
        "source": {"dataset": str(ds.path), "snapshot": ds.snapshot_id, "format": "contactart-data"},
        "episodes": entries,
    }
    tmp_json = out / f"{TRAJECTORY}.json.partial"
    tmp_json.write_text(json.dumps(doc, indent=1))
    os.replace(partial, out / f"{TRAJECTORY}.h5")
    os.replace(tmp_json, out / f"{TRAJECTORY}.json")
    return doc
