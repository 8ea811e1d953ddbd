"""Every script in benchmarks/ runs on its smallest settings and prints its result line, so none of them rots
unnoticed. One subprocess per script; the figures are not asserted (a smoke run on a shared machine measures
nothing), only exit 0 and the line with the ratio (for synthetic_store.py, which writes a demo store and
measures nothing, its "wrote" line)."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# script -> (arguments, a regex the output must match on some line). "{store}": the small_dataset store (the
# loader and model benchmarks read a store with point-cloud labels); "{tmp}": the test's temporary folder.
SMOKE = {
    "label_bench.py": (
        ["--categories", "laptop", "--repeats", "1", "--pc-width", "64", "--pc-height", "48",
         "--pc-stereo-width", "128", "--pc-points", "128"],
        r"^laptop\s+stereo\s+\d+\s+[\d.]+\s+[\d.]+\s+\d+\.\d\d\s+[\d.]+\s+\d+\.\d\d$",
    ),
    "loader_bench.py": (
        ["--store", "{store}", "--points", "256", "--repeats", "1", "--epochs", "2", "--workers", "0",
         "--orders", "in-order", "--batch", "8"],
        r"^\| in-order \| 0 \| store \|.*\| \d+\.\d\d \| \d+ \| \d+\.\d\d \|",
    ),
    "model_bench.py": (
        ["--store", "{store}", "--steps", "2", "--repeats", "1", "--threads", "1", "--inference", "3", "--tta", "2",
         "--set", "data.train_split=all", "--set", "data.val_split=all", "--set", "data.points=256",
         "--set", "train.batch_size=4"],
        r"loop / bare = \d+\.\d{3}$",
    ),
    "record_bench.py": (
        ["--episodes", "1", "--categories", "laptop", "--clock", "cpu"],
        r"^laptop\s+[\d.]+\s+[\d.]+\s+\d+\s+\d+\s+\d+\.\d\d\s+\d+\s+\d+\.\d\d$",
    ),
    "render_bench.py": (
        ["--width", "64", "--height", "48", "--frames", "2", "--views", "1", "--episodes", "2",
         "--stereo-width", "128", "--stereo-repeats", "1", "--repeats", "1"],
        r"^  ratio full / bare\s+\d+\.\d\d \(runs: ",
    ),
    # A SeaweedFS server and a Ray head of 1 CPU on loopback, 2 episodes at 64x48, and the pinned pair: ~95 s.
    "scale_bench.py": (
        ["--episodes", "2", "--views", "1", "--width", "64", "--height", "48", "--stereo-width", "128",
         "--noop-tasks", "4", "--forks", "4", "--workers", "1", "--pair"],
        r"^  2 pinned local stages at once.*efficiency \d+\.\d\d \((?s:.*)"
        r"^  ray, 1 worker\(s\), s3\s+[\d.]+ frame-views/s .*efficiency \d+\.\d\d;.*by process: .*ray workers \d+",
    ),
    # Its smallest settings (W x H is fixed at 640x480): about 20 s, the slowest of these.
    "store_bench.py": (
        ["--frames", "2", "--views", "1", "--repeats", "1", "--dir", "{tmp}"],
        r"^batches of 8, 2 workers .*\s\d+\.\d\d$",
    ),
    "synthetic_store.py": (
        ["{tmp}/demo", "--episodes", "1"],
        r"^wrote .*demo: 1 episodes, tag v1$",
    ),
}


def test_every_benchmark_has_a_smoke_run():
    assert sorted(p.name for p in (REPO / "benchmarks").glob("*.py")) == sorted(SMOKE)


@pytest.mark.parametrize("script", sorted(SMOKE))
def test_benchmark_smoke(script, request, tmp_path):
    args, pattern = SMOKE[script]
    store = str(request.getfixturevalue("small_dataset")) if any("{store}" in a for a in args) else ""
    cmd = [sys.executable, str(REPO / "benchmarks" / script),
           *(a.replace("{store}", store).replace("{tmp}", str(tmp_path)) for a in args)]
    start = time.perf_counter()
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    print(f"{script}: {time.perf_counter() - start:.1f} s")
    assert res.returncode == 0, f"{script} exited {res.returncode}:\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
    assert re.search(pattern, res.stdout, re.MULTILINE), f"{script}: no line matching {pattern!r}:\n{res.stdout}"
