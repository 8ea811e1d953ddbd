"""`contactart view --save` writes a real .rrd; rerun's own reader finds every entity, one row per frame."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pyarrow.compute as pc
import pytest
import rerun.chunk as rrc

from contactart_data.label import label_contacts
from contactart_data.record.stage import record_dataset
from contactart_data.store import Dataset

EXE = str(Path(__file__).resolve().parents[1] / ".venv" / "bin" / "contactart")


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "ds"
    record_dataset(path, "laptop", instances=[0], episodes_per_instance=1, progress=False)
    label_contacts(path, progress=False)
    return path


def _frames_per_entity(rrd: Path) -> dict[str, set[int]]:
    out: dict[str, set[int]] = {}
    for chunk in rrc.RrdReader(rrd).store().stream():
        frames = out.setdefault(chunk.entity_path, set())
        if "frame" in chunk.timeline_names:
            batch = chunk.to_record_batch()
            frames.update(int(x) for x in pc.unique(batch.column("frame")).to_pylist())
    return out


def test_view_save_round_trip(labelled, tmp_path):
    ds = Dataset.open(labelled)
    eid = ds.episode_ids()[0]
    n_frames = ds.episode(eid).attrs["n_frames"]
    rrd = tmp_path / "ep.rrd"
    res = subprocess.run([EXE, "view", str(labelled), "--episode", eid, "--save", str(rrd), "--every", "2"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"open it with: .venv/bin/rerun {rrd}" in res.stdout
    entities = _frames_per_entity(rrd)
    expected_frames = set(range(0, n_frames, 2))
    for entity in ("/world/hand", "/world/object/lid", "/world/object/base", "/world/contacts/physics",
                   "/world/contacts/normals", "/world/contacts/map"):
        assert entities.get(entity) == expected_frames, entity
    for static in ("/world/object/lid/mesh", "/world/object/lid/box", "/world/object/base/mesh"):
        assert static in entities, static


def test_view_bad_input(labelled, tmp_path):
    res = subprocess.run([EXE, "view", str(labelled), "--episode", "nope", "--save", str(tmp_path / "x.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "no episode 'nope'" in res.stderr and "Traceback" not in res.stderr
    eid = Dataset.open(labelled).episode_ids()[0]
    res = subprocess.run([EXE, "view", str(labelled), "--episode", eid, "--views", "7", "--save",
                          str(tmp_path / "x.rrd")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "has no view '7'" in res.stderr
