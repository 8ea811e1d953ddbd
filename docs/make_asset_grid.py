"""Render docs/img/assets_grid.png: one procedural instance per category (and the shared PartNet objects).

    .venv/bin/python docs/make_asset_grid.py [--seeds 0 13] [--out docs/img/assets_grid.png] [--partnet DIR]

Each tile shows the object with its joints half open, seen from the front-right, above.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from contactart_data.assets import generate_instance, import_partnet, load_asset_meta
from contactart_data.assets.check import load_articulation
from contactart_data.conventions.camera import look_at
from contactart_data.conventions.categories import CATEGORIES

REPO = Path(__file__).resolve().parents[1]
TILE = 256


def render_tile(asset_dir: Path, open_fraction: float = 0.5) -> np.ndarray:
    """An RGB uint8 tile of one asset."""
    import sapien

    from contactart_data.sim import shared_renderer

    shared_renderer()
    meta = load_asset_meta(asset_dir)
    scene = sapien.Scene()
    scene.set_ambient_light([0.45, 0.45, 0.45])
    scene.add_directional_light([-0.4, 0.3, -1.0], [0.9, 0.9, 0.9])
    scene.add_directional_light([0.5, -0.6, -0.3], [0.3, 0.3, 0.3])
    art = load_articulation(scene, asset_dir / meta["urdf"])
    limits = np.array(art.get_qlimits(), dtype=np.float64).reshape(-1, 2)
    limits = np.where(np.isfinite(limits), limits, 0.0)
    art.set_qpos((limits[:, 0] + open_fraction * (limits[:, 1] - limits[:, 0])).astype(np.float32))
    boxes = np.array(
        [link.compute_global_aabb_tight() for link in art.get_links() if link.get_collision_shapes()]
    )
    lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)  # the posed object, open parts included
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    eye = centre + radius * np.array([2.2, 1.5, 1.4]) * 1.05
    camera = scene.add_camera("grid", TILE, TILE, np.deg2rad(35), 0.01, 20.0)
    camera.entity.set_pose(sapien.Pose(look_at(eye, centre)))
    scene.update_render()
    camera.take_picture()
    rgba = camera.get_picture("Color")
    rgb = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:]) * 1.0  # white background
    tile = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    cv2.putText(tile, meta["id"], (6, TILE - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    return tile


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 13], help="one row of instances per seed")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "assets_grid.png")
    parser.add_argument("--partnet", type=Path, default=REPO.parent / "shared" / "data" / "partnet_mobility")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [[render_tile(generate_instance(c, seed, tmp)) for c in CATEGORIES] for seed in args.seeds]
        if args.partnet.is_dir():
            objects = sorted(p for p in args.partnet.iterdir() if (p / "mobility.urdf").is_file())
            tiles = [render_tile(import_partnet(p, Path(tmp) / "partnet")) for p in objects]
            tiles += [np.full((TILE, TILE, 3), 255, np.uint8)] * (-len(tiles) % len(CATEGORIES))
            rows += [tiles[i : i + len(CATEGORIES)] for i in range(0, len(tiles), len(CATEGORIES))]
        grid = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]})")


if __name__ == "__main__":
    main()
