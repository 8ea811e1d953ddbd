"""The versioned store, against a real icechunk repository on disk."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import icechunk
import numpy as np
import pytest
import zarr

from contactart_data.errors import SchemaError, StoreError
from contactart_data.store import SCHEMA_VERSION, Dataset, problems, validate
from contactart_data.store.synthetic import synthetic_episode, synthetic_view

REPO = Path(__file__).resolve().parents[1]


def _add(ds: Dataset, seeds, message="add", views=0):
    with ds.write(message) as batch:
        for seed in seeds:
            attrs, arrays = synthetic_episode(seed)
            assert batch.add_episode(f"ep{seed}", attrs, arrays)
            for v in range(views):
                vattrs, varrays = synthetic_view(seed * 10 + v)
                assert batch.add_view(f"ep{seed}", str(v), vattrs, varrays)
    return batch.snapshot_id


def _raw_session(path: Path) -> tuple[icechunk.Repository, icechunk.Session]:
    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(path)))
    return repo, repo.writable_session("main")


def test_version_round_trip(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    _add(ds, [0, 1], views=1)
    v1 = ds.tag("v1")
    _add(ds, [2])
    v2 = ds.tag("v2", message="third episode")
    assert v1 != v2

    old = Dataset.open(tmp_path / "ds", at="v1")
    assert old.episode_ids() == ["ep0", "ep1"]
    assert old.snapshot_id == v1
    for seed in (0, 1):
        _, arrays = synthetic_episode(seed)
        ep = old.episode(f"ep{seed}")
        for name, value in arrays.items():
            stored = ep[name]
            assert stored.dtype == value.dtype and np.array_equal(stored, value), name
        _, varrays = synthetic_view(seed * 10)
        for name, value in varrays.items():
            assert np.array_equal(ep[f"views/0/{name}"], value), name
    new = Dataset.open(tmp_path / "ds", at="v2")
    assert new.episode_ids() == ["ep0", "ep1", "ep2"]
    # A snapshot id reads the same as its tag.
    assert Dataset.open(tmp_path / "ds", at=v1).episode_ids() == ["ep0", "ep1"]
    assert [v.tags for v in new.log()][:2] == [("v2",), ("v1",)]
    assert new.tag_messages() == {"v2": "third episode"}


def test_tags_are_immutable_and_versions_checked(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    ds.tag("v1")
    with pytest.raises(StoreError, match="already exists"):
        ds.tag("v1")
    with pytest.raises(StoreError, match="unknown version 'nope'"):
        Dataset.open(tmp_path / "ds", at="nope")


def test_resume_does_not_duplicate(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    _add(ds, [0])
    with ds.write("again") as batch:
        attrs, arrays = synthetic_episode(0)
        assert batch.add_episode("ep0", attrs, arrays) is False
    assert batch.snapshot_id is None  # nothing new, no empty commit
    assert ds.reopen().episode_ids() == ["ep0"]
    assert len(ds.reopen().log()) == 3  # init, create, one add


def test_bad_input_writes_nothing(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    _add(ds, [0])
    before = ds.reopen().snapshot_id
    attrs, arrays = synthetic_episode(1)

    bad_nan = dict(arrays, **{"sim/qpos": np.full_like(arrays["sim/qpos"], np.nan)})
    bad_shape = dict(arrays, **{"sim/hand_pose": arrays["sim/hand_pose"][:, :45]})
    bad_frames = dict(arrays, **{"sim/hand_trans": arrays["sim/hand_trans"][:-1]})
    missing = {k: v for k, v in arrays.items() if k != "sim/link_pose"}
    cases = [
        (bad_nan, attrs, "sim/qpos: 8 NaN"),
        (bad_shape, attrs, r"sim/hand_pose: shape \[8, 45\], expected \['T', 48\]"),
        (bad_frames, attrs, r"sim/hand_trans: shape \[7, 3\] disagrees"),
        (missing, attrs, "sim/link_pose: required array missing"),
        (arrays, dict(attrs, category="toaster"), "attribute category"),
    ]
    for bad_arrays, bad_attrs, pattern in cases:
        with pytest.raises(SchemaError, match=pattern):
            with ds.write("bad") as batch:
                batch.add_episode("ep0b", synthetic_episode(5)[0], synthetic_episode(5)[1])
                batch.add_episode("ep1", bad_attrs, bad_arrays)
    after = ds.reopen()
    assert after.snapshot_id == before
    assert after.episode_ids() == ["ep0"]


def test_sigkill_mid_episode_leaves_last_commit(tmp_path):
    path = tmp_path / "ds"
    ds = Dataset.create(path)
    _add(ds, [0])
    committed = ds.reopen().snapshot_id
    ready = tmp_path / "ready"
    script = textwrap.dedent(
        f"""
        import numpy as np, time
        from contactart_data.store import Dataset
        from contactart_data.store.synthetic import synthetic_episode, synthetic_view
        ds = Dataset.open({str(path)!r})
        with ds.write("never committed") as batch:
            attrs, arrays = synthetic_episode(7, n_frames=400)
            batch.add_episode("ep7", attrs, arrays)
            vattrs, varrays = synthetic_view(7, n_frames=400, width=320, height=240)
            open({str(ready)!r}, "w").close()
            batch.add_view("ep7", "0", vattrs, varrays)  # ~400 chunks: killed while writing these
            time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 120
    while not ready.exists():
        assert proc.poll() is None, "writer died before it was killed"
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    validate(path)
    after = Dataset.open(path)
    assert after.snapshot_id == committed
    assert after.episode_ids() == ["ep0"]
    # The store still takes new commits after the crash.
    _add(after, [1])
    assert Dataset.open(path).episode_ids() == ["ep0", "ep1"]
    validate(path)


