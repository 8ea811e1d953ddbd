"""How diverse the contacts of a split are, per category and slot (issue 16; contactart_data/model/diversity.py
defines every figure). Prints a markdown table.

    .venv/bin/python tools/contact_diversity.py data/train5 --at v1 --split train [--radius 0.02]
        [--category laptop ...] [--points 1024] [--depth stereo]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.conventions.categories import CATEGORIES  # noqa: E402
from contactart_data.errors import ContactArtError  # noqa: E402
from contactart_data.model.data import load_samples  # noqa: E402
from contactart_data.model.diversity import contact_diversity, diversity_markdown  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--at", default=None)
    ap.add_argument("--split", default="train")
    ap.add_argument("--radius", type=float, default=0.02, help="contact radius in m (0 = the label set's own)")
    ap.add_argument("--category", action="append", default=[])
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--depth", default="stereo")
    args = ap.parse_args()
    rows = []
    for c in args.category or CATEGORIES:
        try:
            s = load_samples(args.dataset, c, args.split, version=args.at, depth=args.depth, points=args.points)
            rows.append(contact_diversity(s, args.radius or None))
        except ContactArtError as exc:      # e.g. a category the store lacks: one line, not a traceback
            sys.exit(f"contact_diversity: {exc}")
    print(f"{args.dataset} @ {args.at or 'main'}, split {args.split}, {args.depth} depth, {args.points} points, "
          f"contact radius {args.radius or 'label set'} m\n")
    print(diversity_markdown(rows))


if __name__ == "__main__":
    main()
