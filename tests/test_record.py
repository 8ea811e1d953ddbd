"""The record stage with real SAPIEN physics: determinism, QA, trajectories, the store, resume."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from store_fixtures import assert_stores_identical

from contactart_data.assets import generate_instance, load_asset_meta
from contactart_data.errors import ContactArtError
from contactart_data.hand import load_hand_model
from contactart_data.record import qa
from contactart_data.record.episode import record_episode
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.record.trajectory import Trajectory, TrajectoryError, load_trajectory, save_trajectory
from contactart_data.store import Dataset, validate

REPO = Path(__file__).resolve().parents[1]
EXE = str(REPO / ".venv" / "bin" / "contactart")


@pytest.fixture(scope="module")
def hand_model():
    return load_hand_model()


@pytest.fixture(scope="module")
def laptop(tmp_path_factory):
    folder = generate_instance("laptop", 3, tmp_path_factory.mktemp("assets"))
    return folder, load_asset_meta(folder)


@pytest.fixture(scope="module")
def drawer(tmp_path_factory):
    folder = generate_instance("drawer", 3, tmp_path_factory.mktemp("assets"))  # four drawers with bars
    return folder, load_asset_meta(folder)


def _opening(ep) -> float:
    q = ep.arrays["sim/qpos"]
    lim = np.asarray(ep.attrs["qlimits"])
    j = ep.attrs["joint_names"].index(ep.attrs["target_joint"])
    return float((q[:, j].max() - lim[j, 0]) / (lim[j, 1] - lim[j, 0]))


def test_same_seed_gives_identical_arrays(laptop, hand_model):
    folder, meta = laptop
    a = record_episode(folder, meta, hand_model, 11)
    b = record_episode(folder, meta, hand_model, 11)
    assert a.arrays.keys() == b.arrays.keys()
    for name in a.arrays:
        assert a.arrays[name].dtype == b.arrays[name].dtype
        assert np.array_equal(a.arrays[name], b.arrays[name]), name
    c = record_episode(folder, meta, hand_model, 12)
    assert not np.array_equal(a.arrays["sim/hand_trans"], c.arrays["sim/hand_trans"])


def _rates(episodes) -> dict:
    passed = [ep for ep in episodes if not ep.reasons]
    contact = []
    for ep in passed:
        has = np.diff(ep.arrays["sim/contact_offsets"]) > 0
        grasp = int((ep.attrs["operator"]["approach_time"] + ep.attrs["operator"]["close_time"]) * ep.attrs["fps"])
        contact.append(has[grasp:].mean())
    return {
        "pass": len(passed) / len(episodes),
        "opened": min((_opening(ep) for ep in passed), default=0.0),
        "contact": min(contact, default=0.0),
        "contact_mean": float(np.mean(contact)) if contact else 0.0,
        "contact_se": float(np.std(contact, ddof=1) / np.sqrt(len(contact))) if len(contact) > 1 else 0.0,
    }


@pytest.mark.parametrize("category", ["laptop", "drawer", "safe", "microwave", "trashcan"])
def test_scripted_success_per_category(category, hand_model, tmp_path):
    """The narrow operator (every dataset before issue 16) against fixed thresholds, then the wide operator on the
    same instances and seeds against the same pass and opening thresholds, and against the narrow one's contact
    share: its grasps vary more, but must not hold on worse than the narrow one's mean share by more than two
    standard errors. (Not the narrow one's per-episode >= 0.3: on the trashcan's lid bar both varieties have
    episodes that lose the hook mid-lift, narrow 0.06 and wide 0.11 at worst over seeds 1000-1005 and
    3000-3005, 10/12 passing each, mean shares 0.65 and 0.59; the fixed seeds here hit one only for wide.)"""
    folders = [generate_instance(category, index, tmp_path) for index in range(6)]
    episodes = {v: [record_episode(f, load_asset_meta(f), hand_model, 1000 + i, variety=v)
                    for i, f in enumerate(folders)] for v in ("narrow", "wide")}
    rates, wide = _rates(episodes["narrow"]), _rates(episodes["wide"])
    print(f"{category}: narrow {rates}, wide {wide}")
    assert rates["pass"] >= 0.8, rates  # at least 80% of scripted episodes pass QA
    assert rates["opened"] >= 0.5, rates  # every passing episode opens its target to half its range
    assert rates["contact"] >= 0.3, rates  # hand-object contacts in at least 30% of frames after the grasp
    assert wide["pass"] >= 0.8, wide
    assert wide["opened"] >= 0.5, wide
    # Not worse beyond noise: 6 episodes a variety leave a standard error of ~0.1 on a mean share.
    se = np.hypot(rates["contact_se"], wide["contact_se"])
    assert wide["contact_mean"] >= rates["contact_mean"] - 2 * se, (wide, rates)


@pytest.mark.parametrize(
    "object_id, category",
    [("10211", "laptop"), ("40147", "drawer"), ("7310", "microwave")],
)
def test_scripted_on_partnet_objects(object_id, category, partnet_dir, hand_model, tmp_path):
    from contactart_data.assets import import_partnet

    folder = import_partnet(partnet_dir / object_id, tmp_path)
    meta = load_asset_meta(folder)
    assert meta["category"] == category
    episodes = [record_episode(folder, meta, hand_model, 2000 + k) for k in range(5)]
    rates = _rates(episodes)
    print(f"partnet {object_id}: {rates}")
    assert rates["pass"] >= 0.8, rates
    assert rates["opened"] >= 0.5, rates
    assert rates["contact"] >= 0.3, rates


def test_wide_variety_params_and_geometry(drawer, hand_model):
    """The wide operator draws what the narrow one keeps fixed, and its operator applies each as documented:
    the grasp point moves along the bar by offset x bar length, the hand turns by roll about the approach, the
    finger flexion scales; the narrow operator's attributes carry none of the wide fields."""
    import torch

    from contactart_data.conventions.frames import axis_angle_to_matrix
    from contactart_data.hand.layer import HandLayer
    from contactart_data.record import scripted

    folder, meta = drawer
    narrow = scripted.sample_params(meta, np.random.default_rng(3), folder)
    assert narrow.variety == "narrow" and not set(scripted.WIDE_FIELDS) & set(narrow.as_dict())
    wide = [scripted.sample_params(meta, np.random.default_rng(s), folder, "wide") for s in range(40)]
    assert all(w.as_dict()["variety"] == "wide" for w in wide)
    offsets = np.array([w.grasp_offset for w in wide])
    rolls = np.degrees([w.wrist_roll for w in wide])
    assert np.abs(offsets).max() <= 0.35 and offsets.std() > 0.1, offsets
    assert np.abs(rolls).max() <= 20 and rolls.std() > 5, rolls
    with pytest.raises(ValueError, match="unknown variety 'odd'"):
        scripted.sample_params(meta, np.random.default_rng(0), folder, "odd")
    # The operator built from one draw with one wide field at a time set: each moves what it documents.
    layer = HandLayer(hand_model, dtype=torch.float64)

    def keypoints(pose, trans):
        out = layer(torch.tensor(pose[None]), trans=torch.tensor(trans[None]), return_vertices=False)
        return out.keypoints[0].numpy()

    rest_wrist = layer(torch.zeros(1, 48, dtype=torch.float64), return_vertices=False).joints[0, 0].numpy()
    base = scripted.ScriptedParams(**{**wide[0].__dict__, "grasp_offset": 0.0, "wrist_roll": 0.0,
                                      "wrist_pitch": 0.0, "finger_flex": 1.0})

    def operator(**change):
        return scripted.ScriptedOperator(meta, scripted.ScriptedParams(**{**base.__dict__, **change}), keypoints,
                                         rest_wrist)

    op0 = operator()
    target = next(p for p in meta["parts"] if p["link"] == base.target_link)["interaction_target"]
    extents, approach = np.asarray(target["extents"]), np.asarray(target["approach"])
    bar = np.eye(3)[int(np.argmax(extents * (1 - np.abs(approach))))]
    moved = operator(grasp_offset=0.3).grasp_trans - op0.grasp_trans
    np.testing.assert_allclose(moved, bar * 0.3 * float(extents @ bar), atol=1e-9)
    rolled = operator(wrist_roll=0.25)
    np.testing.assert_allclose(rolled.rotation @ op0.rotation.T, axis_angle_to_matrix(approach, 0.25), atol=1e-9)
    flex = operator(finger_flex=0.8).finger_pose(1.0)
    assert np.linalg.norm(flex) < np.linalg.norm(op0.finger_pose(1.0))  # less curl: smaller angles
    with pytest.raises(ContactArtError, match="unknown variety='odd'"):
        RecordOptions(variety="odd").check()
    with pytest.raises(ContactArtError, match="scripted operator's"):
        RecordOptions(variety="wide", operator="trajectory", input="t.npz").check()


