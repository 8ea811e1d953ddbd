"""The render stage: re-render stored episodes from seeded cameras into views of the same store.

Nothing is simulated again: each frame places the recorded link poses and the hand mesh of that frame.
Views are sampled per (seed, episode, view index), so re-running renders only missing views and adding
views keeps the earlier ones bit-identical.
"""

from __future__ import annotations

import multiprocessing
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data._version import __version__
from contactart_data.conventions.seeds import stable_rng
from contactart_data.errors import ContactArtError, MissingArrayError
from contactart_data.render.cameras import PRESETS, Camera, sample_cameras
from contactart_data.render.scene import SHADERS, EpisodeScene, label_map
from contactart_data.render.stereo import MATCHERS, StereoConfig, d415
from contactart_data.scale import RayOptions, run_units

STEREO_MODELS = ("d415", "none")


@dataclass(frozen=True)
class RenderOptions:
    """What to render: number of views, image size, sensor, camera preset, shader and seed."""

    views: int = 8
    width: int = 640
    height: int = 480
    stereo: str = "d415"  # d415 | none
    cameras: str = "hemisphere"  # a preset or a JSON file of cameras
    shader: str = "minimal"
    seed: int = 0
    save_ir: bool = False
    randomise: bool = True
    stereo_width: int = 848  # IR image width of the sensor (the D415's 1280 scaled; height follows)
    stereo_matcher: str = "fast"

    def check(self) -> RenderOptions:
        """Raise ContactArtError naming the first bad option; return self."""
        if self.views < 0:
            raise ContactArtError(f"views= must be >= 0, got {self.views}")
        if self.width < 8 or self.height < 8:
            raise ContactArtError(f"image size width={self.width} height={self.height} is too small (at least 8x8)")
        if self.stereo not in STEREO_MODELS:
            raise ContactArtError(f"unknown stereo={self.stereo!r}; known: {', '.join(STEREO_MODELS)}")
        if self.shader not in SHADERS:
            raise ContactArtError(f"unknown shader={self.shader!r}; known: {', '.join(SHADERS)}")
        if self.cameras not in PRESETS and not Path(self.cameras).is_file():
            raise ContactArtError(
                f"cameras={self.cameras!r} is neither a preset ({', '.join(PRESETS)}) nor a file"
            )
        if self.stereo_matcher not in MATCHERS:
            raise ContactArtError(
                f"unknown stereo_matcher={self.stereo_matcher!r}; known: {', '.join(MATCHERS)}"
            )
        if self.stereo != "none" and self.stereo_width < 64:
            raise ContactArtError(f"stereo_width= {self.stereo_width} is too small (at least 64)")
        return self

    def stereo_config(self) -> StereoConfig | None:
        """The sensor of these options, or None for --stereo none."""
        if self.stereo == "none":
            return None
        return d415(self.stereo_width, matcher=self.stereo_matcher)


