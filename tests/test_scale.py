"""Scale-out (issue 17): the stages on a real Ray head, into a dataset on a real S3 server, both on loopback.

The module starts one SeaweedFS server and one Ray head (2 CPUs) for its tests and stops both by pid when it
ends (tests/scale_fixtures.py); each test works under its own S3 prefix. The reference is `small_dataset`, the
same recipe run locally into a folder.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import SMALL_RECIPE
from prerequisites import missing
from processes import popen_as_from_a_terminal
from scale_fixtures import BUCKET, SECRET, group_pids, non_loopback_sockets, ray_head, seaweedfs
from store_fixtures import assert_stores_identical

REPO = Path(__file__).resolve().parents[1]
CLI = [str(REPO / ".venv" / "bin" / "contactart")]

# Not imported here: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER and the token path when it is first imported, so
# importing it before `cluster` sets them made ray.init time out waiting for the GCS (tried).
HAVE_RAY = importlib.util.find_spec("ray") is not None


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """(S3 server, Ray head), with this process's environment pointing at both for the module's tests."""
    if not HAVE_RAY:
        missing("ray is not installed (the scale extra: pip install -e '.[scale]')")
    folder = tmp_path_factory.mktemp("scale")
    with seaweedfs(folder) as s3, ray_head(extra_env=None) as head, pytest.MonkeyPatch.context() as mp:
        for k, v in {**s3.env, **head.env}.items():
            mp.setenv(k, v)
        yield s3, head
        import ray as ray_mod

        ray_mod.shutdown()


def _env(cluster) -> dict[str, str]:
    s3, head = cluster
    return {**os.environ, **s3.env, **head.env}


def _recipe_file(folder: Path) -> Path:
    path = folder / "small.yaml"
    path.write_text(yaml.safe_dump(SMALL_RECIPE))
    return path


@pytest.fixture(scope="module")
def s3_run(cluster, tmp_path_factory):
    """The small recipe run with --ray into s3://contactart/run (library calls of `contactart run --ray`)."""
    from contactart_data.recipe import load_recipe, run_recipe
    from contactart_data.scale import RayOptions

    s3, head = cluster
    url = f"s3://{BUCKET}/run"
    recipe = load_recipe(_recipe_file(tmp_path_factory.mktemp("recipe")))
    start = time.perf_counter()
    summary = run_recipe(recipe, out=url, progress=False, ray=RayOptions(address=head.address))
    print(f"ray + s3 run: {time.perf_counter() - start:.1f} s, {summary.seconds}")
    return url


def test_servers_listen_on_loopback_only(cluster):
    """No test may send traffic to another address: every socket of the S3 server's and the Ray head's process
    trees is on 127.0.0.1."""
    s3, head = cluster
    pids = group_pids(s3.proc) | group_pids(head.proc)
    assert len(pids) >= 3, pids  # weed, and Ray's head: gcs_server, raylet, ...
    assert non_loopback_sockets(pids) == []


def test_ray_run_into_s3_equals_local_run(small_dataset, s3_run):
    """The 2-category mini recipe with --ray into s3:// gives the same store as locally into a folder: every
    node, array (dtype, shape, bytes, layout) and attribute, compared array by array."""
    from contactart_data.store import Dataset, validate

    summary = assert_stores_identical(small_dataset, s3_run, at="v1")
    assert "identical" in summary
    ds = Dataset.open(s3_run)
    assert len(ds.episode_ids()) == 2 and all(len(ds.episode(e).view_ids()) == 2 for e in ds.episode_ids())
    validate(s3_run)
    # every episode, view and label set arrived in its own per-episode commit, in the local order
    messages = [v.message for v in ds.log()]
    assert sum(m.startswith("record ") for m in messages) == 2
    assert sum(m.startswith("render ") for m in messages) == 2
    assert sum(m.startswith("label ") for m in messages) == 2