def test_two_processes_append_concurrently(tmp_path):
    path = tmp_path / "ds"
    Dataset.create(path)
    go = tmp_path / "go"
    script = textwrap.dedent(
        """
        import os, sys, time
        from contactart_data.store import Dataset
        from contactart_data.store.synthetic import synthetic_episode
        seed, go = int(sys.argv[1]), sys.argv[2]
        ds = Dataset.open(sys.argv[3])
        with ds.write(f"writer {seed}") as batch:
            attrs, arrays = synthetic_episode(seed, n_frames=50)
            batch.add_episode(f"ep{seed}", attrs, arrays)
            while not os.path.exists(go):  # both sessions are open on the same parent snapshot
                time.sleep(0.01)
        print(batch.snapshot_id)
        """
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", script, str(s), str(go), str(path)], stdout=subprocess.PIPE, text=True)
        for s in (1, 2)
    ]
    time.sleep(3)
    go.touch()
    outs = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert len(set(outs)) == 2
    ds = Dataset.open(path)
    assert ds.episode_ids() == ["ep1", "ep2"]
    for seed in (1, 2):
        _, arrays = synthetic_episode(seed, n_frames=50)
        assert np.array_equal(ds.episode(f"ep{seed}")["sim/hand_keypoints"], arrays["sim/hand_keypoints"])
    validate(path)


def test_validate_names_offending_array(tmp_path):
    path = tmp_path / "ds"
    _add(Dataset.create(path), [0, 1], views=1)
    assert problems(path) == []

    repo, session = _raw_session(path)
    root = zarr.open_group(session.store, mode="r+")
    del root["episodes/ep0/sim/qpos"]
    root.create_array("episodes/ep0/sim/qpos", shape=(8, 1), dtype="float32")
    del root["episodes/ep1/views/0/depth"]
    session.commit("corrupt on purpose")

    found = problems(path)
    assert found[0] == "episodes/ep0/sim/qpos: dtype float32, expected float64"
    assert "episodes/ep1/views/0/depth: required array missing" in found
    with pytest.raises(SchemaError, match="episodes/ep0/sim/qpos: dtype float32"):
        validate(path)


def test_validate_rejects_newer_schema_version(tmp_path):
    path = tmp_path / "ds"
    _add(Dataset.create(path), [0])
    repo, session = _raw_session(path)
    zarr.open_group(session.store, mode="r+").attrs["schema_version"] = 99
    session.commit("from the future")
    assert problems(path) == [f"/: attribute schema_version: 99 is newer than this contactart_data reads ({SCHEMA_VERSION})"]
    with pytest.raises(StoreError, match="schema_version 99, newer"):
        Dataset.open(path)


