"""The record stage: many episodes into the store, resumable, one atomic commit per episode."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from contactart_data.conventions.categories import check_category
from contactart_data.conventions.seeds import stable_seed
from contactart_data.errors import ContactArtError
from contactart_data.record.episode import RecordedEpisode, record_episode
from contactart_data.record.scripted import VARIETIES
from contactart_data.record.trajectory import Trajectory, load_trajectory
from contactart_data.scale import RayOptions, connect, run_units
from contactart_data.store import SCHEMA_VERSION, Dataset, dataset_exists

OPERATORS = ("scripted", "trajectory", "video")


def parse_indices(text: str) -> list[int]:
    """'0-7' or '0,2,5' or '3' to a sorted list of instance indices."""
    out: set[int] = set()
    try:
        for chunk in text.split(","):
            chunk = chunk.strip()
            if "-" in chunk:
                lo, hi = (int(x) for x in chunk.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.update(range(lo, hi + 1))
            elif chunk:
                out.add(int(chunk))
    except ValueError:
        raise ContactArtError(f"bad --instances {text!r}: use a range like 0-7 or a list like 0,2,5") from None
    if not out or min(out) < 0:
        raise ContactArtError(f"bad --instances {text!r}: indices must be >= 0")
    return sorted(out)


@dataclass(frozen=True)
class RecordOptions:
    """How to record: the operator and its input, episodes per instance, rates, QA retries, seed and workers.

    The CLI's defaults and the recipe's `record:` keys come from these fields (the recipe's `seed` is its
    top-level dataset seed)."""

    episodes_per_instance: int = 4
    operator: str = "scripted"  # scripted | trajectory | video
    input: str | int | None = None  # trajectory file (.npz/.json), or video file / camera index
    seed: int = 0  # dataset seed: instances and episodes derive from it
    fps: float = 15.0  # recorded frames per second
    sim_hz: float = 240.0  # physics steps per second
    workers: int = 1  # worker processes (spawn)
    keep_failed: bool = False  # store episodes that fail QA, flagged, instead of rejecting them
    max_attempts: int = 3  # tries per episode (next seed each time) before it counts as rejected
    # The scripted operator's variety: "narrow" (the grasps of every dataset before issue 16) or "wide" (also the
    # grasp point along the handle, wrist roll and pitch, finger and thumb flexion, wider speed and opening;
    # record/scripted.py, docs/record.md "Variety"). A store may mix them; each episode records its own.
    variety: str = "narrow"

    def check(self) -> RecordOptions:
        """Raise ContactArtError naming the first bad option; return self."""
        if self.operator not in OPERATORS:
            raise ContactArtError(f"unknown operator={self.operator!r}; known: {', '.join(OPERATORS)}")
        if self.episodes_per_instance < 1:
            raise ContactArtError(f"episodes_per_instance= must be >= 1, got {self.episodes_per_instance}")
        if not (self.fps > 0 and self.sim_hz >= self.fps):
            raise ContactArtError(f"need 0 < fps= <= sim_hz=, got fps={self.fps} and sim_hz={self.sim_hz}")
        if self.workers < 1:
            raise ContactArtError(f"workers= must be >= 1, got {self.workers}")
        if self.max_attempts < 1:
            raise ContactArtError(f"max_attempts= must be >= 1, got {self.max_attempts}")
        if self.variety not in VARIETIES:
            raise ContactArtError(f"unknown variety={self.variety!r}; known: {', '.join(VARIETIES)}")
        if self.variety != "narrow" and self.operator != "scripted":
            raise ContactArtError(f"variety={self.variety!r} is the scripted operator's; operator={self.operator!r}"
                                  " follows its input")
        if self.operator == "trajectory" and self.input is None:
            raise ContactArtError("operator='trajectory' needs input= (a .npz or .json trajectory file)")
        if self.operator == "video" and self.input is None:
            raise ContactArtError("operator='video' needs input= (a video file or a camera index)")
        return self


@dataclass(frozen=True)
class EpisodeTask:
    """One unit of work: an episode of an asset, with its seed and operator."""

    episode_id: str
    asset_dir: str
    seed: int
    operator: str
    fps: float
    sim_hz: float
    max_attempts: int
    trajectory: Trajectory | None = None
    operator_attrs: dict | None = None
    hand_model: dict | None = None  # the dataset's hand-model identity (None: the active model)
    schema_version: int = SCHEMA_VERSION  # the store's: it picks the surface-sample seed the QA gate uses
    variety: str = "narrow"  # the scripted operator's (RecordOptions.variety)


@dataclass
class RecordSummary:
    """What a record run did."""

    planned: int = 0
    skipped: int = 0
    written: int = 0
    passed: int = 0
    kept_failed: int = 0
    rejected: int = 0
    attempts: int = 0
    reasons: Counter = field(default_factory=Counter)
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_seconds / self.wall_seconds if self.wall_seconds else 0.0


def run_task(task: EpisodeTask) -> tuple[RecordedEpisode, int, Counter]:
    """Record one episode, retrying with the next seed while QA fails; returns the last try and the count."""
    from contactart_data.assets import load_asset_meta
    from contactart_data.contact import surface_sample_seed
    from contactart_data.hand import load_hand_model_for

    meta = load_asset_meta(task.asset_dir)
    model = load_hand_model_for(task.hand_model)
    failures: Counter = Counter()
    for attempt in range(task.max_attempts):
        episode = record_episode(
            Path(task.asset_dir), meta, model, task.seed + attempt, operator=task.operator,
            trajectory=task.trajectory, fps=task.fps, sim_hz=task.sim_hz, operator_attrs=task.operator_attrs,
            sample_seed=surface_sample_seed(meta["id"], task.schema_version), variety=task.variety,
        )
        episode.attrs["attempt"] = attempt
        if not episode.reasons:
            return episode, attempt + 1, failures
        failures.update(episode.reasons)
    return episode, task.max_attempts, failures


def _prepare_assets(category: str, instances: list[int] | None, assets_dir: str | None, seed: int,
                    work: Path) -> list[tuple[str, Path, dict, int | None]]:
    from contactart_data.assets import generate_instance, list_assets, load_asset_meta

    out = []
    if assets_dir is not None:
        metas = [m for m in list_assets(assets_dir) if m["category"] == category]
        if not metas:
            raise ContactArtError(f"no {category} assets in {assets_dir} (see `contactart assets list {assets_dir}`)")
        root = Path(assets_dir)
        for meta in metas:
            folder = root if (root / "meta.json").is_file() else root / meta["id"]
            out.append((meta["id"], folder, meta, None))
        return out
    for index in instances or [0]:
        folder = generate_instance(category, stable_seed(seed, category, "instance", index) % 100_000, work)
        meta = load_asset_meta(folder)
        out.append((meta["id"], Path(folder), meta, index))
    return out


def record_dataset(
    path: str | os.PathLike,
    category: str,
    options: RecordOptions | None = None,
    *,
    instances: list[int] | None = None,
    assets_dir: str | None = None,
    progress: bool = True,
    ray: RayOptions | None = None,
) -> RecordSummary:
    """Record episodes of one category into the dataset at `path` (created if missing); resumes.

    Records on procedural `instances` (indices, default [0]) or on the asset folders under `assets_dir`. With
    `ray`, each episode is a Ray task on that cluster, committed in the local order (contactart_data/scale/)."""
    from contactart_data.hand import hand_model_identity, load_hand_model_for

    o = (options or RecordOptions()).check()
    check_category(category)
    trajectory = None
    if o.operator == "trajectory":
        trajectory = _mano_trajectory(load_trajectory(o.input))
    ds = Dataset.open(path) if dataset_exists(path) else Dataset.create(path)
    if category not in ds.categories:
        raise ContactArtError(f"dataset {path} was created for {ds.categories}, not {category!r}")
    model = load_hand_model_for(ds.hand_model, where=str(path))
    identity = hand_model_identity(model)
    ds.set_hand_model(identity)
    summary = RecordSummary()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="contactart-assets-") as work:
        assets = _prepare_assets(category, instances, assets_dir, o.seed, Path(work))
        tasks: list[tuple[EpisodeTask, str, Path, dict]] = []
        operator_attrs = None
        for asset_id, folder, meta, _index in assets:
            if o.operator == "video":
                from contactart_data.record.video import VideoOptions, video_trajectory

                trajectory, report = video_trajectory(o.input, meta, VideoOptions(fps=o.fps), hand_model=model)
                operator_attrs = {"type": "video", **video_input_attrs(o.input), **report.as_dict()}
            # A wide episode has its own id and seed, so one store can hold both varieties side by side.
            kind = o.operator if o.variety == "narrow" else f"{o.operator}-{o.variety}"
            for k in range(o.episodes_per_instance):
                eid = f"{asset_id}-{kind}-e{k:03d}"
                if ds.has_episode(eid):
                    summary.skipped += 1
                    continue
                task = EpisodeTask(eid, str(folder), stable_seed(o.seed, asset_id, kind, k),
                                   o.operator if o.operator == "scripted" else "trajectory", o.fps, o.sim_hz,
                                   o.max_attempts, trajectory, operator_attrs, identity,
                                   int(ds.attrs.get("schema_version", SCHEMA_VERSION)), o.variety)
                tasks.append((task, asset_id, folder, meta))
        summary.planned = len(tasks) + summary.skipped
        _run(ds, tasks, summary, o.workers, o.keep_failed, progress, ray)
    summary.wall_seconds = time.perf_counter() - start
    return summary


def _run_on_ray(ds: Dataset, tasks, options: RayOptions, keep_failed: bool, count) -> None:
    from contactart_data.store.dataset import pack_folder

    ray = connect(options)
    blobs: dict[str, tuple[str, object]] = {}  # asset id -> (sha256, object ref of its packed folder)
    units, items = [], {}
    for item in tasks:
        task, asset_id, folder, _meta = item
        if asset_id not in blobs:
            blob = pack_folder(Path(folder))
            blobs[asset_id] = (hashlib.sha256(blob).hexdigest(), ray.put(blob))
        units.append((task, *blobs[asset_id]))
        items[task.episode_id] = item

    def message(unit, result) -> str | None:
        rejected = result[3] and not keep_failed
        return None if rejected else f"record {unit[0].episode_id}"

    def add_asset(batch, unit, _result) -> None:
        _, asset_id, folder, meta = items[unit[0].episode_id]
        batch.rebase_to_tip()  # an earlier commit of this run may have stored the asset already
        batch.add_asset(asset_id, folder, meta)

    for _unit, result in run_units(ds, units, record_unit, (keep_failed,), options, message, add_asset):
        count(*result)


def video_input_attrs(source: str | os.PathLike | int) -> dict[str, str]:
    """How an episode names its video input: the file's name and sha256, never its directory (a dataset is
    shared without its maker's folder layout), or the camera index ("camera 0")."""
    path = Path(str(source))
    if not path.is_file():
        return {"input": f"camera {source}"}
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return {"input": path.name, "input_sha256": digest.hexdigest()}