def test_wide_episodes_sit_beside_narrow_ones(tmp_path):
    """One store holds both varieties: a wide episode has its own id and seed, and records its variety."""
    path = tmp_path / "ds"
    record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, keep_failed=True), instances=[0],
                   progress=False)
    summary = record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, keep_failed=True,
                                                           variety="wide"), instances=[0], progress=False)
    assert (summary.skipped, summary.written) == (0, 1)
    ds = Dataset.open(path)
    ids = sorted(ds.episode_ids())
    assert len(ids) == 2 and ids[1].endswith("-scripted-wide-e000") and ids[0].endswith("-scripted-e000"), ids
    ops = [ds.episode(e).attrs["operator"] for e in ids]
    assert "variety" not in ops[0] and ops[1]["variety"] == "wide", ops
    assert ops[0]["approach_time"] != ops[1]["approach_time"]
    validate(path)  # the episode schema knows the variety


def _planted(meta, hand_model, folder, poses, trans, target=None):
    ts = np.arange(len(trans)) / 15.0
    traj = Trajectory(ts, poses.astype(np.float32), trans.astype(np.float32))
    return record_episode(folder, meta, hand_model, 0, operator="trajectory", trajectory=traj)


def test_qa_flags_hand_inside_object(laptop, hand_model):
    folder, meta = laptop
    lo, hi = np.asarray(meta["bbox"]["min"]), np.asarray(meta["bbox"]["max"])
    centre = (lo + hi) / 2
    n = 20
    trans = np.tile(centre - [0.09, 0, 0], (n, 1))  # palm and fingers buried in the closed laptop
    ep = _planted(meta, hand_model, folder, np.zeros((n, 48)), trans)
    assert qa.INIT_PENETRATION in ep.reasons


