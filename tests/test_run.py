"""`contactart run`: recipes are checked before any work, and an interrupted run resumes to the same result."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from processes import popen_as_from_a_terminal

from contactart_data.errors import ContactArtError
from contactart_data.recipe import load_recipe
from contactart_data.store import Dataset, validate

REPO = Path(__file__).resolve().parents[1]
EXE = str(REPO / ".venv" / "bin" / "contactart")

TINY = {
    "name": "tiny",
    "seed": 0,
    "assets": {"categories": ["laptop"], "instances": 1},
    "record": {"operator": "scripted", "episodes_per_instance": 3, "fps": 5},
    # 4 views: render + label after the record stage last long enough (seconds) for the SIGINT test to land in
    # them; with 1 view at 64x48 the run once finished between two polls of a fresh-clone CI run.
    "render": {"views": 4, "width": 96, "height": 72, "stereo": "none"},
    "label": {"threshold": 0.005, "points": 128, "depth": "clean", "surface_samples": 4096},
    "tag": "v1",
}


def test_shipped_recipes_are_valid():
    for path in sorted((REPO / "recipes").glob("*.yaml")):
        recipe = load_recipe(path)
        assert recipe["name"] == path.stem


def test_bad_recipes_are_rejected_before_work(tmp_path):
    bad = dict(TINY, record={**TINY["record"], "episodes_per_instnce": 2})
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(bad))
    out = tmp_path / "never"
    res = subprocess.run([EXE, "run", str(path), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "unknown key record.episodes_per_instnce" in res.stderr
    assert not out.exists()
    path.write_text(yaml.safe_dump(dict(TINY, assets={"categories": ["toaster"], "instances": 1})))
    with pytest.raises(ContactArtError, match=r"assets\.categories\.0: 'toaster' is not one of"):
        load_recipe(path)
    with pytest.raises(ContactArtError, match="unknown key render.viewz"):
        load_recipe(REPO / "recipes" / "quickstart.yaml", ["render.viewz=3"])


def _episodes(path: Path) -> list[str]:
    try:
        return Dataset.open(path).episode_ids()
    except ContactArtError:
        return []


def test_run_resumes_after_sigint(tmp_path):
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "ds"
    # SIGINT as a terminal delivers it (tests/processes.py: without it the run finished with return code 0 in
    # two runs of the suite started in the background by a non-interactive shell).
    proc = popen_as_from_a_terminal([EXE, "run", str(recipe), "--out", str(out)], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while len(_episodes(out)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)  # after the record stage, during render or label
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err  # interrupted, with the resume hint
    assert "re-run the same command to resume" in err
    before = _episodes(out)
    assert len(before) == 3
    assert "v1" not in Dataset.open(out).tags()
    res = subprocess.run([EXE, "run", str(recipe), "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    ds = Dataset.open(out)
    assert ds.episode_ids() == before  # same episodes, no duplicates
    assert "v1" in ds.tags()
    info = ds.info()
    assert info["views"] == 12  # 3 episodes x 4 views
    for eid in ds.episode_ids():
        sets = ds.episode(eid).label_sets()
        assert "object_s4096_t5mm" in sets and "pc_v0_clean_n128_t5mm" in sets
    validate(out)
    assert "view an episode: .venv/bin/contactart view" in res.stdout