def _mano_trajectory(trajectory: Trajectory) -> Trajectory:
    if trajectory.kind == "mano":
        return trajectory
    from contactart_data.hand import fit_to_keypoints

    fit = fit_to_keypoints(trajectory.keypoints)
    return Trajectory(trajectory.timestamps, fit.pose.astype("float32"), fit.trans.astype("float32"),
                      fit.shape.astype("float32") if fit.shape.ndim == 1 else None, None, trajectory.frame)


def _asset_cache(digest: str, blob: bytes) -> Path:
    """A worker's unpacked copy of an asset sent as a packed folder (pack_folder), one per content hash."""
    import io
    import shutil
    import tarfile

    root = Path(tempfile.gettempdir()) / f"contactart-ray-assets-{os.getuid()}"
    out = root / digest
    if (out / ".complete").is_file():
        return out
    tmp = root / f".{digest}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tar:
        tar.extractall(tmp, filter="data")
    (tmp / ".complete").write_text(digest)
    try:
        tmp.rename(out)
    except OSError:  # another worker process of this machine unpacked it first
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def record_unit(url: str, fork, unit: tuple[EpisodeTask, str, object], keep_failed: bool):
    """A Ray task (scale/ray_pipeline.py): record one episode on the asset sent with it (a packed folder: workers
    need no shared disk) and write it into the fork when it is kept; returns the fork and
    (attempts, failures, sim seconds, QA reasons)."""
    import dataclasses

    import ray

    task, digest, blob = unit
    folder = _asset_cache(digest, ray.get(blob) if isinstance(blob, ray.ObjectRef) else blob)
    episode, attempts, failures = run_task(dataclasses.replace(task, asset_dir=str(folder)))
    if not episode.reasons or keep_failed:
        from contactart_data.store import WriteBatch

        WriteBatch(Dataset.on_session(url, fork), fork).add_episode(task.episode_id, episode.attrs, episode.arrays)
    return fork, (attempts, failures, episode.sim_seconds, list(episode.reasons))


