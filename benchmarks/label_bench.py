"""Label benchmark: object-level contact map frames/s, next to a nearest-vertex-only baseline in the same run.

Run: .venv/bin/python benchmarks/label_bench.py [--categories laptop,drawer] [--repeats 3]
Each category: one scripted episode recorded on procedural instance 0, labelled with --surface-samples auto.
The baseline is a KD-tree query of the same posed samples against the hand's vertices (no triangles), the
cheapest approximate distance; the ratio says what exact point-to-triangle distances cost on top of it.
Point-cloud labelling needs rendered views (render stage) and is not measured yet.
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

from contactart_data.hand import load_hand_model
from contactart_data.label.contact import (
    auto_sample_count,
    contact_distances,
    hand_vertices,
    posed_samples,
    surface_samples,
)
from contactart_data.record.stage import record_dataset
from contactart_data.store import Dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--categories", default="laptop,drawer,safe,microwave,trashcan")
    parser.add_argument("--repeats", type=int, default=3)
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
            record_dataset(path, category, instances=[0], episodes_per_instance=1, progress=False, keep_failed=True)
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


if __name__ == "__main__":
    main()
