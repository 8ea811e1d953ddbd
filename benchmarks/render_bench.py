"""Render-stage benchmark: full stage vs a bare SAPIEN loop, stereo seconds per frame, first-frame start-up.

    .venv/bin/python benchmarks/render_bench.py [--frames 24 --views 4 --episodes 3 --repeats 5] [--cores 1]

Prints one table. `--cores 1` pins the process to one CPU (and lavapipe and OpenCV to one thread) for the
"one core" stereo figure; the default uses what the machine gives.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _pin(cores: int | None) -> None:
    if not cores:
        return
    os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[:cores]))
    os.environ["LP_NUM_THREADS"] = str(cores)  # lavapipe's rasteriser threads; read when Vulkan starts
    os.environ["OMP_NUM_THREADS"] = str(cores)
    os.environ["OPENBLAS_NUM_THREADS"] = str(cores)


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=3, help="episodes of the multi-episode stage run")
    parser.add_argument("--shader", default="minimal")
    parser.add_argument("--stereo-width", type=int, default=848)
    parser.add_argument("--stereo-repeats", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5, help="interleaved runs of the bare loop and the stage")
    parser.add_argument("--cores", type=int, default=None, help="pin to this many CPUs")
    args = parser.parse_args(argv)
    _pin(args.cores)

    import cv2
    import numpy as np

    if args.cores:
        cv2.setNumThreads(args.cores)
    sys.path.insert(0, str(REPO / "tests"))
    rows: list[tuple[str, str]] = []

    # 1. First frame of a process: renderer + BRDF lookup table on the CPU.
    t0 = time.perf_counter()
    from contactart_data.render.stereo_eval import box_scene, rgb_camera
    from contactart_data.sim import shared_renderer

    def new_scene_first_picture() -> None:
        scene, _ = box_scene()
        _, cam, _, _ = rgb_camera(scene, 64, 48)
        scene.update_render()
        cam.take_picture()
        cam.get_picture("Color")

    shared_renderer()
    t_renderer = time.perf_counter() - t0
    new_scene_first_picture()
    t_first = time.perf_counter() - t0
    t1 = time.perf_counter()
    new_scene_first_picture()
    t_second = time.perf_counter() - t1
    rows += [
        ("start-up: renderer created", f"{t_renderer:.2f} s"),
        ("start-up: first frame of the process (incl. renderer)", f"{t_first:.2f} s"),
        ("start-up: a later new scene + first frame", f"{t_second:.2f} s"),
    ]

    from render_fixtures import write_asset_episode

    from contactart_data.render import RenderOptions, render_dataset
    from contactart_data.render.scene import EpisodeScene
    from contactart_data.render.stage import episode_cameras, hand_vertices
    from contactart_data.render.stereo import d415
    from contactart_data.render.stereo_eval import run_box_scene
    from contactart_data.store import Dataset

    tmp = Path(tempfile.mkdtemp(prefix="render-bench-"))
    try:
        write_asset_episode(tmp / "ds", tmp / "assets", category="drawer", seed=1, n_frames=args.frames)
        write_asset_episode(
            tmp / "ds_multi", tmp / "assets", category="drawer", seed=1, n_frames=args.frames, copies=args.episodes
        )
        fv = args.frames * args.views
        size = f"{args.width}x{args.height}"

        # 2. Bare loop on the same scene: update_render + take_picture + readback of the same pictures.
        ds = Dataset.open(tmp / "ds")
        ep = ds.episode("ep0")
        meta = ds.asset_meta(ep.attrs["asset_id"])
        verts, faces, _ = hand_vertices(ds, ep)
        es = EpisodeScene(
            ds.export_asset(ep.attrs["asset_id"], tmp / "x"),
            meta,
            ep.attrs["link_names"],
            ep["sim/link_pose"],
            verts,
            faces,
            shader=args.shader,
        )
        opts = RenderOptions(
            views=args.views, width=args.width, height=args.height, stereo="none", shader=args.shader
        )
        cams = episode_cameras(ds, ep, list(range(args.views)), opts)
        seg_name = "PositionSegmentation" if args.shader == "minimal" else "Segmentation"
        es.set_camera(cams[0])
        es.render_frame(0)  # warm the camera

        def bare_loop() -> float:
            t = time.perf_counter()
            for v in range(args.views):
                es.set_camera(cams[v])
                for f in range(args.frames):
                    es.set_frame(f)
                    es.scene.update_render()
                    es.camera.take_picture()
                    for name in ("Color", "GbufferDepth", seg_name):
                        es.camera.get_picture(name)
            return fv / (time.perf_counter() - t)

        h, w = args.height, args.width
        out = (
            np.empty((args.frames, h, w, 3), np.uint8),
            np.empty((args.frames, h, w), np.float32),
            np.empty((args.frames, h, w), np.int16),
        )

        def scene_loop() -> float:
            t = time.perf_counter()
            for v in range(args.views):
                es.set_camera(cams[v])
                es.render_frames(*out)
            return fv / (time.perf_counter() - t)

        def stage(source: str, stereo: str, run: int) -> float:
            # The full stage on a fresh copy: scene set-up, hand, renders, conversions, writes and commits.
            dest = tmp / f"{source}_{stereo}_{run}"
            shutil.copytree(tmp / source, dest)
            episodes = len(Dataset.open(dest).episode_ids())
            t = time.perf_counter()
            render_dataset(
                dest,
                RenderOptions(**{**opts.__dict__, "stereo": stereo, "stereo_width": args.stereo_width}),
                progress=False,
            )
            return episodes * fv / (time.perf_counter() - t)

        # Interleaved runs: every stage run sits between two bare runs, and its ratio is taken against their
        # mean (the shared machine drifts between runs); the table gives the median over runs.
        bare, scene_only, single, multi = [bare_loop()], [], [], []
        for run in range(args.repeats):
            scene_only.append(scene_loop())
            single.append(stage("ds", "none", run))
            multi.append(stage("ds_multi", "none", run))
            bare.append(bare_loop())
        full_stereo = stage("ds", "d415", 0)

        def ratios(xs: list[float]) -> str:
            per_run = [x / ((bare[i] + bare[i + 1]) / 2) for i, x in enumerate(xs)]
            return f"{np.median(per_run):.2f} (runs: {' '.join(f'{r:.2f}' for r in per_run)})"

        rows += [
            (f"bare SAPIEN loop, {size} {args.shader} (frame-views/s, median of {len(bare)})",
             f"{np.median(bare):.2f}"),
            ("scene render_frames + conversions, no writes (frame-views/s)", f"{np.median(scene_only):.2f}"),
            ("  ratio scene / bare", ratios(scene_only)),
            ("full render stage, 1 episode, --stereo none, writes included (frame-views/s)",
             f"{np.median(single):.2f}"),
            ("  ratio full / bare", ratios(single)),
            (f"full render stage, {args.episodes} episodes, --stereo none (frame-views/s)",
             f"{np.median(multi):.2f}"),
            ("  ratio full / bare", ratios(multi)),
            (f"full render stage, 1 episode, --stereo d415 at {args.stereo_width} (frame-views/s)",
             f"{full_stereo:.2f}"),
        ]

        # 4. Stereo seconds per frame on the box scene (warm: first repeat dropped).
        for matcher in ("fast", "d415"):
            res = run_box_scene(
                d415(args.stereo_width, matcher=matcher),
                args.width,
                args.height,
                repeats=args.stereo_repeats + 1,
            )
            tm, m = res["metrics"]["timing_s"], res["metrics"]
            rows += [
                (f"stereo [{matcher}] IR pair render (s/frame)", f"{tm['ir_render']:.3f}"),
                (f"stereo [{matcher}] SGBM match + depth (s/frame)", f"{tm['match']:.3f}"),
                (f"stereo [{matcher}] registration (s/frame)", f"{tm['register']:.3f}"),
                (
                    f"stereo [{matcher}] total (s/frame)",
                    f"{tm['ir_render'] + tm['match'] + tm['register']:.3f}",
                ),
                (
                    f"stereo [{matcher}] valid object pixels / median |err|/depth",
                    f"{100 * m['valid_fraction']:.1f}% / {100 * m['median_abs_rel_error']:.2f}%",
                ),
            ]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    cpus = len(os.sched_getaffinity(0))
    print(
        f"render benchmark: {cpus} CPU(s) available, load average {os.getloadavg()[0]:.2f}, "
        f"{args.frames} frames x {args.views} views"
    )
    width = max(len(r[0]) for r in rows)
    print(f"{'measure':<{width}}  value")
    print(f"{'-' * width}  -----")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
