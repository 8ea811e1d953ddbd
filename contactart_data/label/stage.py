"""The label stage: object-level contact maps for every episode, written beside the episode, resumable."""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from contactart_data.contact import (
    EXACT_WITHIN,
    auto_sample_count,
    contact_distances,
    hand_vertices,
    label_precision,
    physics_agreement,
    posed_samples,
    surface_sample_seed,
    surface_samples,
)
from contactart_data.contact.distance import MeshIndex
from contactart_data.conventions.labelsets import cloud_exact_within, object_set_name, pointcloud_set_name
from contactart_data.conventions.seeds import stable_seed
from contactart_data.errors import ContactArtError
from contactart_data.scale import RayOptions, run_units
from contactart_data.store import Dataset


def parse_samples(value: str | int) -> int | str:
    """'auto' or a positive sample count."""
    if value == "auto":
        return "auto"
    try:
        count = int(value)
    except (TypeError, ValueError):
        count = 0
    if count < 1:
        raise ContactArtError(f"surface_samples= must be 'auto' or a count >= 1, got {value!r}")
    return count


@dataclass(frozen=True)
class LabelOptions:
    """Which labels to make: the contact threshold, object surface samples, and the labelled point clouds.

    The CLI's defaults and the recipe's `label:` keys come from these fields."""

    threshold: float = 0.005  # metres: a surface sample closer than this to the hand mesh is in contact
    # Surface samples per instance: a count, or "auto" for one per (6 mm)^2 of surface (>= 4096). At a fixed
    # 4096 a cabinet's samples are ~2.5 cm apart and 14% of its PhysX contacts had a labelled sample within
    # 1 cm, 100% with auto (docs/labels.md).
    surface_samples: int | str = "auto"
    points: int = 1024  # points per labelled partial point cloud
    depth: str = "stereo"  # stereo | clean | both: the rendered depth the point clouds come from

    def check(self) -> LabelOptions:
        """Raise ContactArtError naming the first bad option; return self (surface_samples parsed)."""
        if not self.threshold > 0:
            raise ContactArtError(f"threshold= must be > 0 m, got {self.threshold}")
        samples = parse_samples(self.surface_samples)
        if self.depth not in ("stereo", "clean", "both"):
            raise ContactArtError(f"depth= must be stereo, clean or both, got {self.depth!r}")
        if self.points < 1:
            raise ContactArtError(f"points= must be >= 1, got {self.points}")
        return dataclasses.replace(self, surface_samples=samples)

    @property
    def depth_kinds(self) -> list[str]:
        """The depth kinds of the point-cloud sets."""
        return ["stereo", "clean"] if self.depth == "both" else [self.depth]

    @property
    def object_set(self) -> str:
        """Name of the object-level label set these options make."""
        return object_set_name(self.threshold, self.surface_samples)


@dataclass
class LabelSummary:
    """What a label run did."""

    labelset: str
    labelled: int = 0
    skipped: int = 0
    frames: int = 0
    seconds: float = 0.0
    agreement: dict = field(default_factory=dict)  # category -> pooled physics agreement
    clouds: int = 0  # (episode, view, depth kind) point-cloud sets written
    cloud_frames: int = 0


def label_episode(
    ds: Dataset, episode_id: str, threshold: float, count: int | str, asset_cache: Path, model
) -> tuple:
    """Label one episode: (attrs, arrays) of its object-level contact set."""
    ep = ds.episode(episode_id)
    asset_id = ep.attrs["asset_id"]
    folder = ds.export_asset(asset_id, asset_cache)
    meta = ds.asset_meta(asset_id)
    requested = count
    if count == "auto":
        count = auto_sample_count(folder, meta, ep.attrs["link_names"])
    seed = surface_sample_seed(asset_id, ds.attrs["schema_version"])
    points, normals, links = surface_samples(folder, meta, ep.attrs["link_names"], count, seed)
    world = posed_samples(ep["sim/link_pose"], points.astype(np.float64), links)
    verts = hand_vertices(model, ep["sim/hand_pose"], ep["sim/hand_shape"], ep["sim/hand_trans"])
    distance = contact_distances(world, verts, np.asarray(model.f))
    contact = distance < threshold
    agreement = physics_agreement(ep["sim/contact_position"], ep["sim/contact_offsets"], world, contact)
    agreement.update(label_precision(ep["sim/contact_position"], ep["sim/contact_offsets"], world, contact))
    attrs = {
        "kind": "object_contact",
        "threshold": float(threshold),
        "surface_samples": int(count),
        "surface_samples_requested": requested,
        "seed": seed,
        "hand_model": dict(ds.hand_model or {}),
        "exact_within": EXACT_WITHIN,
        "agreement": agreement,
    }
    arrays = {
        "sample_points": points,
        "sample_normals": normals,
        "sample_links": links,
        "distance": np.minimum(distance, 60000.0).astype(np.float16),
        "contact": contact,
    }
    return attrs, arrays


