"""LeRobot v3.0 export, read back by lerobot 0.4.4's own reader (tools/lerobot_check.py, in a process of its own).

The writer needs pyarrow and av (the `lerobot` extra); the check needs lerobot, installed by set-up without its
dependencies (.ci/setup.sh). Skipped without them, except under CI=true."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

if os.environ.get("CI", "").lower() != "true":
    pytest.importorskip("pyarrow", reason="the lerobot extra is not installed (pip install '.[lerobot]')")
    pytest.importorskip("av", reason="the lerobot extra is not installed (pip install '.[lerobot]')")

from contactart_data.interop.export import ExportOptions, export_dataset  # noqa: E402
from contactart_data.store import Dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _expected(store: Path, path: Path) -> dict:
    """What LeRobot must return, built from the stored arrays directly (not through the exporter): per frame
    [MANO pose, shape, trans, object qpos zero-padded], the next frame's [pose, trans], the stored RGB."""
    ds = Dataset.open(store)
    ids = ds.episode_ids()
    joints = max(len(ds.episode(e).attrs["joint_names"]) for e in ids)
    state, action, lengths, tasks, rgb = [], [], [], [], {}
    for e in ids:
        ep = ds.episode(e)
        t = ep.attrs["n_frames"]
        qpos = np.zeros((t, joints))
        qpos[:, : ep["sim/qpos"].shape[1]] = ep["sim/qpos"]
        s = np.concatenate([ep["sim/hand_pose"], np.tile(ep["sim/hand_shape"], (t, 1)), ep["sim/hand_trans"], qpos],
                           axis=1).astype(np.float32)
        hand = np.concatenate([ep["sim/hand_pose"], ep["sim/hand_trans"]], axis=1).astype(np.float32)
        state.append(s)
        action.append(np.concatenate([hand[1:], hand[-1:]]))
        lengths.append(t)
        tasks.append(f"open the {ep.attrs['category']}")
        for v in ep.view_ids():
            rgb.setdefault(f"rgb_{v}", []).append(ep[f"views/{v}/rgb"])
    want = dict(state=np.concatenate(state), action=np.concatenate(action), lengths=np.array(lengths),
                fps=ds.episode(ids[0]).attrs["fps"], tasks=np.array(tasks),
                **{k: np.concatenate(v) for k, v in rgb.items()})
    np.savez(path, **want)
    return want


def _check(out: Path, expect: Path, frames: bool) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HOME": str(out.parent / "hf-home")}
    argv = [sys.executable, str(REPO / "tools" / "lerobot_check.py"), str(out), "--expect", str(expect)]
    return subprocess.run(argv + (["--frames"] if frames else []), capture_output=True, text=True, timeout=300,
                          env=env)


def test_lerobot_reads_the_export(small_dataset, tmp_path):
    """LeRobotDatasetMetadata and LeRobotDataset read the export offline: 2 episodes, their frame counts, fps 5,
    tasks, and per frame the state and action equal to ours bit for bit and the video frames (AV1, decoded by
    torchcodec) within 0.05 mean absolute error of the stored RGB (measured 0.010)."""
    if os.environ.get("CI", "").lower() != "true":
        pytest.importorskip("lerobot", reason="lerobot's reader is not installed (.ci/setup.sh installs it)")
    out = tmp_path / "lerobot"
    export_dataset(small_dataset, out, ExportOptions(to="lerobot"), progress=False)
    want = _expected(small_dataset, tmp_path / "expected.npz")
    info = json.loads((out / "meta/info.json").read_text())
    assert info["total_frames"] == int(want["lengths"].sum()) and info["features"]["observation.state"]["shape"] == [
        want["state"].shape[1]]
    proc = _check(out, tmp_path / "expected.npz", frames=True)
    assert proc.returncode == 0, proc.stdout[-1000:] + proc.stderr[-3000:]
    assert f"episodes 2, frames {int(want['lengths'].sum())}, fps 5" in proc.stdout
    # The check can fail: one state value changed in the expectation is caught.
    bad = dict(np.load(tmp_path / "expected.npz"))
    bad["state"][3, 50] += 1e-3
    np.savez(tmp_path / "bad.npz", **bad)
    proc = _check(out, tmp_path / "bad.npz", frames=False)
    assert proc.returncode != 0 and "AssertionError" in proc.stderr


def test_interrupted_export_resumes(small_dataset, tmp_path, monkeypatch):
    """An export killed in its second episode leaves the first episode's files whole and no info.json; the
    re-run writes only the second episode and gives the same files as an uninterrupted export."""
    from contactart_data.interop import lerobot

    out, clean = tmp_path / "lr", tmp_path / "clean"
    real, calls, die = lerobot.episode_frames, [], [True]

    def counting(ep, n_joints):
        calls.append(ep.episode_id)
        if len(calls) == 2 and die[0]:
            raise KeyboardInterrupt
        return real(ep, n_joints)

    monkeypatch.setattr(lerobot, "episode_frames", counting)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(small_dataset, out, ExportOptions(to="lerobot"), progress=False)
    assert not (out / "meta/info.json").exists()
    first = out / "data/chunk-000/file-000.parquet"
    stamp = first.stat().st_mtime_ns
    die[0] = False
    calls.clear()
    summary = export_dataset(small_dataset, out, ExportOptions(to="lerobot"), progress=False)
    assert summary.resumed and len(calls) == 1 and first.stat().st_mtime_ns == stamp
    export_dataset(small_dataset, clean, ExportOptions(to="lerobot"), progress=False)
    for name in ("data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet", "meta/stats.json",
                 "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        assert (out / name).read_bytes() == (clean / name).read_bytes(), name
    assert json.loads((out / "meta/info.json").read_text()) == json.loads((clean / "meta/info.json").read_text())
    assert not (out / ".contactart-episodes").exists()
