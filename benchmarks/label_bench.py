"""Label benchmark: object-level contact map frames/s, next to a nearest-vertex-only baseline in the same run.

Run: .venv/bin/python benchmarks/label_bench.py [--categories laptop,drawer] [--repeats 3]
        [--pc-width 320 --pc-height 240 --pc-stereo-width 424 --pc-points 1024]
Each category: one scripted episode recorded on procedural instance 0, labelled with --surface-samples auto.
The baseline is a KD-tree query of the same posed samples against the hand's vertices (no triangles), the
cheapest approximate distance; the ratio says what exact point-to-triangle distances cost on top of it.
Point clouds: one laptop episode rendered with one 320x240 view (clean and D415 stereo depth, IR 424 wide),
labelled with 1024 points per frame-view (the --pc-* options; smaller for a smoke run); the baselines are the bare
back-projection and sampling of the same depth images (no crop, no labels, no GT), in the same run, with the depth
read frame by frame through zarr ("per-frame") and in one read_frames call ("block").
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from contactart_data.contact import (
    auto_sample_count,
    contact_distances,
    hand_vertices,
    posed_samples,
    surface_samples,
)
from contactart_data.hand import load_hand_model
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.store import Dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--categories", default="laptop,drawer,safe,microwave,trashcan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pc-width", type=int, default=320, help="point clouds: the view's width")
    parser.add_argument("--pc-height", type=int, default=240, help="point clouds: the view's height")
    parser.add_argument("--pc-stereo-width", type=int, default=424, help="point clouds: the D415's IR width")
    parser.add_argument("--pc-points", type=int, default=1024, help="point clouds: points per frame-view")
    args = parser.parse_args()
    model = load_hand_model()
    faces = np.asarray(model.f)
    print(f"label_bench  {time.strftime('%Y-%m-%d')}  {platform.node()}  {os.cpu_count()} cpus  "
          f"median of {args.repeats} runs")
    print(f"{'category':10s} {'samples':>8s} {'frames':>6s} {'exact frames/s':>15s} {'kd-tree frames/s':>17s} "
          f"{'ratio':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ds"
        for category in args.categories.split(","):
            record_dataset(path, category, RecordOptions(episodes_per_instance=1, keep_failed=True), instances=[0], progress=False)
            ds = Dataset.open(path)
            eid = next(e for e in ds.episode_ids() if ds.episode(e).attrs["category"] == category)
            ep = ds.episode(eid)
            folder = ds.export_asset(ep.attrs["asset_id"], Path(tmp) / "assets")
            meta = ds.asset_meta(ep.attrs["asset_id"])
            count = auto_sample_count(folder, meta, ep.attrs["link_names"])
            points, _, links = surface_samples(folder, meta, ep.attrs["link_names"], count, 0)
            world = posed_samples(ep["sim/link_pose"], points.astype(np.float64), links)
            verts = hand_vertices(model, ep["sim/hand_pose"], ep["sim/hand_shape"], ep["sim/hand_trans"])
            exact, base = [], []
            for _ in range(args.repeats):
                t = time.perf_counter()
                contact_distances(world, verts, faces)
                exact.append(len(world) / (time.perf_counter() - t))
                t = time.perf_counter()
                for f in range(len(world)):
                    cKDTree(verts[f]).query(world[f])
                base.append(len(world) / (time.perf_counter() - t))
            e, b = statistics.median(exact), statistics.median(base)
            print(f"{category:10s} {count:8d} {len(world):6d} {e:15.1f} {b:17.1f} {e / b:6.2f}")
        pointclouds(Path(tmp), model, args.repeats, (args.pc_width, args.pc_height), args.pc_stereo_width,
                    args.pc_points)


def pointclouds(tmp: Path, model, repeats: int, size: tuple[int, int] = (320, 240), stereo_width: int = 424,
                points: int = 1024) -> None:
    """Point-cloud frame-views/s against bare back-projection of the same depth images."""
    from contactart_data.conventions.camera import backproject
    from contactart_data.label.stage import label_view
    from contactart_data.render.stage import RenderOptions, render_dataset

    path = tmp / "pc"
    record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, fps=5.0, keep_failed=True), instances=[0], progress=False)
    render_dataset(path, RenderOptions(views=1, width=size[0], height=size[1], stereo_width=stereo_width),
                   progress=False)
    ds = Dataset.open(path)
    eid = ds.episode_ids()[0]
    ep = ds.episode(eid)
    K = np.asarray(ep.view_attrs("0")["intrinsics"])
    # Two baselines, both measured in each repeat: "per-frame" reads each depth frame through zarr (`arr[t]`, the
    # baseline of every figure before 2026-12-21); "block" reads the view's depth frames in one read_frames call
    # (as the label stage itself now reads), so only the back-projection and sampling are left.
    print(f"{'point clouds':14s} {'depth':>6s} {'frames':>6s} {'labelled fv/s':>14s} {'per-frame fv/s':>15s} "
          f"{'ratio':>6s} {'block fv/s':>11s} {'ratio':>6s}")
    for kind, name in (("clean", "depth"), ("stereo", "stereo_depth")):
        lab, base, block = [], [], []
        for _ in range(repeats):
            t = time.perf_counter()
            _, arrays = label_view(ds, eid, "0", kind, points, 0.005, model)
            lab.append(len(arrays["points"]) / (time.perf_counter() - t))
            for reads, out in (("per-frame", base), ("block", block)):
                rng = np.random.default_rng(0)
                t = time.perf_counter()
                depth = ep.array(f"views/0/{name}")
                if reads == "block":
                    depth = ep.read_frames([f"views/0/{name}"], range(depth.shape[0]))[f"views/0/{name}"]
                for f in range(depth.shape[0]):
                    img = depth[f]
                    pts = backproject(img, K)[img > 0]
                    pts[rng.choice(len(pts), points)]
                out.append(depth.shape[0] / (time.perf_counter() - t))
        a, b, c = statistics.median(lab), statistics.median(base), statistics.median(block)
        print(f"{'laptop':14s} {kind:>6s} {len(arrays['points']):6d} {a:14.1f} {b:15.1f} {a / b:6.2f} {c:11.1f} "
              f"{a / c:6.2f}")
    # The stage labels every view and depth kind of an episode with one EpisodeHand (the hand's MANO vertices
    # and per-frame mesh index built once); here the clean and stereo sets of the view, each on its own and shared.
    from contactart_data.label.stage import EpisodeHand

    alone, shared = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        n = sum(len(label_view(ds, eid, "0", kind, points, 0.005, model)[1]["points"]) for kind in ("clean", "stereo"))
        alone.append(n / (time.perf_counter() - t))
        t = time.perf_counter()
        hand = EpisodeHand(ds.episode(eid), model)
        n = sum(len(label_view(ds, eid, "0", kind, points, 0.005, model, hand)[1]["points"])
                for kind in ("clean", "stereo"))
        shared.append(n / (time.perf_counter() - t))
    a, b = statistics.median(alone), statistics.median(shared)
    print(f"clean + stereo sets of the view: {a:.1f} fv/s each on its own, {b:.1f} fv/s with one EpisodeHand "
          f"({b / a:.2f}x)")


if __name__ == "__main__":
    main()
