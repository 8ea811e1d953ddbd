"""Write the compatibility fixture: a small store made by this release, committed under tests/data/.

    python tools/make_fixture_store.py [--out tests/data/store-schema2]

Every array kind in a few frames: one scripted laptop episode (sim arrays with contacts and hand_qpos), one view at
64x48 with simulated D415 stereo (rgb, depth, segmentation, stereo_depth), an object contact set and a stereo
point-cloud set, the bundled asset; tagged v1. tests/test_compat.py opens it with the current code, validates it
(--deep too) and reads every kind of sample through the loaders. Regenerate it only with a new schema version,
beside the old one (never over it): the old fixture is what keeps old datasets readable (docs/format.md,
"Compatibility").
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import yaml

from contactart_data.recipe import load_recipe, run_recipe

RECIPE = {
    "name": "fixture",
    "description": "compatibility fixture (tools/make_fixture_store.py): every array kind, a few frames",
    "seed": 0,
    "assets": {"categories": ["laptop"], "instances": 1},
    "record": {"operator": "scripted", "episodes_per_instance": 1, "fps": 2},
    "render": {"views": 1, "width": 64, "height": 48, "stereo": "d415", "stereo_width": 96, "cameras": "hemisphere"},
    "label": {"threshold": 0.005, "points": 64, "depth": "stereo", "surface_samples": 256},
    "split": {"seed": 0},
    "tag": "v1",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("tests/data/store-schema2"))
    args = parser.parse_args()
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: a fixture is never overwritten (see the module docstring)")
    with tempfile.TemporaryDirectory() as work:
        recipe = Path(work) / "fixture.yaml"
        recipe.write_text(yaml.safe_dump(RECIPE))
        store = Path(work) / "store"
        run_recipe(load_recipe(recipe), out=str(store), progress=False)
        for lock in store.glob(".contactart-*.lock"):
            lock.unlink()
        shutil.copytree(store, args.out)
    size = sum(f.stat().st_size for f in args.out.rglob("*") if f.is_file())
    print(f"wrote {args.out}: {sum(1 for f in args.out.rglob('*') if f.is_file())} files, {size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
