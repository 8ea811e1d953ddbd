"""Stereo accuracy on an analytic box scene: the scene, its ray-cast ground truth, and error metrics.

The metrics are binned by depth and by distance to depth edges. Tests and benchmarks use the scene; the figure
and tables of docs/stereo.md are drawn from these metrics by docs/make_stereo_figures.py.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from contactart_data.conventions.camera import (
    FAR,
    NEAR,
    extrinsics_from_sapien_pose,
    intrinsics_matrix,
    look_at,
)

# Boxes of known size at known poses, 0.45-1.25 m from the camera below: (centre, half-size, RGB colour).
# Colours set the IR reflectance too (the IR band is rendered in the red channel): box 1 and 4 are IR-dark.
BOXES = (
    ((0.0, 0.0, 0.15), (0.12, 0.10, 0.15), (0.8, 0.3, 0.2)),
    ((0.25, 0.25, 0.08), (0.06, 0.06, 0.08), (0.15, 0.6, 0.8)),
    ((-0.15, -0.3, 0.05), (0.08, 0.05, 0.05), (0.7, 0.7, 0.7)),
    ((0.42, -0.12, 0.06), (0.05, 0.05, 0.06), (0.9, 0.8, 0.6)),
    ((-0.35, 0.15, 0.1), (0.08, 0.08, 0.1), (0.06, 0.3, 0.3)),
)
EYE = (0.75, 0.0, 0.65)
TARGET = (0.0, 0.0, 0.1)
DEPTH_BINS = (0.4, 0.6, 0.8, 1.0, 1.3)
OUTLIER = 0.02  # a valid pixel more than 2% of its depth off counts as an outlier
EDGE_BINS = (0, 1, 2, 3, 5, 8, 12, 1000)


def box_scene(boxes=BOXES, floor: bool = True, floor_color=(0.55, 0.5, 0.45)):
    """A SAPIEN scene with kinematic boxes on a floor at z = 0 and two lights; returns (scene, box entities)."""
    import sapien

    from contactart_data.sim import shared_renderer

    shared_renderer()
    scene = sapien.Scene()
    scene.ambient_light = [0.3, 0.3, 0.3]
    scene.add_directional_light([-0.3, 0.4, -1.0], [1.5, 1.5, 1.5], shadow=False)
    scene.add_point_light([1.0, -1.0, 2.0], [2.0, 2.0, 2.0], shadow=False)
    if floor:
        builder = scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=[*floor_color, 1.0], roughness=0.8)
        builder.add_box_visual(half_size=[3.0, 3.0, 0.01], material=mat)
        floor_actor = builder.build_static(name="floor")
        floor_actor.set_pose(sapien.Pose([0, 0, -0.01]))
    actors = []
    for i, (centre, half, color) in enumerate(boxes):
        builder = scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=[*color, 1.0], roughness=0.6)
        builder.add_box_visual(half_size=list(half), material=mat)
        actor = builder.build_kinematic(name=f"box{i}")
        actor.set_pose(sapien.Pose(list(centre)))
        actors.append(actor)
    return scene, actors


def rgb_camera(scene, width: int, height: int, eye=EYE, target=TARGET, focal: float | None = None):
    """A mount entity posed with look_at carrying a colour camera; returns (mount, camera, K, extrinsics)."""
    import sapien

    from contactart_data.render.cameras import FOCAL_PER_HEIGHT

    f = focal if focal is not None else FOCAL_PER_HEIGHT * height
    k = intrinsics_matrix(f, f, width / 2, height / 2)
    mount = sapien.Entity()
    cam = sapien.render.RenderCameraComponent(width, height)
    cam.set_perspective_parameters(NEAR, FAR, k[0, 0], k[1, 1], k[0, 2], k[1, 2], 0.0)
    mount.add_component(cam)
    pose = look_at(np.array(eye), np.array(target))
    mount.set_pose(sapien.Pose(pose))
    scene.add_entity(mount)
    return mount, cam, k, extrinsics_from_sapien_pose(pose)


def analytic_box_depth(
    boxes, k: np.ndarray, extrinsics: np.ndarray, size: tuple[int, int], floor: bool = True
):
    """Ray-cast z-depth and label (-1 nothing, 0 floor z=0, i+1 box i) of axis-aligned boxes at pixel centres."""
    width, height = size
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dirs_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)
    world_from_cam = np.linalg.inv(extrinsics)
    origin = world_from_cam[:3, 3]
    dirs = dirs_cam @ world_from_cam[:3, :3].T  # point = origin + z * dirs, z the camera z-depth
    best = np.full((height, width), np.inf)
    label = np.full((height, width), -1, dtype=np.int64)
    if floor:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / dirs[..., 2]
        ok = t > 0
        best[ok] = t[ok]
        label[ok] = 0
    for i, (centre, half, _) in enumerate(boxes):
        lo = np.asarray(centre) - np.asarray(half)
        hi = np.asarray(centre) + np.asarray(half)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - origin) / dirs
            t2 = (hi - origin) / dirs
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < best)
        best[hit] = tmin[hit]
        label[hit] = i + 1
    best[~np.isfinite(best)] = 0.0
    return best, label


def edge_distance(depth: np.ndarray, jump: float = 0.02) -> np.ndarray:
    """Pixel distance of every pixel to the nearest depth discontinuity (> `jump` relative between neighbours)."""
    d = depth.astype(np.float32)
    edge = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        a = np.diff(d, axis=axis)
        rel = np.abs(a) > jump * np.maximum(np.minimum(np.delete(d, -1, axis), np.delete(d, 0, axis)), 1e-3)
        if axis == 0:
            edge[:-1] |= rel
            edge[1:] |= rel
        else:
            edge[:, :-1] |= rel
            edge[:, 1:] |= rel
    edge |= d <= 0
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)


def evaluate(
    stereo: np.ndarray, clean: np.ndarray, mask: np.ndarray, ir_left: np.ndarray | None = None
) -> dict[str, Any]:
    """Validity and error of stereo depth against clean depth on `mask` pixels, binned by depth and edge distance."""
    mask = mask & (clean > 0)
    valid = stereo > 0
    err = np.abs(stereo - clean)
    rel = err / np.maximum(clean, 1e-6)
    dist = edge_distance(clean)
    out: dict[str, Any] = {
        "pixels": int(mask.sum()),
        "valid_fraction": float(valid[mask].mean()),
        "median_abs_rel_error": float(np.median(rel[mask & valid])),
        "median_abs_error_m": float(np.median(err[mask & valid])),
        "p95_abs_rel_error": float(np.percentile(rel[mask & valid], 95)),
        "by_depth": [],
        "by_edge_distance": [],
    }
    for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:], strict=True):
        m = mask & (clean >= lo) & (clean < hi)
        out["by_depth"].append(_bin(f"{lo:.1f}-{hi:.1f} m", m, valid, rel))
    for lo, hi in zip(EDGE_BINS[:-1], EDGE_BINS[1:], strict=True):
        m = mask & (dist >= lo) & (dist < hi)
        out["by_edge_distance"].append(_bin(f"{lo}-{hi} px" if hi < 1000 else f">={lo} px", m, valid, rel))
    near, far = mask & (dist < 3), mask & (dist >= 8)
    out["edge"] = {
        "near_edge_px": 3,
        "interior_px": 8,
        "invalid_near_edge": float(1 - valid[near].mean()) if near.any() else None,
        "invalid_interior": float(1 - valid[far].mean()) if far.any() else None,
        "mean_abs_rel_error_near_edge": float(rel[near & valid].mean()) if (near & valid).any() else None,
        "mean_abs_rel_error_interior": float(rel[far & valid].mean()) if (far & valid).any() else None,
        "p90_abs_rel_error_near_edge": float(np.percentile(rel[near & valid], 90))
        if (near & valid).any()
        else None,
        "p90_abs_rel_error_interior": float(np.percentile(rel[far & valid], 90))
        if (far & valid).any()
        else None,
    }
    if ir_left is not None:
        out["ir_mean"] = float(ir_left.mean())
        out["ir_saturated"] = float((ir_left == 255).mean())
    return out


def _bin(name: str, m: np.ndarray, valid: np.ndarray, rel: np.ndarray) -> dict[str, Any]:
    n = int(m.sum())
    ok = m & valid
    return {
        "bin": name,
        "pixels": n,
        "valid": float(valid[m].mean()) if n else None,
        "median_rel": float(np.median(rel[ok])) if ok.any() else None,
        "p90_rel": float(np.percentile(rel[ok], 90)) if ok.any() else None,
        "outliers": float((rel[ok] > OUTLIER).mean()) if ok.any() else None,
    }


def run_box_scene(
    config=None, width: int = 640, height: int = 480, seed: int = 0, repeats: int = 1
) -> dict[str, Any]:
    """Render the box scene with a stereo config; return images, metrics and timings (render, match, register)."""
    from contactart_data.render.stereo import ActiveStereoSensor, d415, register_depth

    cfg = config or d415()
    scene, _ = box_scene()
    mount, cam, k, extr = rgb_camera(scene, width, height)
    sensor = ActiveStereoSensor(scene, mount, cfg)
    clean, label = analytic_box_depth(BOXES, k, extr, (width, height))
    rng = np.random.default_rng(seed)
    times = {"ir_render": [], "match": [], "register": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        left, right = sensor.capture_ir(rng)
        t1 = time.perf_counter()
        depth_ir = sensor.depth_from_ir(left, right)
        t2 = time.perf_counter()
        stereo = register_depth(depth_ir, cfg.ir_intrinsics, k, sensor.rgb_from_left(), (width, height))
        t3 = time.perf_counter()
        times["ir_render"].append(t1 - t0)
        times["match"].append(t2 - t1)
        times["register"].append(t3 - t2)
    # The floor is rendered as a finite 6 m slab; compare only where the analytic floor is inside it.
    metrics = evaluate(stereo, clean, label >= 1, left)
    metrics["scene"] = evaluate(stereo, clean, (label >= 0) & (clean < 3.0), left)
    metrics["by_box"] = [
        {
            "box": i,
            "ir_albedo": float(BOXES[i][2][0]),
            **_bin(f"box {i}", label == i + 1, stereo > 0, np.abs(stereo - clean) / np.maximum(clean, 1e-6)),
        }
        for i in range(len(BOXES))
    ]
    metrics["timing_s"] = {k_: float(np.median(v)) for k_, v in times.items()}
    return {
        "ir_left": left,
        "ir_right": right,
        "clean": clean,
        "label": label,
        "stereo": stereo,
        "metrics": metrics,
    }