def test_pointcloud_loader_over_s3_with_workers(cluster, small_dataset, s3_run):
    """A PointCloudDataset over the S3 dataset, read by a DataLoader with 2 workers, gives the same batches as
    over the local copy."""
    import torch

    from contactart_data.loaders import PointCloudDataset

    def batches(path, unset=()):
        dataset = PointCloudDataset(path, split="all", points=256, seed=3)
        with pytest.MonkeyPatch.context() as mp:
            # The workers must not depend on their own environment: a forkserver started by an earlier test
            # (before the S3 variables were set) forks workers without them (the fresh-clone CI failure).
            for name in unset:
                mp.delenv(name, raising=False)
            return list(dataset.dataloader(batch_size=8, num_workers=2, shuffle=False))

    s3, _ = cluster
    remote = batches(s3_run, unset=tuple(s3.env))  # first: a forkserver it starts has no S3 variables either
    local = batches(str(small_dataset))
    assert len(local) == len(remote) >= 5  # 2 episodes x 2 views x ~21 frames
    for a, b in zip(local, remote, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key


def _record_only(url: str) -> None:
    """Record the small recipe's two episodes into `url`, as `run` does, without rendering."""
    from contactart_data.record.stage import RecordOptions, record_dataset
    from contactart_data.store import Dataset

    Dataset.create(url, categories=SMALL_RECIPE["assets"]["categories"], split_seed=0, description="recipe small")
    for category in SMALL_RECIPE["assets"]["categories"]:
        record_dataset(url, category, RecordOptions(episodes_per_instance=1, fps=5.0), instances=[0], progress=False)


def _task_processes(head, name: str) -> list:
    """The worker processes of this head (descendants of its `ray start`) running task `name`: another Ray on
    the machine (a second pytest worker's) runs tasks of the same names."""
    import psutil

    found = []
    with contextlib.suppress(psutil.Error):
        for p in psutil.Process(head.proc.pid).children(recursive=True):
            with contextlib.suppress(psutil.Error):
                cmd = p.cmdline()
                if cmd and cmd[0].startswith(f"ray::{name}"):
                    found.append(p)
    return found


def _affinity_unit(url: str, fork, unit: int, seconds: float):
    """A task that reports the CPUs its process may run on, and when it ran."""
    start = time.time()
    time.sleep(seconds)
    return fork, (os.getpid(), sorted(os.sched_getaffinity(0)), start, time.time())


def test_tasks_run_pinned_to_cpus_of_their_own(cluster, tmp_path):
    """Each task's process is pinned to one CPU while it runs, and tasks that run at once hold different
    CPUs (scale/cpu_slots.py: unpinned render processes lost up to 28% of their throughput here)."""
    import ray.cloudpickle

    from contactart_data.scale import RayOptions, run_units
    from contactart_data.store import Dataset

    _, head = cluster
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this module
    ds = Dataset.create(str(tmp_path / "ds"), categories=["laptop"])
    runs = [r for _, r in run_units(ds, range(6), _affinity_unit, (1.0,), RayOptions(address=head.address),
                                    lambda _unit, _result: None)]
    assert all(len(cpus) == 1 for _, cpus, _, _ in runs), runs
    overlapping = [(a, b) for i, a in enumerate(runs) for b in runs[i + 1:] if a[2] < b[3] and b[2] < a[3]]
    assert overlapping, f"no two tasks ran at once on a 2-CPU head: {runs}"
    for a, b in overlapping:
        assert a[1] != b[1], (a, b)


def test_killed_worker_is_retried(cluster, small_dataset):
    """SIGKILL of the Ray worker process that renders an episode, mid-render: Ray runs the task again, and the
    dataset ends complete and valid, each episode once with exactly its views, equal to the local render."""
    from contactart_data.store import Dataset, validate

    s3, head = cluster
    url = f"s3://{BUCKET}/killworker"
    _record_only(url)
    r = SMALL_RECIPE["render"]
    cmd = CLI + ["render", url, "--views", str(r["views"]), "--width", str(r["width"]), "--height",
                 str(r["height"]), "--stereo", r["stereo"], "--stereo-width", str(r["stereo_width"]), "--ray",
                 head.address, "--quiet"]
    proc = subprocess.Popen(cmd, env=_env(cluster), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        running = _task_processes(head, "render_unit")
        if running:
            time.sleep(1.0)  # inside the task: the scene is being built or frames rendered
            running[0].kill()
            killed = running[0].pid
        time.sleep(0.1)
    out, _ = proc.communicate(timeout=400)
    assert killed is not None, f"no render task process seen to kill:\n{out}"
    assert proc.returncode == 0, out
    ds = Dataset.open(url)
    validate(url)
    ref = Dataset.open(small_dataset)
    assert ds.episode_ids() == ref.episode_ids()
    for eid in ds.episode_ids():
        assert ds.episode(eid).view_ids() == ["0", "1"]
        for view in ("0", "1"):
            for name in ("rgb", "depth", "segmentation", "stereo_depth"):
                a, b = ds.episode(eid)[f"views/{view}/{name}"], ref.episode(eid)[f"views/{view}/{name}"]
                assert np.array_equal(a, b), (eid, view, name)
    renders = [v.message for v in ds.log() if v.message.startswith("render ")]
    assert len(renders) == 2, renders  # one commit per episode, none twice


@pytest.mark.parametrize("how", ["sigkill", "ctrl-c"])
def test_killed_driver_resumes(cluster, small_dataset, tmp_path, how):
    """SIGKILL of `contactart run --ray` (its process group) after its first render commit, or Ctrl-C there
    (SIGINT to the process group, as a terminal sends it: exit 130 and the resume hint), then the same command
    again: what it had committed is valid, and the store ends equal to the local run, nothing lost or
    duplicated."""
    import signal

    from contactart_data.store import Dataset
    from contactart_data.store.validate import validate

    s3, head = cluster
    url = f"s3://{BUCKET}/killdriver-{how}"
    cmd = CLI + ["run", str(_recipe_file(tmp_path)), "--out", url, "--ray", head.address]
    env = _env(cluster)
    proc = popen_as_from_a_terminal(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    start_new_session=True)
    deadline, rendered = time.monotonic() + 300, []
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            rendered = [v.message for v in Dataset.open(url).log() if v.message.startswith("render ")]
        except Exception:  # the dataset is not created yet
            rendered = []
        if rendered:
            os.killpg(proc.pid, signal.SIGKILL if how == "sigkill" else signal.SIGINT)
            break
        time.sleep(0.5)
    out, _ = proc.communicate(timeout=120)
    if how == "sigkill":
        assert rendered and proc.returncode == -9, f"the driver was not killed after a render commit:\n{out}"
    else:
        assert rendered and proc.returncode == 130, f"Ctrl-C after a render commit: exit {proc.returncode}\n{out}"
        assert "interrupted; finished work is committed, re-run the same command to resume" in out, out
        assert "Traceback" not in out, out
    before = Dataset.open(url)
    assert "v1" not in before.tags()  # it stopped before the end
    validate(url)  # what it committed is a valid dataset (raises naming the first problem otherwise)
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "identical" in assert_stores_identical(small_dataset, url, at="v1")
    messages = [v.message for v in Dataset.open(url).log()]
    for eid in Dataset.open(url).episode_ids():
        assert sum(m == f"record {eid}" for m in messages) == 1
        assert sum(m.startswith(f"render {eid}:") for m in messages) == 1


@pytest.mark.parametrize("case", ["bad_secret", "bad_key", "no_bucket", "unreachable"])
def test_s3_errors_are_one_line(cluster, case):
    """Bad credentials, a missing bucket and an unreachable endpoint: one line naming the URL, never the
    secret, exit code 2, for `init` and for `info`."""
    from scale_fixtures import free_ports

    env = _env(cluster)
    url = f"s3://{BUCKET}/errors"
    if case == "bad_secret":
        env["AWS_SECRET_ACCESS_KEY"] = SECRET + "x"
        want = "secret key is wrong"
    elif case == "bad_key":
        env["AWS_ACCESS_KEY_ID"] = "nobody"
        want = "access key is not known"
    elif case == "no_bucket":
        url = "s3://no-such-bucket/errors"
        want = "bucket does not exist"
    else:
        env["AWS_ENDPOINT_URL"] = f"http://127.0.0.1:{free_ports(1)[0]}"
        want = "cannot reach the endpoint"
    for verb in (["init", url], ["record", url, "--category", "laptop", "--ray", "local"]):
        res = subprocess.run(CLI + verb, env=env, capture_output=True, text=True, timeout=120)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2, (verb, res.stdout, res.stderr)
        assert len(lines) == 1 and lines[0].startswith(f"error: {url}"), (verb, res.stderr)
        assert want in lines[0], (verb, lines[0])
        assert SECRET not in res.stdout + res.stderr


@pytest.mark.parametrize("where", ["folder", "s3"])
def test_hundred_concurrent_forks_merge(cluster, tmp_path, where):
    """100 forks out at once, each written in another process (pickled there and back, as Ray does), each merged
    and committed by the driver with a rebase onto the others: all 100 episodes land, each in its own commit."""
    import pickle

    from contactart_data.store import Dataset

    url = str(tmp_path / "forks") if where == "folder" else f"s3://{BUCKET}/forks"
    ds = Dataset.create(url, categories=["laptop"])
    n = 100
    sessions = [ds.writable_session() for _ in range(n)]
    forks = [s.fork() for s in sessions]
    script = (
        "import pickle, sys, numpy as np, zarr\n"
        "forks = pickle.loads(sys.stdin.buffer.read())\n"
        "for i, f in enumerate(forks):\n"
        "    g = zarr.open_group(f.store, mode='r+').create_group(f'episodes/e{i:03d}')\n"
        "    a = g.create_array('x', shape=(16,), dtype='f4', chunks=(16,)); a[:] = np.full(16, i, 'f4')\n"
        "sys.stdout.buffer.write(pickle.dumps(forks))\n"
    )
    res = subprocess.run([sys.executable, "-c", script], input=pickle.dumps(forks), capture_output=True,
                         env=_env(cluster), timeout=300)
    assert res.returncode == 0, res.stderr.decode()[-2000:]
    written = pickle.loads(res.stdout)
    start = time.perf_counter()
    for session, fork in zip(sessions, written, strict=True):
        with ds.write("fork", session=session) as batch:
            batch.merge(fork)
    per_commit = (time.perf_counter() - start) / n
    print(f"{where}: merge + commit of {n} forks, {per_commit * 1000:.1f} ms each")
    out = Dataset.open(url)
    assert out.episode_ids() == [f"e{i:03d}" for i in range(n)]
    assert [float(out.root[f"episodes/e{i:03d}/x"][0]) for i in range(n)] == [float(i) for i in range(n)]
    assert sum(v.message == "fork" for v in out.log()) == n


def test_other_verbs_take_s3_urls(cluster, small_dataset, s3_run, tmp_path):
    """The verbs around the stages on an S3 dataset: info, validate --deep, log, tag (with a message), view
    --save, export --to hdf5 and import-hdf5 --into s3:// (a round trip equal to the local store), gc --dry-run."""
    env = {**_env(cluster), "COLUMNS": "250"}  # rich tables unwrapped

    def cli(*args: str) -> str:
        res = subprocess.run(CLI + list(args), env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, (args, res.stdout[-2000:], res.stderr[-2000:])
        assert SECRET not in res.stdout + res.stderr
        return res.stdout

    info = cli("info", s3_run)
    assert s3_run in info and "laptop" in info and "microwave" in info
    assert f"ok: {s3_run} @ main" in cli("validate", s3_run, "--deep")
    cli("tag", s3_run, "checked", "--message", "read back over S3")
    assert "read back over S3" in cli("log", s3_run)
    from contactart_data.store import Dataset

    first = Dataset.open(s3_run).episode_ids()[0]
    cli("view", s3_run, "--episode", first, "--save", str(tmp_path / "ep.rrd"))
    assert (tmp_path / "ep.rrd").stat().st_size > 10_000
    cli("export", s3_run, "--to", "hdf5", "--out", str(tmp_path / "h5"), "--at", "v1")
    back = f"s3://{BUCKET}/roundtrip"
    cli("import-hdf5", *sorted(str(p) for p in (tmp_path / "h5").glob("*.h5")), "--into", back)
    # the HDF5 round trip of the local store, into a folder, is what the S3 round trip must equal
    local_back = tmp_path / "local-back"
    cli("export", str(small_dataset), "--to", "hdf5", "--out", str(tmp_path / "h5-local"), "--at", "v1")
    cli("import-hdf5", *sorted(str(p) for p in (tmp_path / "h5-local").glob("*.h5")), "--into", str(local_back))
    assert "identical" in assert_stores_identical(local_back, back)
    assert cli("gc", s3_run, "--dry-run").startswith("would free")
