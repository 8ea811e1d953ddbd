"""ManiSkill3 export, checked by ManiSkill's own code: its trajectory readers, its replay tool, its env API, its
renderer. Needs the `maniskill` extra (set-up installs it); skipped without it, except under CI=true."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

if os.environ.get("CI", "").lower() != "true":
    pytest.importorskip("mani_skill", reason="the maniskill extra is not installed (pip install '.[maniskill]')")

import h5py  # noqa: E402

from contactart_data.interop.export import ExportOptions, export_dataset  # noqa: E402
from contactart_data.store import Dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def exported(small_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("maniskill") / "ms"
    export_dataset(small_dataset, out, ExportOptions(to="maniskill"), progress=False)
    return out


def _make_env(doc: dict, **kwargs):
    import gymnasium as gym

    return gym.make(doc["env_info"]["env_id"], **{**doc["env_info"]["env_kwargs"], **kwargs})


def test_maniskill_readers_read_the_export(small_dataset, exported):
    """load_h5_data and ManiSkillTrajectoryDataset read every episode; lengths and values are ours."""
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset, load_h5_data
    from mani_skill.trajectory.utils import dict_to_list_of_dicts, index_dict

    ds = Dataset.open(small_dataset)
    doc = json.loads((exported / "trajectory.json").read_text())
    assert [e["contactart_episode"] for e in doc["episodes"]] == ds.episode_ids()
    with h5py.File(exported / "trajectory.h5") as f:
        for entry in doc["episodes"]:
            ep = ds.episode(entry["contactart_episode"])
            data = load_h5_data(f[f"traj_{entry['episode_id']}"])
            t = ep.attrs["n_frames"]
            assert entry["elapsed_steps"] == t - 1 == len(data["actions"])
            obj = data["env_states"]["articulations"]["object"]
            j = len(ep.attrs["joint_names"])
            assert obj.shape == (t, 13 + 2 * j) and obj.dtype == np.float32
            np.testing.assert_allclose(obj[:, 13:13 + j], ep["sim/qpos"], atol=1e-6)
            np.testing.assert_allclose(obj[:, :7], ep["sim/link_pose"][:, 0], atol=1e-6)
            hand = data["env_states"]["articulations"]["hand"]
            np.testing.assert_allclose(hand[:, 13:13 + 51], ep["sim/hand_qpos"], atol=1e-6)
            np.testing.assert_allclose(data["actions"], ep["sim/hand_qpos"][1:], atol=1e-6)
            states = dict_to_list_of_dicts(data["env_states"])
            assert len(states) == t
            mid = index_dict(data["env_states"], t // 2)
            np.testing.assert_array_equal(mid["articulations"]["object"], obj[t // 2])
            assert entry["success"] == bool(data["success"][-1])
    loaded = ManiSkillTrajectoryDataset(str(exported / "trajectory.h5"), load_count=-1)
    steps = sum(e["elapsed_steps"] for e in doc["episodes"])
    assert len(loaded) == steps
    item = loaded[0]
    first = ds.episode(doc["episodes"][0]["contactart_episode"])
    np.testing.assert_allclose(np.asarray(item["action"]), first["sim/hand_qpos"][1], atol=1e-6)


def test_replay_trajectory_tool_replays_with_env_states(exported, tmp_path):
    """ManiSkill's own replay_trajectory, --use-env-states on the CPU backend, replays the first episode and
    reaches the recorded success; with --save-traj it writes its own trajectory file."""
    work = tmp_path / "replay"
    work.mkdir()
    for name in ("trajectory.h5", "trajectory.json"):
        (work / name).write_bytes((exported / name).read_bytes())
    proc = subprocess.run(
        [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(work / "trajectory.h5"),
         "--use-env-states", "-b", "physx_cpu", "--count", "1", "--save-traj"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Replayed 1 episodes, 1/1=100.00% demos saved" in proc.stdout + proc.stderr
    replayed = work / "trajectory.state.pd_joint_pos.physx_cpu.h5"
    with h5py.File(replayed) as f, h5py.File(work / "trajectory.h5") as g:
        assert f["traj_0/actions"].shape == g["traj_0/actions"].shape
        np.testing.assert_array_equal(f["traj_0/actions"][:], g["traj_0/actions"][:])


def test_replayed_states_equal_ours(small_dataset, exported):
    """The replay loop of replay_trajectory (reset, set the first state, then step + set_state_dict per action):
    after each step the env's object qpos, object root pose and hand root (wrist) pose equal the stored ones to
    1e-6, and its "state" observation equals the exported obs."""
    import torch
    from mani_skill.trajectory.utils import dict_to_list_of_dicts

    from contactart_data.hand.layer import HandLayer
    from contactart_data.hand.resolve import load_hand_model_for

    ds = Dataset.open(small_dataset)
    doc = json.loads((exported / "trajectory.json").read_text())
    env = _make_env(doc)
    base = env.unwrapped
    model = load_hand_model_for(ds.hand_model)
    layer = HandLayer(model, dtype=torch.float64)
    try:
        with h5py.File(exported / "trajectory.h5") as f:
            for entry in doc["episodes"]:
                ep = ds.episode(entry["contactart_episode"])
                traj = f[f"traj_{entry['episode_id']}"]
                states = dict_to_list_of_dicts(traj["env_states"])
                env.reset(**entry["reset_kwargs"])
                base.set_state_dict(states[0])
                qpos, link_pose = ep["sim/qpos"], ep["sim/link_pose"]
                with torch.no_grad():
                    wrist = layer(torch.tensor(ep["sim/hand_pose"], dtype=torch.float64),
                                  torch.tensor(np.tile(ep["sim/hand_shape"], (len(qpos), 1)), dtype=torch.float64),
                                  torch.tensor(ep["sim/hand_trans"], dtype=torch.float64),
                                  return_vertices=False).transforms[:, 0].numpy()
                wrist_link = next(x for x in base.agent.robot.links if x.name == "hand_wrist")
                worst = {"qpos": 0.0, "root": 0.0, "wrist_p": 0.0, "wrist_R": 0.0, "obs": 0.0}
                for t, action in enumerate(traj["actions"][:]):
                    env.step(action)
                    base.set_state_dict(states[t + 1])
                    got_q = base.object.get_qpos().numpy()[0]
                    worst["qpos"] = max(worst["qpos"], float(np.abs(got_q - qpos[t + 1]).max()))
                    root = base.object.root_pose.raw_pose.numpy()[0]
                    worst["root"] = max(worst["root"], float(np.abs(root - link_pose[t + 1, 0]).max()))
                    m = wrist_link.pose.to_transformation_matrix().numpy()[0]
                    worst["wrist_p"] = max(worst["wrist_p"], float(np.abs(m[:3, 3] - wrist[t + 1, :3, 3]).max()))
                    worst["wrist_R"] = max(worst["wrist_R"], float(np.abs(m[:3, :3] - wrist[t + 1, :3, :3]).max()))
                    obs = base.get_obs().numpy()[0]
                    worst["obs"] = max(worst["obs"], float(np.abs(obs - traj["obs"][t + 1]).max()))
                # float32 states: qpos and positions agree to ~1e-7 (measured: 1.2e-7 at most)
                assert max(worst.values()) <= 1e-6, worst
    finally:
        env.close()


def test_maniskill_renders_the_stored_view(small_dataset, exported, tmp_path):
    """ManiSkill's renderer, its render camera placed at the first stored view's camera (tools/maniskill_frame.py,
    in a process of its own), sees object and hand where our renderer's segmentation has them, at the first and
    last frame of each episode: foreground IoU > 0.8."""
    ds = Dataset.open(small_dataset)
    doc = json.loads((exported / "trajectory.json").read_text())
    for entry in doc["episodes"]:
        out = tmp_path / f"frames{entry['episode_id']}.npz"
        proc = subprocess.run(
            [sys.executable, str(REPO / "tools" / "maniskill_frame.py"), str(exported), "--episode",
             str(entry["episode_id"]), "--frames", "0,-1", "--out", str(out)],
            capture_output=True, text=True, timeout=300,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        got = np.load(out)
        ep = ds.episode(entry["contactart_episode"])
        seg = ep[f"views/{ep.view_ids()[0]}/segmentation"]
        for image, t in zip(got["frames"], got["indices"], strict=True):
            assert image.shape[:2] == seg.shape[1:]
            ours = seg[t] > 0  # object parts and hand
            theirs = image.max(axis=2) > 0  # ManiSkill's scene has no floor: the background renders black
            iou = (ours & theirs).sum() / max((ours | theirs).sum(), 1)
            assert iou > 0.8, (entry["contactart_episode"], int(t), float(iou))


def test_export_errors_are_one_line(small_dataset, tmp_path):
    """Unknown format, an existing export without --force, a selector matching nothing: one line, exit 2; a
    re-run with --force rewrites."""
    cli = [sys.executable, "-m", "contactart_data.cli", "export", str(small_dataset)]
    out = tmp_path / "ms"
    runs = {
        "format": subprocess.run(cli + ["--to", "mujoco", "--out", str(out)], capture_output=True, text=True),
        "selector": subprocess.run(cli + ["--to", "maniskill", "--out", str(out), "--episodes", "nope-*"],
                                   capture_output=True, text=True),
    }
    assert not out.exists()
    first = subprocess.run(cli + ["--to", "maniskill", "--out", str(out)], capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    runs["exists"] = subprocess.run(cli + ["--to", "maniskill", "--out", str(out)], capture_output=True, text=True)
    for what, proc in runs.items():
        assert proc.returncode == 2, (what, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (what, proc.stderr)
    assert "mujoco" in runs["format"].stderr and "nope-*" in runs["selector"].stderr
    assert "--force" in runs["exists"].stderr
    before = (out / "trajectory.h5").stat().st_mtime_ns
    forced = subprocess.run(cli + ["--to", "maniskill", "--out", str(out), "--force"], capture_output=True, text=True)
    assert forced.returncode == 0 and (out / "trajectory.h5").stat().st_mtime_ns != before
    # A folder the exporter did not write is never deleted, even with --force.
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    proc = subprocess.run(cli + ["--to", "maniskill", "--out", str(foreign), "--force"], capture_output=True, text=True)
    assert proc.returncode == 2 and (foreign / "notes.txt").read_text() == "keep"


def test_interrupted_export_resumes(small_dataset, tmp_path, monkeypatch):
    """An export that dies after its first episode leaves no trajectory.h5; the re-run keeps the finished episode
    (same bytes) and writes the rest."""
    from contactart_data.interop import maniskill

    out = tmp_path / "ms"
    real = maniskill.episode_trajectory
    calls = []

    def dying(ep, spec):
        calls.append(ep.episode_id)
        if len(calls) == 2 and die:
            raise KeyboardInterrupt
        return real(ep, spec)

    die = True

    monkeypatch.setattr(maniskill, "episode_trajectory", dying)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(small_dataset, out, ExportOptions(to="maniskill"), progress=False)
    assert not (out / "trajectory.h5").exists() and (out / "trajectory.h5.partial").exists()
    with h5py.File(out / "trajectory.h5.partial") as f:
        assert list(f) == ["traj_0"] and f["traj_0"].attrs["complete"]
        kept = f["traj_0/actions"][:]
    first, die = calls[0], False
    calls.clear()
    summary = export_dataset(small_dataset, out, ExportOptions(to="maniskill"), progress=False)
    assert summary.resumed and first not in calls and len(calls) == 1
    with h5py.File(out / "trajectory.h5") as f:
        assert sorted(f) == ["traj_0", "traj_1"]
        np.testing.assert_array_equal(f["traj_0/actions"][:], kept)


def test_a_maniskill_env_does_not_change_our_physics(small_dataset, exported, tmp_path):
    """SAPIEN's PhysX configuration is process-global and ManiSkill sets its own when it builds an env: an episode
    recorded after a ManiSkill env in the same process is still bit-identical to one recorded before
    (contactart_data.sim.physics_scene sets SAPIEN's defaults for every scene of ours)."""
    from contactart_data.assets import generate_instance, load_asset_meta
    from contactart_data.hand.resolve import load_hand_model
    from contactart_data.record.episode import record_episode

    folder = generate_instance("trashcan", 0, tmp_path)
    meta, model = load_asset_meta(folder), load_hand_model()
    before = record_episode(folder, meta, model, 7, fps=10.0).arrays
    doc = json.loads((exported / "trajectory.json").read_text())
    env = _make_env(doc)
    env.reset(**doc["episodes"][0]["reset_kwargs"])
    env.close()
    after = record_episode(folder, meta, model, 7, fps=10.0).arrays
    assert sorted(before) == sorted(after)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)