def test_qa_flags_trajectory_leaving_workspace(laptop, hand_model):
    folder, meta = laptop
    n = 30
    trans = np.linspace([0.6, 0.0, 0.2], [3.0, 0.0, 0.2], n)
    ep = _planted(meta, hand_model, folder, np.zeros((n, 48)), trans)
    assert qa.OUT_OF_BOUNDS in ep.reasons
    assert qa.NEVER_REACHED in ep.reasons


def test_qa_flags_wrong_drawer(drawer, hand_model):
    folder, meta = drawer
    # Script a pull on drawer_1 but judge the episode as if drawer_0 were the target.
    from contactart_data.record import scripted

    params = scripted.sample_params(meta, np.random.default_rng(0))
    params = scripted.ScriptedParams(**{**params.__dict__, "target_link": "drawer_1", "opening": 0.8})
    ep = record_episode(folder, meta, hand_model, 0, scripted_params=params)
    assert _opening(ep) > 0.5, "the planted pull must really move drawer_1"
    joints = ep.attrs["joint_names"]
    q = ep.arrays["sim/qpos"]
    reasons = qa.check_episode(
        q, np.asarray(ep.attrs["qlimits"]), joints.index("drawer_0_slide"), ep.arrays["sim/hand_keypoints"],
        (np.asarray(meta["bbox"]["min"]), np.asarray(meta["bbox"]["max"])), ep.arrays["sim/contact_offsets"],
        ep.arrays["sim/contact_separation"], ep.arrays["sim/contact_links"], {ep.attrs["link_names"].index("drawer_0")},
    )
    assert qa.ACCIDENTAL_TOUCH in reasons


