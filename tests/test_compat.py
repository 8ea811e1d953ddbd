"""Compatibility: a store written by an earlier release stays readable (docs/format.md, "Compatibility").

tests/data/store-schema2 was written by tools/make_fixture_store.py with contactart_data 0.x at schema_version 2
(2026-12-15): one laptop episode of a few frames with every array kind, one view with stereo, an object and a
point-cloud label set, the bundled asset, tag v1. Every later change must keep this test green with the fixture
as it is, or ship a `contactart migrate` tested on it. Never regenerate the fixture to make this pass."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from contactart_data.store import Dataset, problems
from contactart_data.store.integrity import deep_check

FIXTURE = Path(__file__).resolve().parent / "data" / "store-schema2"


@pytest.fixture
def old_store(tmp_path) -> Path:
    """A copy: reading must not need to write, but the committed fixture must never change."""
    out = tmp_path / "store"
    shutil.copytree(FIXTURE, out)
    return out


def test_fixture_opens_and_validates_deep(old_store):
    ds = Dataset.open(old_store, at="v1")
    assert ds.attrs["schema_version"] == 2 and ds.categories == ["laptop"]
    assert problems(old_store, at="v1") == []
    report = deep_check(old_store, at="v1")
    assert report.bad == [] and report.without_checksum == 0 and report.arrays >= 40
    proc = subprocess.run([sys.executable, "-m", "contactart_data.cli", "validate", str(old_store), "--deep"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def test_fixture_holds_every_array_kind(old_store):
    ds = Dataset.open(old_store)
    (eid,) = ds.episode_ids()
    ep = ds.episode(eid)
    assert ep.view_ids() == ["0"]
    assert set(ep.view_arrays("0")) == {"rgb", "depth", "segmentation", "stereo_depth"}
    kinds = {ep.label_attrs(s)["kind"] for s in ep.label_sets()}
    assert kinds == {"object_contact", "pointcloud"}, kinds
    for name in ("sim/contact_position", "sim/hand_qpos", "sim/qvel"):
        assert ep.has_array(name), name
    assert ds.asset_ids() and ds.export_asset(ds.asset_ids()[0], old_store.parent / "assets").is_dir()


def test_every_loader_reads_the_fixture(old_store):
    """PointCloudDataset, FrameDataset and SequenceDataset read it (with DataLoader workers for one), and what
    they return is what the store holds."""
    from contactart_data.loaders import FrameDataset, PointCloudDataset, SequenceDataset

    ds = Dataset.open(old_store)
    (eid,) = ds.episode_ids()
    ep = ds.episode(eid)
    frames = ep.attrs["n_frames"]
    clouds = PointCloudDataset(old_store, split="all", points=64)
    assert len(clouds) == frames
    sample = clouds[0]
    stored = ep[f"labels/{next(s for s in ep.label_sets() if s.startswith('pc_'))}/points"]
    np.testing.assert_array_equal(np.asarray(sample["points"]), stored[int(sample["frame"])])
    batches = list(clouds.dataloader(batch_size=2, num_workers=2))
    assert sum(len(b["points"]) for b in batches) == frames
    images = FrameDataset(old_store, split="all", points=64)
    item = images[0]
    np.testing.assert_array_equal(np.asarray(item["rgb"]), ep["views/0/rgb"][int(item["frame"])])
    # its point-cloud set predates the `exact_within` attribute: its contact_dist is exact to 1 cm only
    assert float(sample["contact_exact"]) == pytest.approx(0.01)
    seqs = SequenceDataset(old_store, split="all", points=64, window=(-1, 0))
    window = seqs[0]
    assert np.asarray(window["points"]).shape[:2] == (2, 64)
    for s in (sample, item, window):
        for key, value in s.items():
            arr = np.asarray(value)
            if arr.dtype.kind == "f":
                assert np.isfinite(arr).all(), key


def test_fast_frame_reads_match_zarr_on_the_fixture(old_store):
    """`read_frames` (store/shards.py, 2026-12-21) reads the fixture's view arrays, written before it existed,
    to exactly what zarr reads."""
    ds = Dataset.open(old_store)
    (eid,) = ds.episode_ids()
    ep = ds.episode(eid)
    n = int(ep.attrs["n_frames"])
    names = [f"views/0/{k}" for k in ep.view_arrays("0")]
    assert ep.read_frames(names, 0).keys() == set(names)
    for frames in (0, n - 1, list(range(n)), [n - 1, 0]):
        got = ep.read_frames(names, frames)
        for name in names:
            ref = ep.read(name, frames) if isinstance(frames, int) else np.stack([ep.read(name, t) for t in frames])
            assert got[name].dtype == ref.dtype and got[name].tobytes() == ref.tobytes(), (name, frames)
