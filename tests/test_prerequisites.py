"""Missing prerequisites (../shared, the MediaPipe model) skip on a developer's machine and fail under CI=true."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from prerequisites import missing

REPO = Path(__file__).resolve().parents[1]


def test_missing_skips_locally_and_fails_in_ci(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="needs the thing"):
        missing("needs the thing")
    for value in ("true", "TRUE", "1"):
        monkeypatch.setenv("CI", value)
        with pytest.raises(pytest.fail.Exception, match="needs the thing"):
            missing("needs the thing")
    monkeypatch.setenv("CI", "false")
    with pytest.raises(pytest.skip.Exception):
        missing("needs the thing")


def test_missing_shared_data_fails_a_ci_run(tmp_path):
    """The real fixture, in a pytest of its own: with CI=true and no ../shared, the PartNet test errors with the
    skip's message instead of skipping."""
    env = {**os.environ, "CI": "true", "CONTACTART_SHARED": str(tmp_path / "no-shared")}
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rA",
         "tests/test_record.py::test_scripted_on_partnet_objects[10211-laptop]"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stdout[-3000:]
    assert "shared PartNet-Mobility data not found" in res.stdout and "1 error" in res.stdout, res.stdout[-3000:]
    assert "skipped" not in res.stdout
