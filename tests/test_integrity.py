"""Integrity at rest (issue 21): per-chunk checksums and `validate --deep`, one-line errors for damaged chunks on
every read path, a full disk during a stage, `gc`, `info --at` sizes, and errors of the libraries underneath."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import icechunk
import numpy as np
import pytest

from contactart_data.errors import StoreError
from contactart_data.store import Dataset
from contactart_data.store.integrity import collect_garbage, deep_check

CLI = [sys.executable, "-m", "contactart_data.cli"]


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, **(env or {})})


def _raw(store: Path, key: str) -> bytes:
    """The stored bytes of one zarr key at the tip of main, as icechunk returns them."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(store)))
    session = repo.readonly_session(branch="main")
    return sync(session.store.get(key, default_buffer_prototype())).to_bytes()


def _file_holding(store: Path, key: str) -> Path:
    """The chunk file under store/chunks whose bytes are those of `key` (icechunk stores native chunks as is)."""
    raw = _raw(store, key)
    hits = [f for f in (store / "chunks").iterdir() if f.stat().st_size == len(raw) and f.read_bytes() == raw]
    assert len(hits) == 1, (key, len(hits))
    return hits[0]


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.fixture
def damaged_copy(small_dataset, tmp_path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(small_dataset, store)
    return store


def _inner_chunk_at(shard: bytes, offset: int, n_inner: int) -> int:
    """Which inner chunk of a sharded chunk file holds byte `offset`: the shard index (zarr's sharding codec,
    index at the end) is n_inner (offset, nbytes) uint64 pairs followed by its CRC32C."""
    index = np.frombuffer(shard[-(16 * n_inner + 4):-4], dtype="<u8").reshape(n_inner, 2)
    for i, (start, size) in enumerate(index):
        if start <= offset < start + size:
            return i
    raise AssertionError(f"offset {offset} is in no inner chunk")


def test_flipped_bytes_fail_validate_deep_naming_episode_array_chunk(damaged_copy):
    """One byte flipped inside a stored depth frame: plain validate (metadata) still passes; validate --deep
    exits 2 with one error line naming that episode, array and frame chunk, and the snapshot that wrote it."""
    ds = Dataset.open(damaged_copy)
    episode = ds.episode_ids()[0]
    frames = ds.episode(episode).attrs["n_frames"]
    shard = _file_holding(damaged_copy, f"episodes/{episode}/views/1/depth/c/0/0/0")
    data = shard.read_bytes()
    offset = len(data) // 3
    frame = _inner_chunk_at(data, offset, frames)
    _flip(shard, offset)
    plain = _cli("validate", str(damaged_copy))
    assert plain.returncode == 0, plain.stderr
    deep = _cli("validate", str(damaged_copy), "--deep")
    assert deep.returncode == 2
    lines = deep.stderr.strip().splitlines()
    assert len(lines) == 1, deep.stderr
    assert f"{episode} / views/1/depth / chunk ({frame}, 0, 0): checksum mismatch" in lines[0]
    # the view was written by the render commit of that episode: name it
    written = [v.snapshot_id for v in ds.log() if v.message.startswith("render") and episode in v.message]
    assert written and f"last written in snapshot {written[-1]}" in lines[0], (lines[0], [v.message for v in ds.log()])
    report = deep_check(damaged_copy)
    assert [(b.episode, b.array, b.chunk) for b in report.bad] == [(episode, "views/1/depth", (frame, 0, 0))]
    assert report.without_checksum == 0 and report.arrays == 126
    # the store's own read of that frame is the same one-line error; the frame before it reads
    reader = Dataset.open(damaged_copy).episode(episode)
    with pytest.raises(StoreError, match=rf"episode {episode}: array views/1/depth: chunk \({frame}, 0, 0\): "
                                         "checksum mismatch$"):
        reader.read("views/1/depth", frame)
    reader.read("views/1/depth", (frame + 1) % frames)


def test_undamaged_store_passes_validate_deep(small_dataset):
    deep = _cli("validate", str(small_dataset), "--deep")
    assert deep.returncode == 0, deep.stderr
    assert "chunks of 126 arrays read, checksums match" in deep.stdout


def test_corrupt_label_chunk_through_point_cloud_dataset_is_one_line(damaged_copy):
    """The same damage in a point-cloud label set, read through PointCloudDataset with DataLoader workers: the
    error names the dataset, episode, array and chunk, in one line."""
    from contactart_data.loaders import PointCloudDataset

    ds = Dataset.open(damaged_copy)
    episode = ds.episode_ids()[0]
    pc = next(s for s in ds.episode(episode).label_sets() if s.startswith("pc_"))
    _flip(_file_holding(damaged_copy, f"episodes/{episode}/labels/{pc}/points/c/0/0/0"), 100)
    data = PointCloudDataset(damaged_copy, points=256)
    loader = data.dataloader(batch_size=4, num_workers=2)
    with pytest.raises(Exception) as info:
        for _ in loader:
            pass
    message = str(info.value).strip().splitlines()[-1]
    assert f"{damaged_copy}: episode {episode}: array labels/{pc}/points: chunk (0, 0, 0): checksum mismatch" in message


def _mount_tmpfs(path: Path, size: str) -> None:
    path.mkdir(parents=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.strip()}): the full-disk test needs root")