def test_cli_errors_are_one_line_exit_2(tmp_path):
    path = tmp_path / "ds"
    _add(Dataset.create(path), [0])
    repo, session = _raw_session(path)
    del zarr.open_group(session.store, mode="r+")["episodes/ep0/sim/time"]
    session.commit("drop time")
    exe = str(REPO / ".venv" / "bin" / "contactart") if (REPO / ".venv/bin/contactart").exists() else "contactart"
    cases = [
        (["validate", str(path)], "episodes/ep0/sim/time: required array missing"),
        (["info", str(tmp_path / "missing")], "no dataset at"),
        (["info", str(path), "--at", "v9"], "unknown version 'v9'"),
        (["init", str(tmp_path / "x"), "--categories", "laptop,toaster"], "unknown category 'toaster'"),
    ]
    for args, message in cases:
        res = subprocess.run([exe, *args], capture_output=True, text=True, timeout=120)
        assert res.returncode == 2, (args, res.stderr)
        assert message in res.stderr
        assert "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) <= 10
    assert not (tmp_path / "x").exists()
    ok = subprocess.run([exe, "validate", str(path), "--at", Dataset.open(path).log()[1].snapshot_id],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr


def test_corrupt_store_is_named(tmp_path):
    path = tmp_path / "ds"
    _add(Dataset.create(path), [0])
    for ref in (path / "refs").rglob("*.json"):
        ref.write_text("garbage")
    with pytest.raises(StoreError, match=f"corrupt dataset at {path}"):
        Dataset.open(path)
    not_a_store = tmp_path / "plain"
    not_a_store.mkdir()
    (not_a_store / "file.txt").write_text("x")
    with pytest.raises(StoreError, match="not a contactart dataset"):
        Dataset.open(not_a_store)


def test_dataset_pickles_to_its_snapshot(tmp_path):
    path = tmp_path / "ds"
    ds = Dataset.create(path)
    _add(ds, [0])
    at = ds.reopen()
    _add(ds, [1])
    clone = pickle.loads(pickle.dumps(at))
    assert clone.snapshot_id == at.snapshot_id
    assert clone.episode_ids() == ["ep0"]


def test_hand_models_never_mix(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    standin = {"name": "standin", "side": "right", "sha256": "a" * 64}
    ds.set_hand_model(standin)
    ds.set_hand_model(standin)  # same model again is fine
    assert ds.reopen().hand_model == standin
    with pytest.raises(StoreError, match="refusing to add mano"):
        ds.set_hand_model({"name": "mano", "side": "right", "sha256": "b" * 64})


def test_create_refuses_existing_folder(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(StoreError, match="already exists"):
        Dataset.create(tmp_path / "full")
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"
    assert os.listdir(tmp_path) == ["full"]


def test_assets_travel_with_the_dataset(tmp_path):
    src = tmp_path / "asset"
    (src / "meshes").mkdir(parents=True)
    (src / "object.urdf").write_text("<robot name='x'/>")
    (src / "meshes" / "base.obj").write_bytes(b"v 0 0 0\n" * 100)
    meta = {"asset_id": "laptop-0001", "category": "laptop"}
    ds = Dataset.create(tmp_path / "ds")
    with ds.write("asset") as batch:
        assert batch.add_asset("laptop-0001", src, meta)
        assert not batch.add_asset("laptop-0001", src, meta)
    ds = ds.reopen()
    assert ds.asset_ids() == ["laptop-0001"]
    assert ds.asset_meta("laptop-0001") == meta
    out = ds.export_asset("laptop-0001", tmp_path / "unpacked")
    assert (out / "object.urdf").read_text() == "<robot name='x'/>"
    assert (out / "meshes" / "base.obj").read_bytes() == b"v 0 0 0\n" * 100
    with pytest.raises(StoreError, match="no asset 'nope'"):
        ds.export_asset("nope", tmp_path / "unpacked")