@dataclass
class RenderSummary:
    """What one `render_dataset` call did."""

    episodes: int = 0
    views_added: int = 0
    views_kept: int = 0
    frames_rendered: int = 0
    seconds: float = 0.0
    per_episode: dict[str, list[str]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain values."""
        return asdict(self)


def select_episodes(ds, selector: str | None) -> list[str]:
    """Episode ids matching a selector (see `Dataset.select_episodes`)."""
    return ds.select_episodes(selector)


# --------------------------------------------------------------------------------------------------------
# The hand


def hand_vertices(ds, episode) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, Any] | None]:
    """Per-frame hand vertices [T, V, 3], faces and the model identity, from the episode's hand parameters."""
    from contactart_data.hand import hand_model_identity, load_hand_model_for, posed_vertices

    try:
        pose = episode["sim/hand_pose"]
        shape = episode["sim/hand_shape"]
        trans = episode["sim/hand_trans"]
    except MissingArrayError:
        return None, None, None
    model = load_hand_model_for(ds.hand_model, where=str(ds.path))
    verts = posed_vertices(model, pose, shape, trans)
    return verts, np.asarray(model.f, dtype=np.uint32), hand_model_identity(model)


# --------------------------------------------------------------------------------------------------------
# One episode


def episode_cameras(ds, episode, views: list[int], options: RenderOptions) -> dict[int, Camera]:
    """The cameras of some view indices of an episode (seeded per view, so independent of how many)."""
    meta = ds.asset_meta(episode.attrs["asset_id"])
    lo, hi = np.asarray(meta["bbox"]["min"]), np.asarray(meta["bbox"]["max"])
    hand = None
    try:
        hand = np.asarray(episode["sim/hand_trans"], dtype=np.float64).mean(axis=0)
    except ContactArtError:
        pass
    return sample_cameras(
        options.cameras,
        views,
        options.seed,
        episode.episode_id,
        options.width,
        options.height,
        (lo + hi) / 2,
        float(np.linalg.norm(hi - lo)),
        hand=hand,
    )


def render_episode(
    ds,
    episode_id: str,
    views: list[int],
    options: RenderOptions,
    work_dir: str | Path,
    on_frame: Callable[[], None] | None = None,
    writer_busy: Callable[[], bool] | None = None,
) -> Iterator[tuple[str, dict[str, Any], dict[str, np.ndarray]]]:
    """Yield (view name, attrs, arrays) for each requested view index of one episode, rendered in order."""
    options.check()
    episode = ds.episode(episode_id)
    attrs = episode.attrs
    meta = ds.asset_meta(attrs["asset_id"])
    asset_dir = ds.export_asset(attrs["asset_id"], work_dir)
    link_names = list(attrs.get("link_names") or [])
    if not link_names:
        raise ContactArtError(f"episode {episode_id} has no link_names attribute: cannot place its links")
    verts, faces, hand_identity = hand_vertices(ds, episode)
    stereo_cfg = options.stereo_config()
    scene = EpisodeScene(
        asset_dir,
        meta,
        link_names,
        episode["sim/link_pose"],
        verts,
        faces,
        stereo=stereo_cfg,
        shader=options.shader,
    )
    labels = label_map(link_names, meta)
    cams = episode_cameras(ds, episode, views, options)
    n = scene.n_frames
    for v in views:
        cam = cams[v]
        scene.set_camera(cam)
        appearance = scene.randomise(stable_rng(options.seed, episode_id, v, "appearance"), options.randomise)
        stereo_rng = stable_rng(options.seed, episode_id, v, "stereo")
        h, w = cam.height, cam.width
        rgb = np.empty((n, h, w, 3), np.uint8)
        depth = np.empty((n, h, w), np.float32)
        seg = np.empty((n, h, w), np.int16)
        keep_ir = bool(stereo_cfg and options.save_ir)
        stereo = scene.render_frames(
            rgb, depth, seg, stereo_rng, keep_ir=keep_ir, on_frame=on_frame, writer_busy=writer_busy
        )
        arrays = {"rgb": rgb, "depth": depth, "segmentation": seg}
        if stereo_cfg is not None:
            arrays["stereo_depth"] = np.stack([s["stereo_depth"] for s in stereo])
        if keep_ir:
            for side in ("ir_left", "ir_right"):
                arrays[side] = np.stack([s[side] for s in stereo])
        yield str(v), view_attrs(cam, scene, options, v, appearance, labels, hand_identity), arrays


def view_attrs(
    cam: Camera,
    scene: EpisodeScene,
    options: RenderOptions,
    view: int,
    appearance: dict[str, Any],
    labels: dict[str, Any],
    hand_identity: dict[str, Any] | None,
) -> dict[str, Any]:
    """The stored attributes of one view: camera, sensor, label map, sampled appearance and render settings."""
    import sapien

    attrs = cam.attrs()
    sensor: dict[str, Any] = {"model": "pinhole", "stereo": None}
    if scene.sensor is not None:
        cfg = scene.sensor.config
        rgb_from_left, rgb_from_right = scene.sensor.rgb_from_left(), scene.sensor.rgb_from_right()
        sensor = {
            "model": cfg.name,
            "stereo": cfg.as_dict(),
            "ir_left": {"extrinsics": (np.linalg.inv(rgb_from_left) @ cam.extrinsics).tolist()},
            "ir_right": {"extrinsics": (np.linalg.inv(rgb_from_right) @ cam.extrinsics).tolist()},
            "depth_registration": "left IR depth splatted into the colour camera, z-buffered; 0 = invalid",
        }
    attrs["sensor"] = sensor
    attrs["labels"] = labels
    attrs["appearance"] = appearance
    attrs["render"] = {
        "shader": options.shader,
        "seed": int(options.seed),
        "view_index": int(view),
        "randomise": bool(options.randomise),
        "cameras": options.cameras if options.cameras in PRESETS else Path(options.cameras).name,
        "hand_model": hand_identity,
        "software": {"contactart_data": __version__, "sapien": sapien.__version__},
        "depth": "float32 m along camera +z from the depth buffer (float32; resolution < 0.01 mm at 2 m)",
    }
    return attrs


# --------------------------------------------------------------------------------------------------------
# The dataset


def missing_views(episode, wanted: int) -> list[int]:
    """View indices in range(wanted) that the episode does not hold yet."""
    have = set(episode.view_ids())
    return [v for v in range(wanted) if str(v) not in have]


def render_dataset(
    path: str | Path,
    options: RenderOptions,
    episodes: str | None = None,
    workers: int = 1,
    progress: bool = True,
    work_dir: str | Path | None = None,
    ray: RayOptions | None = None,
) -> RenderSummary:
    """Render the missing views of the selected episodes; one commit per episode (its batch of new views).

    With `ray`, each episode is a Ray task on that cluster (contactart_data/scale/), committed in episode order."""
    from contactart_data.store import Dataset

    options.check()
    start = time.perf_counter()
    ds = Dataset.open(path)
    todo = []
    summary = RenderSummary()
    for eid in select_episodes(ds, episodes):
        ep = ds.episode(eid)
        miss = missing_views(ep, options.views)
        summary.views_kept += options.views - len(miss)
        if miss:
            todo.append((eid, miss, int(ep.attrs["n_frames"])))
    total = sum(len(m) * n for _, m, n in todo)
    with tempfile.TemporaryDirectory(prefix="contactart-render-") as tmp:
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        bar = _Progress(total, progress)
        with bar:
            if ray is not None:
                def message(unit, _added) -> str:
                    return _render_message(unit[0], unit[1], options)

                for (eid, miss, n), added in run_units(ds, todo, render_unit, (options,), ray, message):
                    summary.per_episode[eid] = added
                    bar.advance(len(miss) * n)
            elif workers <= 1 or len(todo) <= 1:
                jobs = [(eid, miss) for eid, miss, _ in todo]
                summary.per_episode.update(_render_episodes(str(ds.path), jobs, options, work, bar.advance))
            else:
                ctx = multiprocessing.get_context("spawn")
                with ctx.Pool(min(workers, len(todo))) as pool:
                    jobs = [(str(ds.path), eid, miss, options, str(work)) for eid, miss, _ in todo]
                    for (eid, miss, n), added in zip(todo, pool.imap(_worker, jobs), strict=True):
                        summary.per_episode[eid] = added
                        bar.advance(len(miss) * n)
                    # Let the workers exit on their own: terminating them (the context's exit) can leak
                    # their semaphores, which the resource tracker then warns about.
                    pool.close()
                    pool.join()
    summary.episodes = len(todo)
    summary.views_added = sum(len(v) for v in summary.per_episode.values())
    summary.frames_rendered = total
    summary.seconds = time.perf_counter() - start
    return summary


def _render_message(eid: str, views: list[int], options: RenderOptions) -> str:
    return f"render {eid}: views {','.join(map(str, views))} ({options.width}x{options.height})"


def render_unit(url: str, fork, unit: tuple[str, list[int], int], options: RenderOptions):
    """A Ray task (scale/ray_pipeline.py): render one episode's missing views into the fork; returns the fork and
    the view names added."""
    from contactart_data.store import Dataset, WriteBatch

    eid, views, _ = unit
    ds = Dataset.on_session(url, fork)
    batch = WriteBatch(ds, fork)
    added = []
    with tempfile.TemporaryDirectory(prefix="contactart-render-") as work:
        for name, attrs, arrays in render_episode(ds, eid, views, options, work):
            if batch.add_view(eid, name, attrs, arrays):
                added.append(name)
    return fork, added


def _worker(job) -> list[str]:
    path, eid, miss, options, work = job
    return _render_episodes(path, [(eid, miss)], options, Path(work), None)[eid]


def _render_episodes(
    path: str, jobs: list[tuple[str, list[int]]], options: RenderOptions, work: Path, advance
) -> dict[str, list[str]]:
    """Render the given views of each episode in order; returns the view names added per episode.

    One writer thread compresses and writes each view while the next one renders, and commits each episode's
    batch (one commit per episode) while the next episode renders. At most two views are in memory: the
    one being written and the one being rendered."""
    from contactart_data.store import Dataset

    ds = Dataset.open(path)
    tick = (lambda: advance(1)) if advance is not None else None
    added: dict[str, list[str]] = {}
    pending: list[Future] = []  # the writer's jobs, in order; only the last can still be running

    def writer_busy() -> bool:
        return bool(pending) and not pending[-1].done()

    with ThreadPoolExecutor(1, thread_name_prefix="view-writer") as writer:
        try:
            for eid, views in jobs:
                message = _render_message(eid, views, options)
                scope = ds.write(message)
                batch = scope.__enter__()
                writes: list[tuple[str, Future]] = []
                try:
                    for name, attrs, arrays in render_episode(
                        ds, eid, views, options, work, on_frame=tick, writer_busy=writer_busy
                    ):
                        if pending:
                            pending[-1].result()  # also raises what failed on the writer
                        writes.append((name, writer.submit(batch.add_view, eid, name, attrs, arrays)))
                        pending.append(writes[-1][1])
                except BaseException as exc:
                    futures_wait(pending)
                    scope.__exit__(type(exc), exc, exc.__traceback__)  # discards the episode's batch
                    raise
                pending.append(writer.submit(_commit_episode, scope, eid, writes, added))
        finally:
            futures_wait(pending)
        for fut in pending:
            fut.result()
    return added


def _commit_episode(scope, eid: str, writes: list[tuple[str, Future]], added: dict[str, list[str]]) -> None:
    # Runs on the writer thread after the episode's view writes (same thread, so they are done).
    failed = next((f.exception() for _, f in writes if f.exception() is not None), None)
    if failed is not None:
        scope.__exit__(type(failed), failed, failed.__traceback__)
        raise failed
    scope.__exit__(None, None, None)  # the commit
    added[eid] = [name for name, fut in writes if fut.result()]


class _Progress:
    """A rich progress bar over frame-views, or nothing when disabled."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled = total, enabled and total > 0
        self._progress = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            self._progress = Progress(
                "[progress.description]{task.description}",
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
                transient=True,
            )
            self._progress.__enter__()
            self._task = self._progress.add_task("rendering frame-views", total=self.total)
        return self

    def advance(self, n: int = 1) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, n)

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)