def test_full_disk_during_render_is_one_line_then_validate_and_gc(tmp_path):
    """A render on a 3 MiB tmpfs fills it: exit 2 with one line (what failed, where, everything committed is
    intact); the store validates at its last commit; gc frees the orphaned bytes (measured: df before/after)."""
    mnt = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    _mount_tmpfs(mnt, "3m")
    try:
        store = mnt / "s"
        small = {"CONTACTART_MIN_FREE_MB": "0.01"}  # the free-space floor (16 MiB) would stop it before writing
        rec = _cli("record", str(store), "--category", "laptop", "--instances", "0", "--episodes-per-instance", "1",
                   "--fps", "5", env=small)
        assert rec.returncode == 0, rec.stderr
        committed = Dataset.open(store).snapshot_id
        render = _cli("render", str(store), "--views", "8", "--width", "320", "--height", "240", "--stereo", "none",
                      env=small)
        assert render.returncode == 2, render.stderr[-2000:]
        lines = render.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: writing {store} failed: no space left on the device"), (
            render.stderr)
        assert "everything committed is intact" in lines[0]
        assert _cli("validate", str(store)).returncode == 0
        assert Dataset.open(store).snapshot_id == committed
        used_before = shutil.disk_usage(mnt).used
        report = collect_garbage(store)
        freed = used_before - shutil.disk_usage(mnt).used
        assert report.chunks_deleted > 0 and report.bytes_deleted > 1_000_000, report
        assert abs(freed - report.bytes_deleted) < 64 * 1024, (freed, report.bytes_deleted)
        assert _cli("validate", str(store), "--deep").returncode == 0
        # with the default floor the stage stops before writing anything: exit 2, nothing to collect
        again = _cli("render", str(store), "--views", "8", "--width", "320", "--height", "240", "--stereo", "none")
        assert again.returncode == 2 and "stopped before writing" in again.stderr.strip().splitlines()[-1]
        assert collect_garbage(store, dry_run=True).bytes_deleted == 0
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_read_only_file_system_is_one_line(small_dataset, tmp_path):
    """A store on a read-only mount: writing refuses with one line naming the reason (root ignores permissions,
    so a read-only bind mount stands for 'permission denied' too)."""
    src = tmp_path / "src"
    shutil.copytree(small_dataset, src)
    mnt = tmp_path / "ro"
    mnt.mkdir()
    bind = subprocess.run(["mount", "--bind", "-o", "ro", str(src), str(mnt)], capture_output=True, text=True)
    if bind.returncode != 0:
        pytest.skip(f"cannot bind-mount read-only here ({bind.stderr.strip()})")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(mnt)], check=False, capture_output=True)
        proc = _cli("label-contacts", str(mnt), "--threshold", "0.01")
        assert proc.returncode == 2, proc.stderr[-2000:]
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "read-only file system" in lines[0], proc.stderr
        assert _cli("validate", str(mnt)).returncode == 0
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_info_at_reports_the_size_of_that_version(tmp_path):
    """`info --at v1` reports what v1 references: unchanged after more commits, smaller than main's, and main's
    grows by the chunk bytes the new episode wrote."""
    from contactart_data.store.synthetic import synthetic_episode, synthetic_view

    ds = Dataset.create(tmp_path / "s", categories=["laptop"])

    def add(seed: int) -> None:
        with ds.write(f"ep{seed}") as batch:
            attrs, arrays = synthetic_episode(seed)
            batch.add_episode(f"ep{seed}", attrs, arrays)
            vattrs, varrays = synthetic_view(seed)
            varrays["rgb"] = np.random.default_rng(seed).integers(0, 255, varrays["rgb"].shape, dtype=np.uint8)
            batch.add_view(f"ep{seed}", "0", vattrs, varrays)

    add(0)
    ds.tag("v1")
    v1 = Dataset.open(tmp_path / "s", at="v1").version_bytes()
    chunks_before = sum(f.stat().st_size for f in (tmp_path / "s" / "chunks").iterdir())
    add(1)
    chunks_added = sum(f.stat().st_size for f in (tmp_path / "s" / "chunks").iterdir()) - chunks_before
    main = Dataset.open(tmp_path / "s").version_bytes()
    assert Dataset.open(tmp_path / "s", at="v1").version_bytes() == v1
    # the new chunk files, plus each new array's zarr.json document and chunks small enough for icechunk to
    # inline into its manifest (<= 512 bytes): at most 2 KiB per array
    added_arrays = 15 + 4
    assert chunks_added <= main - v1 <= chunks_added + 2048 * added_arrays, (main - v1, chunks_added)
    assert v1 > 100_000 and main > v1
    proc = _cli("info", str(tmp_path / "s"), "--at", "v1", "--json")
    assert proc.returncode == 0
    import json

    assert json.loads(proc.stdout)["version_bytes"] == v1