def test_qa_flags_target_not_opened(hand_model, tmp_path):
    """A planted failure: the scripted operator grasps the microwave door but pulls it to 8% of its range (it
    swings on to ~15%), under the default QAConfig.min_opening (20%): target_not_opened, and only that. The
    same episode with its sampled opening (60-90%) passes. (A laptop lid pulled to 8% swings on to 80%.)"""
    from contactart_data.record import scripted

    folder = generate_instance("microwave", 0, tmp_path)
    meta = load_asset_meta(folder)
    params = scripted.sample_params(meta, np.random.default_rng(0), folder)
    short = record_episode(folder, meta, hand_model, 0,
                           scripted_params=scripted.ScriptedParams(**{**params.__dict__, "opening": 0.08}))
    opened = _opening(short)
    print(f"planted short pull: opened {opened:.3f} of the range, reasons {short.reasons}")
    assert opened < qa.QAConfig().min_opening
    assert short.reasons == [qa.NOT_OPENED], short.reasons
    assert short.attrs["qa"]["passed"] is False and short.attrs["qa"]["reasons"] == [qa.NOT_OPENED]
    full = record_episode(folder, meta, hand_model, 0, scripted_params=params)
    assert _opening(full) >= 0.5 and not full.reasons, (_opening(full), full.reasons)


def _failing_first_tries(monkeypatch, failing: int) -> list[int]:
    """Plant a QA failure: the first `failing` record_episode calls of the stage judge with a min_opening no
    episode reaches (target_not_opened); later calls use the default QAConfig. Returns the seeds tried."""
    import contactart_data.record.stage as stage

    real, seeds = stage.record_episode, []

    def record(*args, **kwargs):
        seeds.append(args[3])
        if len(seeds) <= failing:
            kwargs["qa_config"] = qa.QAConfig(min_opening=1.5)
        return real(*args, **kwargs)

    monkeypatch.setattr(stage, "record_episode", record)
    return seeds


def test_rejected_episodes_are_retried_then_dropped(tmp_path, monkeypatch):
    """The default path (no keep_failed): an episode that fails QA is recorded again with the next seed, and the
    first passing try is stored with its attempt number; one that fails every try is rejected: not stored, no
    commit, its reasons counted; a re-run records it (rejected episodes are not skipped as done)."""
    path = tmp_path / "ds"
    seeds = _failing_first_tries(monkeypatch, failing=1)
    first = record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1), progress=False)
    assert (first.written, first.passed, first.rejected, first.attempts) == (1, 1, 0, 2), first
    assert first.reasons == {qa.NOT_OPENED: 1}
    assert seeds == [seeds[0], seeds[0] + 1]  # the retry takes the next seed
    ds = Dataset.open(path)
    (eid,) = ds.episode_ids()
    attrs = ds.episode(eid).attrs
    assert attrs["attempt"] == 1 and attrs["seed"] == seeds[1] and attrs["qa"]["passed"], attrs["qa"]
    assert attrs["qa"]["config"]["min_opening"] == qa.QAConfig().min_opening  # the passing try's own QA

    before = ds.snapshot_id
    seeds = _failing_first_tries(monkeypatch, failing=2)
    opts = RecordOptions(episodes_per_instance=2, max_attempts=2)
    second = record_dataset(path, "laptop", opts, progress=False)
    assert (second.skipped, second.written, second.rejected, second.attempts) == (1, 0, 1, 2), second
    assert second.reasons == {qa.NOT_OPENED: 2}
    assert len(seeds) == 2 and seeds[1] == seeds[0] + 1
    after = Dataset.open(path)
    assert after.episode_ids() == [eid] and after.snapshot_id == before  # nothing of the rejected episode
    validate(path)
    monkeypatch.undo()
    third = record_dataset(path, "laptop", opts, progress=False)
    assert (third.skipped, third.written, third.attempts) == (1, 1, 1), third
    assert len(Dataset.open(path).episode_ids()) == 2


@pytest.mark.parametrize(
    "content, message",
    [
        ({"timestamps": [0, 1]}, "missing key 'hand_pose'"),
        ({"timestamps": [0, 1], "hand_pose": np.zeros((2, 45)), "hand_trans": np.zeros((2, 3))},
         r"hand_pose has shape \[2, 45\], expected \[2, 48\]"),
        ({"timestamps": [0, 1], "hand_pose": np.full((2, 48), np.nan), "hand_trans": np.zeros((2, 3))},
         "hand_pose holds 96 NaN"),
        ({"timestamps": [0, 1, 1], "keypoints": np.zeros((3, 21, 3))}, "timestamps not increasing at frame 2"),
        ({"timestamps": [0, 1], "hand_pose": np.zeros((2, 48))}, "missing key 'hand_trans'"),
    ],
)
def test_bad_trajectory_files(tmp_path, content, message):
    for suffix in (".npz", ".json"):
        path = tmp_path / f"traj{suffix}"
        if suffix == ".npz":
            np.savez(path, **{k: np.asarray(v) for k, v in content.items()})
        else:
            path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in content.items()}).replace("NaN", "NaN"))
        with pytest.raises(TrajectoryError, match=message):
            load_trajectory(path)


