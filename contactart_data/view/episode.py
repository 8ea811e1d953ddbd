"""Log one stored episode to rerun: posed part meshes, boxes, the hand, contacts, and every rendered camera."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from contactart_data.assets import read_urdf
from contactart_data.assets.mesh import link_mesh
from contactart_data.conventions.nocs import BOX_EDGES, box_corners
from contactart_data.errors import ContactArtError
from contactart_data.store import Dataset, parse_location

PART_COLOURS = np.array(
    [[200, 200, 200], [230, 120, 60], [70, 150, 230], [90, 200, 120], [220, 80, 160], [240, 200, 60],
     [140, 100, 220], [60, 200, 200]], dtype=np.uint8
)
HAND_COLOUR = (240, 190, 160)


def _heat(distance: np.ndarray, scale: float) -> np.ndarray:
    """Red (touching) to blue (at `scale` or farther)."""
    s = np.clip(distance / scale, 0.0, 1.0)[:, None]
    return (np.array([255, 40, 20]) * (1 - s) + np.array([40, 80, 255]) * s).astype(np.uint8)


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.asarray([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]])


def log_episode(
    ds: Dataset,
    episode_id: str,
    recording: rr.RecordingStream,
    *,
    views: list[str] | None = None,
    every: int = 1,
    max_points: int = 20000,
    labelset: str | None = None,
) -> dict:
    """Log the episode on the `frame` timeline; returns what was logged (entity paths, frames)."""
    if every < 1:
        raise ContactArtError(f"every= must be >= 1, got {every}")
    ep = ds.episode(episode_id)
    all_views = ep.view_ids()
    views = all_views if views is None else views
    missing = [v for v in views if v not in all_views]
    if missing:
        raise ContactArtError(f"episode {episode_id} has no view {missing[0]!r} (views: {', '.join(all_views) or 'none'})")
    links = ep.attrs["link_names"]
    meta = ds.asset_meta(ep.attrs["asset_id"])
    parts = {p["link"]: p for p in meta["parts"]}
    rec = recording
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    with tempfile.TemporaryDirectory(prefix="contactart-view-") as tmp:
        folder = ds.export_asset(ep.attrs["asset_id"], Path(tmp))
        robot = read_urdf(folder / meta["urdf"])
        for i, name in enumerate(links):
            mesh = link_mesh(robot, name, folder)
            if mesh is None:
                continue
            colour = PART_COLOURS[i % len(PART_COLOURS)]
            rec.log(f"world/object/{name}/mesh", rr.Mesh3D(
                vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
                triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
                vertex_normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
                albedo_factor=[*colour, 255]), static=True)
            part = parts.get(name)
            if part is not None:
                # The canonical box is in the object frame at rest: carry it into the link frame once.
                rest = np.asarray(part["rest_pose"], dtype=np.float64)
                corners = box_corners(np.asarray(part["box"]["center"]), np.asarray(part["box"]["extents"]))
                local = (corners - rest[:3, 3]) @ rest[:3, :3]
                rec.log(f"world/object/{name}/box", rr.LineStrips3D(
                    [[local[a], local[b]] for a, b in BOX_EDGES], colors=[255, 230, 0], radii=0.0025), static=True)
    faces = None
    labels = None
    if labelset is None:
        sets = [s for s in ep.label_sets() if s.startswith("object_")]
        labelset = sets[0] if sets else None
    if labelset is not None:
        labels = f"labels/{labelset}"
        sample_points = ep[f"{labels}/sample_points"].astype(np.float64)
        sample_links = ep[f"{labels}/sample_links"]
        distance = ep.lazy(f"{labels}/distance")
        threshold = float(ep.label_attrs(labelset)["threshold"])
    from contactart_data.contact import posed_samples
    from contactart_data.hand import load_hand_model_for, posed_vertices

    model = load_hand_model_for(ds.hand_model, where=str(ds.path))
    faces = np.asarray(model.f, dtype=np.uint32)
    frames = list(range(0, int(ep.attrs["n_frames"]), every))
    link_pose = ep["sim/link_pose"]
    verts = posed_vertices(model, ep["sim/hand_pose"][frames], ep["sim/hand_shape"], ep["sim/hand_trans"][frames])
    offsets = ep["sim/contact_offsets"]
    c_pos, c_nrm = ep["sim/contact_position"], ep["sim/contact_normal"]
    cams = _log_cameras(ep, views, rec)
    for k, t in enumerate(frames):
        rec.set_time("frame", sequence=t)
        for i, name in enumerate(links):
            rec.log(f"world/object/{name}", rr.Transform3D(translation=link_pose[t, i, :3],
                                                           quaternion=_xyzw(link_pose[t, i, 3:])))
        rec.log("world/hand", rr.Mesh3D(vertex_positions=verts[k].astype(np.float32), triangle_indices=faces,
                                        albedo_factor=[*HAND_COLOUR, 255]))
        lo, hi = offsets[t], offsets[t + 1]
        rec.log("world/contacts/physics", rr.Points3D(c_pos[lo:hi], colors=[255, 255, 0], radii=0.003))
        rec.log("world/contacts/normals", rr.Arrows3D(origins=c_pos[lo:hi], vectors=0.03 * c_nrm[lo:hi],
                                                       colors=[255, 255, 0]))
        if labels is not None:
            world = posed_samples(link_pose[t : t + 1], sample_points, sample_links)[0]
            d = distance[t].astype(np.float32)
            near = np.flatnonzero(d < 4 * threshold)
            if len(near) > max_points:
                near = near[np.argsort(d[near])[:max_points]]
            rec.log("world/contacts/map", rr.Points3D(world[near], colors=_heat(d[near], 4 * threshold),
                                                       radii=0.003))
        for view, arrays in cams.items():
            base = f"world/cameras/{view}"
            rec.log(f"{base}/image/rgb", rr.Image(arrays["rgb"][t]))
            rec.log(f"{base}/image/depth", rr.DepthImage(arrays["depth"][t], meter=1.0))
            if "stereo_depth" in arrays:
                rec.log(f"{base}/image/stereo_depth", rr.DepthImage(arrays["stereo_depth"][t], meter=1.0))
            rec.log(f"{base}/image/segmentation", rr.SegmentationImage(arrays["segmentation"][t]))
    rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="3D"),
        *([rrb.Vertical(*[rrb.Spatial2DView(origin=f"world/cameras/{v}/image", name=f"camera {v}")
                          for v in cams])] if cams else []),
    )))
    return {"frames": frames, "views": list(cams), "labelset": labelset, "links": links}


def _log_cameras(ep, views: list[str], rec: rr.RecordingStream) -> dict[str, dict]:
    cams = {}
    for view in views:
        attrs = ep.view_attrs(view)
        extrinsics = np.asarray(attrs["extrinsics"], dtype=np.float64)
        world_from_cam = np.linalg.inv(extrinsics)
        base = f"world/cameras/{view}"
        rec.log(base, rr.Transform3D(translation=world_from_cam[:3, 3], mat3x3=world_from_cam[:3, :3]), static=True)
        rec.log(f"{base}/image", rr.Pinhole(image_from_camera=np.asarray(attrs["intrinsics"]),
                                            resolution=[attrs["width"], attrs["height"]],
                                            camera_xyz=rr.ViewCoordinates.RDF), static=True)
        label_map = attrs.get("labels") or {}
        if label_map:
            rec.log(f"{base}/image/segmentation", rr.AnnotationContext(
                [(int(k), v.get("link") or v["kind"]) for k, v in label_map.items()]), static=True)
        names = ["rgb", "depth", "segmentation", "stereo_depth"]
        present = ep.view_arrays(view)
        cams[view] = {n: ep.lazy(f"views/{view}/{n}") for n in names if n in present}
    return cams


def view_episode(
    path: str,
    episode_id: str,
    *,
    at: str | None = None,
    views: list[str] | None = None,
    save: str | None = None,
    spawn: bool = False,
    serve: bool = False,
    every: int = 1,
    max_points: int = 20000,
) -> dict:
    """Open the dataset, log one episode to a rerun recording: saved to `save`, a spawned viewer, or served
    to a web viewer on localhost (`serve`)."""
    ds = Dataset.open(path, at=at)
    if not ds.has_episode(episode_id):
        raise ContactArtError(f"no episode {episode_id!r} in {path}; list them with `contactart info {path} --json`")
    rec = rr.RecordingStream("contactart", recording_id=f"{parse_location(path).name}/{episode_id}")
    if spawn or serve:
        if spawn:
            rec.spawn()
        else:
            url = rec.serve_grpc()
            rr.serve_web_viewer(open_browser=False, connect_to=url)
        return _log_and_flush(ds, episode_id, rec, views, every, max_points)
    # A file is written beside its destination and renamed when complete, so a failed run (a missing view, a
    # hand-model mismatch) leaves no half-written .rrd, and an existing file is replaced only by a whole one.
    partial = Path(f"{save}.partial-{os.getpid()}")
    try:
        rec.save(str(partial))
        info = _log_and_flush(ds, episode_id, rec, views, every, max_points)
        rec.disconnect()
        partial.replace(save)
    finally:
        partial.unlink(missing_ok=True)
    return info


def _log_and_flush(ds: Dataset, episode_id: str, rec: rr.RecordingStream, views: list[str] | None, every: int,
                   max_points: int) -> dict:
    info = log_episode(ds, episode_id, rec, views=views, every=every, max_points=max_points)
    rec.flush()
    return info