def test_gc_keeps_every_version_and_expiry_keeps_tags(tmp_path):
    """gc on a healthy store frees nothing and every tag still reads; orphaned writes of an interrupted batch are
    freed; --expire-older-than 0 drops untagged history but keeps tagged versions readable; gc refuses while a
    batch is open."""
    from contactart_data.store.synthetic import synthetic_episode

    path = tmp_path / "s"
    ds = Dataset.create(path, categories=["laptop"])
    for seed in range(3):
        with ds.write(f"ep{seed}") as batch:
            attrs, arrays = synthetic_episode(seed)
            batch.add_episode(f"ep{seed}", attrs, arrays)
        if seed == 0:
            ds.tag("v1")
    assert collect_garbage(path).bytes_deleted == 0
    with pytest.raises(KeyboardInterrupt), ds.write("interrupted") as batch:
        attrs, arrays = synthetic_episode(9)
        batch.add_episode("ep9", attrs, arrays)
        with pytest.raises(StoreError, match="a writer has a batch open"):
            collect_garbage(path)
        raise KeyboardInterrupt
    dry = collect_garbage(path, dry_run=True)
    assert dry.chunks_deleted > 0 and dry.dry_run
    assert collect_garbage(path).bytes_deleted == dry.bytes_deleted > 0
    report = collect_garbage(path, expire_older_than_days=0)
    assert report.snapshots_expired > 0
    assert Dataset.open(path, at="v1").episode_ids() == ["ep0"]
    assert Dataset.open(path).episode_ids() == ["ep0", "ep1", "ep2"]
    proc = _cli("gc", str(path), "--dry-run")
    assert proc.returncode == 0 and proc.stdout.startswith("would free 0 B")


def test_errors_of_the_libraries_underneath_are_one_line(small_dataset, tmp_path):
    """Not our exceptions: icechunk failing on a damaged snapshot file, zarr refusing an episode id with '..',
    an OSError from a missing input: one line on stderr, exit code 2."""
    store = tmp_path / "store"
    shutil.copytree(small_dataset, store)
    bad_id = _cli("view", str(store), "--episode", "../x", "--save", str(tmp_path / "x.rrd"))
    # the newest snapshot file, truncated
    snap = max((store / "snapshots").iterdir(), key=lambda f: f.stat().st_mtime_ns)
    snap.write_bytes(snap.read_bytes()[:40])
    damaged = _cli("info", str(store))
    missing = _cli("export", str(small_dataset), "--to", "hdf5", "--out", str(tmp_path / "h5"),
                   "--episodes", "x", "--at", "no-such-tag")
    for name, proc in {"bad id": bad_id, "damaged snapshot": damaged, "missing tag": missing}.items():
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (name, proc.stderr[-1500:])
    assert "'../x'" in bad_id.stderr


def test_video_input_is_stored_as_name_and_hash(tmp_path):
    """An episode names its video input by file name and sha256, never by the folder it was in."""
    import hashlib

    from contactart_data.record.stage import video_input_attrs

    clip = tmp_path / "private" / "home" / "clip.mp4"
    clip.parent.mkdir(parents=True)
    clip.write_bytes(b"\x00\x01video" * 1000)
    attrs = video_input_attrs(clip)
    assert attrs == {"input": "clip.mp4", "input_sha256": hashlib.sha256(clip.read_bytes()).hexdigest()}
    assert str(tmp_path) not in repr(attrs)
    assert video_input_attrs(0) == {"input": "camera 0"}
