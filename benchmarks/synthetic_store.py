"""Write a small dataset of generated (not simulated) episodes, two views each, and tag it.

    .venv/bin/python benchmarks/synthetic_store.py [PATH] [--episodes 2] [--tag v1]

The episodes come from contactart_data.store.synthetic: well-formed for the schema, random content. Enough to
try `contactart info/log/validate/tag` or a reader without SAPIEN; re-running resumes (episodes already stored
are skipped, an existing tag is kept).
"""

from __future__ import annotations

import argparse
import os

from contactart_data.store.dataset import Dataset
from contactart_data.store.synthetic import synthetic_episode, synthetic_view


def write_synthetic(path: str, n_episodes: int = 2, tag: str = "v1") -> Dataset:
    """Create (or resume) `path` with `n_episodes` generated episodes of two 160x120 views; tag it `tag`."""
    ds = Dataset.open(path) if os.path.exists(path) else Dataset.create(path)
    with ds.write("demo: generated episodes") as batch:
        for seed in range(n_episodes):
            attrs, arrays = synthetic_episode(seed)
            if batch.add_episode(f"demo-{seed:03d}", attrs, arrays):
                for view in range(2):
                    vattrs, varrays = synthetic_view(seed * 10 + view, width=160, height=120)
                    batch.add_view(f"demo-{seed:03d}", str(view), vattrs, varrays)
    if tag not in ds.tags():
        ds.tag(tag, message="demo")
    return ds.reopen()


def main(argv: list[str] | None = None) -> None:
    """Command line: write the dataset and print what it holds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", default="data/demo", help="dataset folder (default: data/demo)")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--tag", default="v1")
    args = parser.parse_args(argv)
    ds = write_synthetic(args.path, args.episodes, args.tag)
    print(f"wrote {args.path}: {len(ds.episode_ids())} episodes, tag {args.tag}")


if __name__ == "__main__":
    main()
