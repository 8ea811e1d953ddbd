"""The versioned store, against a real icechunk repository on disk."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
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


# A writer that opens its batch on the branch tip, adds one episode, then waits until every other writer has its
# batch open too before committing: all batches start from the same parent snapshot, so every commit after the
# first must rebase (docs/format.md, "Concurrent writers"). Prints the batch's parent and its new snapshot.
_HANDSHAKE_WRITER = textwrap.dedent(
    """
    import json, os, sys, time
    from contactart_data.store import Dataset
    from contactart_data.store.synthetic import synthetic_episode
    path, seed, episode_id, me, others = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5:]
    ds = Dataset.open(path)
    with ds.write(f"writer {seed}") as batch:
        attrs, arrays = synthetic_episode(seed, n_frames=50)
        assert batch.add_episode(episode_id, attrs, arrays)
        parent = batch.session.snapshot_id
        open(me, "w").close()
        deadline = time.time() + 120
        while not all(os.path.exists(o) for o in others):  # every batch is open before any commits
            if time.time() > deadline:
                sys.exit("the other writers never opened their batches")
            time.sleep(0.01)
    print(json.dumps({"parent": parent, "snapshot": batch.snapshot_id}))
    """
)


def _handshake_writers(path: Path, tmp_path: Path, jobs: list[tuple[int, str]]) -> list[subprocess.CompletedProcess]:
    """Run one _HANDSHAKE_WRITER per (seed, episode id) at once; their results in the same order."""
    flags = [tmp_path / f"open-{seed}-{episode_id}" for seed, episode_id in jobs]
    procs = [
        subprocess.Popen([sys.executable, "-c", _HANDSHAKE_WRITER, str(path), str(seed), episode_id, str(flag),
                          *(str(f) for f in flags if f != flag)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for (seed, episode_id), flag in zip(jobs, flags, strict=True)
    ]
    out = []
    for (seed, episode_id), proc in zip(jobs, procs, strict=True):
        stdout, stderr = proc.communicate(timeout=180)
        out.append(subprocess.CompletedProcess([seed, episode_id], proc.returncode, stdout, stderr))
    return out


def test_two_processes_append_concurrently(tmp_path):
    """Two writers, both batches open on the same parent before either commits: both land, the second by rebasing
    onto the first (its parent in the log is the first writer's snapshot)."""
    path = tmp_path / "ds"
    base = Dataset.create(path).snapshot_id
    runs = _handshake_writers(path, tmp_path, [(1, "ep1"), (2, "ep2")])
    assert [r.returncode for r in runs] == [0, 0], [r.stderr[-2000:] for r in runs]
    results = [json.loads(r.stdout.strip().splitlines()[-1]) for r in runs]
    # The handshake held: both batches started from the same snapshot, so the two commits overlapped.
    assert [r["parent"] for r in results] == [base, base]
    ds = Dataset.open(path)
    log = ds.log()
    # Newest first: the later commit, then the earlier one it was rebased onto, then their common parent.
    assert {log[0].snapshot_id, log[1].snapshot_id} == {r["snapshot"] for r in results}
    assert log[2].snapshot_id == base
    assert {log[0].message, log[1].message} == {"writer 1", "writer 2"}
    assert ds.snapshot_id == log[0].snapshot_id
    assert ds.episode_ids() == ["ep1", "ep2"]
    for seed in (1, 2):
        attrs, arrays = synthetic_episode(seed, n_frames=50)
        ep = ds.episode(f"ep{seed}")
        for name, value in arrays.items():
            assert np.array_equal(ep[name], value), (seed, name)
        assert ep.attrs["episode_id"] == f"ep{seed}" and ep.attrs["seed"] == attrs["seed"]
    validate(path)


def test_two_processes_adding_the_same_episode_one_is_refused(tmp_path):
    """Two writers add the same episode id (different data) from the same parent: one lands, the other is refused
    with the documented one-line message, nothing of it is stored, and re-running it resumes (no new commit)."""
    path = tmp_path / "ds"
    base = Dataset.create(path).snapshot_id
    runs = _handshake_writers(path, tmp_path, [(1, "ep1"), (2, "ep1")])
    codes = sorted(r.returncode for r in runs)
    assert codes[0] == 0 and codes[1] != 0, [(r.returncode, r.stderr[-2000:]) for r in runs]
    winner = next(r for r in runs if r.returncode == 0)
    loser = next(r for r in runs if r.returncode != 0)
    assert json.loads(winner.stdout.strip().splitlines()[-1])["parent"] == base
    assert "another writer added the same episodes meanwhile" in loser.stderr, loser.stderr[-2000:]
    assert "re-run to resume" in loser.stderr
    ds = Dataset.open(path)
    assert ds.log()[0].message == f"writer {winner.args[0]}"
    assert ds.log()[1].snapshot_id == base  # one commit on top of the parent, not two
    assert ds.episode_ids() == ["ep1"]
    _, arrays = synthetic_episode(winner.args[0], n_frames=50)
    for name, value in arrays.items():
        assert np.array_equal(ds.episode("ep1")[name], value), name  # the winner's data, not a mix
    validate(path)
    # Re-running the refused writer resumes: the episode exists, so it adds nothing and makes no commit.
    with ds.write("writer again") as batch:
        attrs, arrays = synthetic_episode(loser.args[0], n_frames=50)
        assert batch.add_episode("ep1", attrs, arrays) is False
    assert batch.snapshot_id is None and ds.reopen().snapshot_id == ds.snapshot_id


def test_sigkill_inside_commit_leaves_old_or_new_snapshot(tmp_path):
    """SIGKILL at many delays after a writer enters its commit (its chunks are written; the commit then writes
    manifests, a transaction log, the snapshot and moves the branch ref, ~10 ms here): every time the store
    validates and reads at the old snapshot (the episode absent) or at the new one (the episode and its view
    whole), never a mix; and the kills did land inside the commit, with part of its files written."""
    path = tmp_path / "ds"
    Dataset.create(path)
    script = textwrap.dedent(
        """
        import sys, time
        from contactart_data.store import Dataset
        from contactart_data.store.synthetic import synthetic_episode, synthetic_view
        seed = int(sys.argv[2])
        ds = Dataset.open(sys.argv[1])
        with ds.write(f"ep{seed}") as batch:
            attrs, arrays = synthetic_episode(seed, n_frames=50)
            batch.add_episode(f"ep{seed}", attrs, arrays)
            vattrs, varrays = synthetic_view(seed, n_frames=50, width=64, height=48)
            batch.add_view(f"ep{seed}", "0", vattrs, varrays)
            sys.stdout.write("committing\\n")
            sys.stdout.flush()
            start = time.perf_counter()
        print(time.perf_counter() - start, flush=True)
        """
    )

    def commit_files() -> set[str]:
        return {f"{d}/{name}" for d in ("manifests", "snapshots", "transactions") if (path / d).is_dir()
                for name in os.listdir(path / d)}

    def writer(seed: int) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", script, str(path), str(seed)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline() == "committing\n", "the writer died before its commit"
        return proc

    def check_whole(ds: Dataset, seed: int) -> None:
        ep = ds.episode(f"ep{seed}")
        assert ep.view_ids() == ["0"], f"ep{seed} stored without its view"
        _, arrays = synthetic_episode(seed, n_frames=50)
        _, varrays = synthetic_view(seed, n_frames=50, width=64, height=48)
        for name, value in [*arrays.items(), *((f"views/0/{n}", v) for n, v in varrays.items())]:
            assert np.array_equal(ep[name], value), (seed, name)

    # Calibration: one commit that is not killed, timed inside the writer.
    proc = writer(0)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    commit_s = [float(out.strip())]  # commit durations seen: the delays follow the machine's speed
    stored = ["ep0"]
    check_whole(Dataset.open(path), 0)
    rng = np.random.default_rng(0)
    outcomes = []
    for seed in range(1, 61):
        before, files = Dataset.open(path), commit_files()
        proc = writer(seed)
        time.sleep(rng.uniform(0.0, 1.5 * float(np.median(commit_s))))  # most land inside the commit
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)
        if out.endswith("\n"):  # it finished its commit before the kill, and said how long it took
            commit_s.append(float(out.strip()))
        written = commit_files() - files
        validate(path)
        after = Dataset.open(path)
        if after.snapshot_id == before.snapshot_id:
            assert after.episode_ids() == sorted(stored), seed
            # Killed before the commit wrote anything, or between its writes (orphaned manifests, snapshot).
            wrote = "+".join(sorted({w.split("/")[0] for w in written}))
            outcomes.append(f"old, {wrote} written" if written else "old")
        else:
            assert after.log()[1].snapshot_id == before.snapshot_id
            stored.append(f"ep{seed}")
            assert after.episode_ids() == sorted(stored), seed
            check_whole(after, seed)
            outcomes.append("new")
        inside = [o for o in outcomes if o.startswith("old, ")]
        if inside and "new" in outcomes and len(outcomes) >= 12:
            break
    print(f"commit {1000 * np.median(commit_s):.1f} ms; kills: {dict(Counter(outcomes))}")
    assert inside, outcomes  # some kills landed between the commit's writes
    assert "new" in outcomes, outcomes
    # The store still takes new commits after the crashes.
    _add(Dataset.open(path), [99])
    assert "ep99" in Dataset.open(path).episode_ids()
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
        # exactly one error line; validate may add its documented "  also: <next problem>" lines (store/cli.py)
        lines = res.stderr.strip("\n").splitlines()
        errors = [ln for ln in lines if not (args[0] == "validate" and ln.startswith("  also: "))]
        assert len(errors) == 1 and errors[0].startswith("error: "), (args, res.stderr)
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
