"""Stereo accuracy on an analytic box scene: error by depth and by distance to depth edges, and its figure.

`python -m contactart_data.render.stereo_eval --out docs/img/stereo_errors.png` renders the scene with the
D415 preset, prints the tables of docs/stereo.md and draws the figure (OpenCV only, no matplotlib).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import cv2
import numpy as np

from contactart_data.conventions.camera import extrinsics_from_sapien_pose, intrinsics_matrix, look_at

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
    cam.set_perspective_parameters(0.05, 20.0, k[0, 0], k[1, 1], k[0, 2], k[1, 2], 0.0)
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


# --------------------------------------------------------------------------------------------------------
# The figure


def _bars(title: str, rows: list[dict[str, Any]], size=(560, 300)) -> np.ndarray:
    """A bar chart per bin: median relative error (blue), outliers > 2% (orange), invalid (red), all in %."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    left, bottom, top = 30, h - 45, 40
    series = [
        ([100 * (r["median_rel"] or 0) for r in rows], (200, 120, 40), 1.0),
        ([100 * (r["outliers"] or 0) for r in rows], (40, 150, 240), 10.0),
        ([100 * (1 - r["valid"]) if r["valid"] is not None else 0 for r in rows], (60, 60, 220), 10.0),
    ]
    slot = (w - left - 20) / max(len(rows), 1)
    bar = (slot - 8) / len(series)
    cv2.line(img, (left, bottom), (w - 10, bottom), (0, 0, 0), 1)
    for k, (vals, colour, floor) in enumerate(series):
        vmax = max(floor, max(vals) * 1.15)
        for i, val in enumerate(vals):
            x = int(left + i * slot + 4 + k * bar)
            hh = int((bottom - top) * val / vmax)
            cv2.rectangle(img, (x, bottom - hh), (int(x + bar) - 2, bottom), colour, -1)
            cv2.putText(
                img,
                f"{val:.1f}" if k else f"{val:.2f}",
                (x, bottom - hh - 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.3,
                tuple(int(c * 0.7) for c in colour),
                1,
            )
    for i, r in enumerate(rows):
        x = int(left + i * slot + 4)
        cv2.putText(img, r["bin"], (x, bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1)
        cv2.putText(img, f"n={r['pixels']}", (x, bottom + 32), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (90, 90, 90), 1)
    cv2.putText(
        img,
        "% of pixels - blue: median |err|/depth  orange: err > 2%  red: invalid (own scale each)",
        (10, h - 4),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.34,
        (60, 60, 60),
        1,
    )
    return img


def _colour_depth(d: np.ndarray, lo: float = 0.3, hi: float = 1.6) -> np.ndarray:
    x = np.clip((d - lo) / (hi - lo), 0, 1)
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[d <= 0] = 0
    return img


def figure(result: dict[str, Any]) -> np.ndarray:
    """Panels: IR left, clean depth, stereo depth, error map; then the two histograms."""
    clean, stereo, label = result["clean"], result["stereo"], result["label"]
    h, w = clean.shape
    ir = cv2.cvtColor(cv2.resize(result["ir_left"], (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
    err = np.abs(stereo - clean) / np.maximum(clean, 1e-6)
    err_img = cv2.applyColorMap((255 * np.clip(err / 0.03, 0, 1)).astype(np.uint8), cv2.COLORMAP_INFERNO)
    err_img[stereo <= 0] = (255, 255, 255)
    err_img[label < 0] = 0
    panels = [ir, _colour_depth(clean), _colour_depth(stereo), err_img]
    names = [
        "left IR (pattern)",
        "clean depth",
        "stereo depth (0 = black)",
        "|err|/depth 0-3% (white = invalid)",
    ]
    small = []
    for p, n in zip(panels, names, strict=True):
        p = cv2.resize(p, (280, int(280 * h / w)), interpolation=cv2.INTER_AREA)
        cv2.putText(p, n, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(p, n, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        small.append(p)
    top = np.concatenate(small, axis=1)
    m = result["metrics"]
    bars = np.concatenate(
        [
            _bars("object pixels by clean depth", m["by_depth"], (560, 300)),
            _bars("object pixels by distance to a depth edge", m["by_edge_distance"], (560, 300)),
        ],
        axis=1,
    )
    return np.concatenate([top, bars], axis=0)


SWEEP = (
    ("default (fast matcher)", {}),
    ("d415 matcher (7x7, P1 8, P2 32 per px, uniqueness 15)", {"matcher": "d415"}),
    ("no IR noise", {"speckle_shape": 0.0, "thermal_sigma": 0.0}),
    ("strong IR noise (speckle shape 100, thermal 2)", {"speckle_shape": 100.0, "thermal_sigma": 2.0}),
    ("optical blur 0.6 px", {"blur_sigma": 0.6}),
    ("optical blur 1.2 px", {"blur_sigma": 1.2}),
    ("projector power 0.1", {"projector_power": 0.1}),
    ("projector power 1.0 (SAPIEN's)", {"projector_power": 1.0}),
    ("visible light leak 1.0 (no IR mode)", {"ambient_ir": 1.0}),
    ("IR 424x240", {"ir_width": 424}),
)


def sweep(width: int = 640, height: int = 480) -> list[dict[str, Any]]:
    """Metrics of the knob variations in SWEEP, one box-scene render each."""
    from contactart_data.render.stereo import d415

    rows = []
    for name, knobs in SWEEP:
        knobs = dict(knobs)
        cfg = d415(knobs.pop("ir_width", 848), matcher=knobs.pop("matcher", "fast"), **knobs)
        m = run_box_scene(cfg, width, height, repeats=2)["metrics"]
        rows.append(
            {
                "variant": name,
                **{k: m[k] for k in ("valid_fraction", "median_abs_rel_error", "p95_abs_rel_error")},
                "edge": m["edge"],
                "ir_saturated": m["ir_saturated"],
                "timing_s": m["timing_s"],
                "dark_box_valid": m["by_box"][4]["valid"],
                "dark_box_median_rel": m["by_box"][4]["median_rel"],
            }
        )
    return rows


def _pct(x: float | None, nd: int = 2) -> str:
    return "-" if x is None else f"{100 * x:.{nd}f}"


def sweep_table(rows: list[dict[str, Any]]) -> str:
    """The sweep as a markdown table."""
    lines = [
        "| variant | valid % | median err % | p95 err % | err near edge / interior % | invalid near edge / "
        "interior % | dark box valid % / err % | IR saturated % | match s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = r["edge"]
        lines.append(
            f"| {r['variant']} | {_pct(r['valid_fraction'], 1)} | {_pct(r['median_abs_rel_error'])} | "
            f"{_pct(r['p95_abs_rel_error'])} | {_pct(e['mean_abs_rel_error_near_edge'])} / "
            f"{_pct(e['mean_abs_rel_error_interior'])} | {_pct(e['invalid_near_edge'], 1)} / "
            f"{_pct(e['invalid_interior'], 1)} | {_pct(r['dark_box_valid'], 1)} / {_pct(r['dark_box_median_rel'])} | "
            f"{_pct(r['ir_saturated'], 1)} | {r['timing_s']['match']:.3f} |"
        )
    return "\n".join(lines)


def bins_table(rows: list[dict[str, Any]], what: str) -> str:
    """A histogram (by depth or by edge distance) as a markdown table."""
    lines = [
        f"| {what} | pixels | valid % | median err % | p90 err % | err > 2% (of valid) % |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['bin']} | {r['pixels']} | {_pct(r['valid'], 1)} | {_pct(r['median_rel'])} | "
            f"{_pct(r['p90_rel'])} | {_pct(r['outliers'], 1)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command line: render the box scene, print metrics and tables, write the figure, optionally sweep knobs."""
    from contactart_data.render.stereo import d415

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="PNG to write (e.g. docs/img/stereo_errors.png)")
    parser.add_argument("--matcher", default="fast")
    parser.add_argument("--ir-width", type=int, default=848)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sweep", action="store_true", help="also print the knob sweep table")
    parser.add_argument("--json", action="store_true", help="print the full metrics as JSON")
    args = parser.parse_args(argv)
    result = run_box_scene(d415(args.ir_width, matcher=args.matcher), repeats=args.repeats)
    m = result["metrics"]
    if args.json:
        print(json.dumps(m, indent=1))
    print(
        f"object pixels {m['pixels']}: valid {_pct(m['valid_fraction'], 1)} %, median |err|/depth "
        f"{_pct(m['median_abs_rel_error'])} % ({1000 * m['median_abs_error_m']:.2f} mm), timing {m['timing_s']}"
    )
    print(json.dumps(m["edge"]))
    print(bins_table(m["by_depth"], "clean depth"))
    print(bins_table(m["by_edge_distance"], "distance to depth edge"))
    print(bins_table(m["by_box"], "box"))
    if args.out:
        cv2.imwrite(args.out, figure(result))
    if args.sweep:
        print(sweep_table(sweep()))


if __name__ == "__main__":
    main()