def test_bad_trajectory_leaves_store_unchanged(tmp_path):
    ds_path = tmp_path / "ds"
    Dataset.create(ds_path)
    before = Dataset.open(ds_path).snapshot_id
    bad = tmp_path / "bad.npz"
    np.savez(bad, timestamps=[0.0, 0.1], hand_pose=np.zeros((2, 48)), hand_trans=np.full((2, 3), np.inf))
    res = subprocess.run([EXE, "record", str(ds_path), "--category", "laptop", "--operator", "trajectory",
                          "--input", str(bad)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert "hand_trans holds 6 NaN or infinite values" in res.stderr
    assert "Traceback" not in res.stderr
    assert Dataset.open(ds_path).snapshot_id == before


def test_trajectory_round_trip_and_replay(tmp_path, laptop, hand_model):
    folder, meta = laptop
    ep = record_episode(folder, meta, hand_model, 5)
    traj = Trajectory(ep.arrays["sim/time"], ep.arrays["sim/hand_pose"], ep.arrays["sim/hand_trans"])
    for suffix in (".npz", ".json"):
        save_trajectory(tmp_path / f"t{suffix}", traj)
        back = load_trajectory(tmp_path / f"t{suffix}")
        assert np.allclose(back.hand_pose, traj.hand_pose, atol=1e-6)
    replay = record_episode(folder, meta, hand_model, 0, operator="trajectory", trajectory=traj)
    err = np.linalg.norm(replay.arrays["sim/hand_keypoints"] - ep.arrays["sim/hand_keypoints"], axis=-1)
    assert np.median(err) < 0.01  # the replayed hand follows the recorded one


def test_record_stage_writes_and_resumes(tmp_path):
    path = tmp_path / "ds"
    first = record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, keep_failed=True), instances=[0, 1], progress=False)
    assert first.written == 2
    ds = Dataset.open(path)
    assert len(ds.episode_ids()) == 2
    assert ds.hand_model["name"] in ("standin", "mano")
    assert len(ds.asset_ids()) == 2
    validate(path)
    again = record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, keep_failed=True), instances=[0, 1], progress=False)
    assert (again.skipped, again.written) == (2, 0)
    with pytest.raises(ContactArtError, match="unknown category 'toaster'"):
        record_dataset(path, "toaster")


def test_kill_and_resume_matches_uninterrupted(tmp_path):
    args = ["--category", "laptop", "--instances", "0-1", "--episodes-per-instance", "2", "--keep-failed"]
    full = tmp_path / "full"
    subprocess.run([EXE, "record", str(full), *args], check=True, capture_output=True, timeout=600)
    part = tmp_path / "part"
    proc = subprocess.Popen([EXE, "record", str(part), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:
        if part.exists():
            try:
                if len(Dataset.open(part).episode_ids()) >= 1:
                    break
            except ContactArtError:
                pass
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    interrupted = Dataset.open(part).episode_ids()
    assert 1 <= len(interrupted) < 4
    subprocess.run([EXE, "record", str(part), *args], check=True, capture_output=True, timeout=600)
    a, b = Dataset.open(full), Dataset.open(part)
    assert a.episode_ids() == b.episode_ids()
    assert len(a.episode_ids()) == 4
    # Recorded in three fresh processes (one uninterrupted, one killed, one resuming): every array of every episode
    # (all 15 sim arrays), every attribute (QA, operator, software, ...), the assets and the root attributes
    # are identical. Nothing is excluded: the attributes hold no timings or host names, only versions, which
    # are the same here.
    summary = assert_stores_identical(full, part)
    print("record across processes:", summary)
    assert int(summary.split()[0]) >= 4 * 15, summary  # 15 sim arrays per episode, and the asset bundles
