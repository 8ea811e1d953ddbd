"""`contactart view --save` writes a real .rrd; rerun's own reader finds every entity, one row per frame."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pyarrow.compute as pc
import pytest
import rerun.chunk as rrc
from store_fixtures import set_stored_hand_model

from contactart_data.label import label_contacts
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.store import Dataset

EXE = str(Path(__file__).resolve().parents[1] / ".venv" / "bin" / "contactart")


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "ds"
    record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1), instances=[0], progress=False)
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
    assert list(tmp_path.iterdir()) == []  # no half-written recording


def test_view_refuses_another_hand_model(labelled, tmp_path):
    """A dataset recorded with another hand model (MANO here, absent on this machine; or another stand-in) is
    a one-line error naming the hashes, not a viewer silently posing the stand-in's vertices."""
    from contactart_data.hand import hand_model_identity, standin_hand_model

    have = hand_model_identity(standin_hand_model())["sha256"]
    copy = tmp_path / "copy"
    shutil.copytree(labelled, copy)
    eid = Dataset.open(copy).episode_ids()[0]
    cases = [({"name": "mano", "side": "right", "sha256": "a" * 64}, ["no MANO folder is set", "a" * 64]),
             ({"name": "standin", "side": "right", "sha256": "b" * 64}, ["b" * 64, have])]
    for identity, expected in cases:
        set_stored_hand_model(copy, identity)
        res = subprocess.run([EXE, "view", str(copy), "--episode", eid, "--save", str(tmp_path / "x.rrd")],
                             capture_output=True, text=True, timeout=300, env=_env_without_mano())
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr, res.stderr
        for text in expected:
            assert text in res.stderr, (text, res.stderr)
        assert not (tmp_path / "x.rrd").exists()


def _env_without_mano() -> dict[str, str]:
    import os

    from contactart_data.hand import MANO_DIR_ENV

    return {k: v for k, v in os.environ.items() if k != MANO_DIR_ENV}