def _run(ds: Dataset, tasks, summary: RecordSummary, workers: int, keep_failed: bool, progress: bool,
         ray: RayOptions | None = None) -> None:
    columns = [TextColumn("[bold]record"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.fields[status]}")]
    with Progress(*columns, disable=not progress, transient=False) as bar:
        job = bar.add_task("record", total=len(tasks), status="")

        def count(attempts: int, failures: Counter, sim_seconds: float, reasons: list[str]) -> None:
            summary.attempts += attempts
            summary.reasons.update(failures)
            summary.sim_seconds += sim_seconds
            keep = not reasons or keep_failed
            if keep:
                summary.written += 1
                if reasons:
                    summary.kept_failed += 1
                else:
                    summary.passed += 1
            else:
                summary.rejected += 1
            rtf = summary.sim_seconds / max(time.perf_counter() - t0, 1e-9)
            bar.update(job, advance=1, status=f"passed {summary.passed}  rejected {summary.rejected}  "
                                             f"kept-failed {summary.kept_failed}  RTF {rtf:.2f}")

        def done(item, result) -> None:
            task, asset_id, folder, meta = item
            episode, attempts, failures = result
            if not episode.reasons or keep_failed:
                with ds.write(f"record {task.episode_id}") as batch:
                    batch.add_asset(asset_id, folder, meta)
                    batch.add_episode(task.episode_id, episode.attrs, episode.arrays)
            count(attempts, failures, episode.sim_seconds, list(episode.reasons))

        t0 = time.perf_counter()
        if ray is not None:
            _run_on_ray(ds, tasks, ray, keep_failed, count)
            return
        if workers <= 1:
            for item in tasks:
                done(item, run_task(item[0]))
            return
        # spawn: icechunk hangs in forked children once the parent has used it.
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [(item, pool.submit(run_task, item[0])) for item in tasks]
            for item, future in futures:
                done(item, future.result())