class EpisodeHand:
    """An episode's hand for the point-cloud labeller: its MANO pose and translation, the vertices of every frame,
    the rest wrist, and each frame's MeshIndex, built once and shared by every view and depth kind of the
    episode."""

    def __init__(self, ep, model):
        from contactart_data.hand import rest_wrist

        sim = ep.read_arrays(["sim/hand_pose", "sim/hand_shape", "sim/hand_trans"])
        self.pose, self.trans = sim["sim/hand_pose"], sim["sim/hand_trans"]
        self.verts = hand_vertices(model, self.pose, sim["sim/hand_shape"], self.trans)
        self.wrist = rest_wrist(model, sim["sim/hand_shape"])
        self.faces = np.asarray(model.f)
        self._meshes: dict[int, MeshIndex] = {}

    def mesh(self, t: int) -> MeshIndex:
        """The hand mesh of frame t, indexed for point_mesh_distance."""
        if t not in self._meshes:
            self._meshes[t] = MeshIndex(self.verts[t], self.faces)
        return self._meshes[t]


def label_view(ds: Dataset, episode_id: str, view: str, depth_kind: str, n_points: int, threshold: float,
               model, hand: EpisodeHand | None = None) -> tuple[dict, dict]:
    """Labelled point clouds of every frame of one view: (attrs, arrays) of its label set. `hand`: the episode's
    EpisodeHand, when several views of it are labelled (built here otherwise)."""
    from contactart_data.label.pointcloud import frame_ground_truth, label_frame

    ep = ds.episode(episode_id)
    vattrs = ep.view_attrs(view)
    if depth_kind == "stereo" and "stereo_depth" not in ep.view_arrays(view):
        raise ContactArtError(
            f"episode {episode_id} view {view} has no stereo_depth: render with --stereo d415, or use --depth clean"
        )
    meta = ds.asset_meta(ep.attrs["asset_id"])
    links = ep.attrs["link_names"]
    K = np.asarray(vattrs["intrinsics"], dtype=np.float64)
    E = np.asarray(vattrs["extrinsics"], dtype=np.float64)
    images = [f"views/{view}/segmentation", f"views/{view}/depth"]
    if depth_kind == "stereo":
        images.append(f"views/{view}/stereo_depth")
    sim = ep.read_arrays(["sim/link_pose", "sim/qpos", "sim/hand_keypoints"])  # one request for the three
    link_pose, qpos, keypoints = sim["sim/link_pose"], sim["sim/qpos"], sim["sim/hand_keypoints"]
    hand = EpisodeHand(ep, model) if hand is None else hand
    seed = stable_seed(episode_id, view, depth_kind, n_points)
    rng = np.random.default_rng(seed)
    frames = []
    n_frames = int(ep.attrs["n_frames"])
    # Frames are read a shard at a time (32 frames, docs/format.md; ~100 MB at 640 x 480) by read_frames: one
    # request per array and shard, where reading frame by frame through zarr cost half of this stage's time (8.5
    # of 17 ms a 320 x 240 frame-view; 1.3 ms for the three arrays of a frame now).
    arr = ep.array(images[0])
    block_len = int((arr.shards or arr.chunks)[0])
    for t in range(n_frames):
        if t % block_len == 0:
            block = ep.read_frames(images, range(t, min(t + block_len, n_frames)))
            seg_b, clean_b = block[images[0]], block[images[1]]
            depth_b = block[images[2]] if depth_kind == "stereo" else clean_b
        i = t % block_len
        cloud = label_frame(seg=seg_b[i], clean_depth=clean_b[i], depth=depth_b[i], intrinsics=K, extrinsics=E,
                            link_pose_t=link_pose[t], meta=meta, link_names=links, hand_verts=hand.verts[t],
                            hand_faces=hand.faces, n_points=n_points, threshold=threshold, rng=rng,
                            hand_mesh=hand.mesh(t))
        gt = frame_ground_truth(extrinsics=E, link_pose_t=link_pose[t], meta=meta, link_names=links,
                                qpos_t=qpos[t], hand_pose_t=hand.pose[t], hand_trans_t=hand.trans[t],
                                hand_keypoints_t=keypoints[t], rest_wrist=hand.wrist)
        frames.append({**cloud, **gt})
    arrays = {k: np.stack([f[k] for f in frames]) for k in frames[0] if k != "part_valid"}
    arrays["part_valid"] = frames[0]["part_valid"]
    attrs = {
        "kind": "pointcloud",
        "view": view,
        "depth": depth_kind,
        "points": int(n_points),
        "threshold": float(threshold),
        "exact_within": cloud_exact_within(threshold),
        "seed": seed,
        "hand_model": dict(ds.hand_model or {}),
        "intrinsics": K.tolist(),
        "padded_frames": int((arrays["valid"] < n_points).sum()),
    }
    return attrs, arrays


def label_unit(url: str, fork, unit: tuple[str, bool, list[tuple[str, str, str]]], options: LabelOptions):
    """A Ray task (scale/ray_pipeline.py): one episode's missing label sets written into the fork; returns the fork
    and (object-set agreement or None, contact frames, [cloud frames per set])."""
    from contactart_data.hand import load_hand_model_for
    from contactart_data.store import WriteBatch

    eid, do_object, clouds = unit
    ds = Dataset.on_session(url, fork)
    batch = WriteBatch(ds, fork)
    model = load_hand_model_for(ds.hand_model, where=url)
    agreement, frames, cloud_frames = None, 0, []
    with tempfile.TemporaryDirectory(prefix="contactart-label-") as cache:
        if do_object:
            attrs, arrays = label_episode(ds, eid, options.threshold, options.surface_samples, Path(cache), model)
            batch.add_labels(eid, options.object_set, attrs, arrays)
            agreement, frames = attrs["agreement"], int(arrays["contact"].shape[0])
        hand = EpisodeHand(ds.episode(eid), model) if clouds else None
        for view, kind, set_name in clouds:
            attrs, arrays = label_view(ds, eid, view, kind, options.points, options.threshold, model, hand)
            batch.add_labels(eid, set_name, attrs, arrays)
            cloud_frames.append(int(arrays["points"].shape[0]))
    return fork, (agreement, frames, cloud_frames)


def _pool(pooled: dict[str, list[int]], category: str, agreement: dict) -> None:
    agg = pooled.setdefault(category, [0, 0])
    agg[0] += round(agreement["physics_matched"] * agreement["physics_contacts"]) if (
        agreement["physics_contacts"]) else 0
    agg[1] += agreement["physics_contacts"]


def label_contacts(
    path: str | os.PathLike,
    options: LabelOptions | None = None,
    *,
    episodes: str | None = None,
    progress: bool = True,
    ray: RayOptions | None = None,
) -> LabelSummary:
    """Object-level contact maps for every episode, and labelled point clouds for every rendered view;
    skips what is already labelled. With `ray`, each episode's sets are one Ray task (one commit per episode)."""
    from contactart_data.hand import load_hand_model_for

    o = (options or LabelOptions()).check()
    threshold, surface_samples, points = o.threshold, o.surface_samples, o.points
    ds = Dataset.open(path)
    name = o.object_set
    summary = LabelSummary(name)
    ids = ds.select_episodes(episodes)
    if not ids:
        raise ContactArtError(f"{path} has no episodes: run `contactart record {path} --category ...` first")
    model = load_hand_model_for(ds.hand_model, where=str(path))
    todo = [e for e in ids if name not in ds.episode(e).label_sets()]
    summary.skipped = len(ids) - len(todo)
    cloud_todo = []
    for eid in ids:
        ep = ds.episode(eid)
        present = set(ep.label_sets())
        for view in ep.view_ids():
            for kind in o.depth_kinds:
                set_name = pointcloud_set_name(view, kind, points, threshold)
                if set_name not in present:
                    cloud_todo.append((eid, view, kind, set_name))
    pooled: dict[str, list[int]] = {}
    start = time.perf_counter()
    columns = [TextColumn("[bold]label"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    with tempfile.TemporaryDirectory(prefix="contactart-label-") as cache, Progress(
        *columns, disable=not progress
    ) as bar:
        job = bar.add_task("label", total=len(todo) + len(cloud_todo))
        if ray is not None:
            units = [(eid, eid in todo, [(v, k, n) for e, v, k, n in cloud_todo if e == eid]) for eid in ids]
            units = [u for u in units if u[1] or u[2]]

            def message(unit, _result) -> str:
                eid, do_object, clouds = unit
                return f"label {eid}: {int(do_object) + len(clouds)} sets"

            for (eid, do_object, clouds), (agreement, frames, cloud_frames) in run_units(
                ds, units, label_unit, (o,), ray, message
            ):
                if do_object:
                    _pool(pooled, ds.episode(eid).attrs["category"], agreement)
                    summary.labelled += 1
                    summary.frames += frames
                summary.clouds += len(clouds)
                summary.cloud_frames += sum(cloud_frames)
                bar.update(job, advance=int(do_object) + len(clouds))
            todo, cloud_todo = [], []
        for eid in todo:
            attrs, arrays = label_episode(ds, eid, threshold, surface_samples, Path(cache), model)
            with ds.write(f"label {name} {eid}") as batch:
                batch.add_labels(eid, name, attrs, arrays)
            _pool(pooled, ds.episode(eid).attrs["category"], attrs["agreement"])
            summary.labelled += 1
            summary.frames += int(arrays["contact"].shape[0])
            bar.update(job, advance=1)
        hand, hand_of = None, None
        for eid, view, kind, set_name in cloud_todo:  # grouped by episode: its views share one EpisodeHand
            if hand is None or hand_of != eid:
                hand, hand_of = EpisodeHand(ds.episode(eid), model), eid
            attrs, arrays = label_view(ds, eid, view, kind, points, threshold, model, hand)
            with ds.write(f"label {set_name} {eid}") as batch:
                batch.add_labels(eid, set_name, attrs, arrays)
            summary.clouds += 1
            summary.cloud_frames += int(arrays["points"].shape[0])
            bar.update(job, advance=1)
    summary.seconds = time.perf_counter() - start
    summary.agreement = {c: (m / n if n else float("nan")) for c, (m, n) in pooled.items()}
    return summary
