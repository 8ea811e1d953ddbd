"""Physics/label agreement per category of a labelled store, as a markdown table (docs/labels.md).

    .venv/bin/python tools/agreement_table.py STORE [--labelset object_sauto_t5mm]

Per category (procedural and imported PartNet instances apart): episodes stored, of which passed QA, and over
the passing ones the label stage's physics agreement (share of PhysX contact points with a labelled contact
sample within 1 cm: min, median) and its precision side (share of labelled contact samples with no PhysX
contact point within 1 cm: median, max); then the QA failures by reason.
"""

from __future__ import annotations

import argparse
import statistics
from collections import Counter, defaultdict

from contactart_data.store import Dataset


def main() -> None:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("--labelset", default="object_sauto_t5mm")
    args = ap.parse_args()
    ds = Dataset.open(args.store)
    rows: dict[str, dict] = defaultdict(lambda: {"episodes": 0, "passed": 0, "instances": set(), "matched": [],
                                                 "without": [], "reasons": Counter()})
    for eid in ds.episode_ids():
        ep = ds.episode(eid)
        kind = "PartNet" if "-pm" in ep.attrs["asset_id"] else "procedural"
        row = rows[f"{ep.attrs['category']} ({kind})"]
        row["episodes"] += 1
        row["instances"].add(ep.attrs["asset_id"])
        if not ep.attrs["qa"]["passed"]:
            row["reasons"].update(ep.attrs["qa"]["reasons"])
            continue
        row["passed"] += 1
        if args.labelset not in ep.label_sets():
            raise SystemExit(f"episode {eid} has no label set {args.labelset}: run contactart label-contacts")
        agreement = ep.label_attrs(args.labelset)["agreement"]
        row["matched"].append(agreement["physics_matched"])
        row["without"].append(agreement["labelled_without_physics"])
    print("| category | instances | episodes (passed QA) | agreement min / median | labelled without physics "
          "median / max | QA failures |")
    print("|---|---|---|---|---|---|")
    for name in sorted(rows):
        r = rows[name]
        m, w = r["matched"], r["without"]
        agree = f"{min(m):.3f} / {statistics.median(m):.3f}" if m else "-"
        prec = f"{statistics.median(w):.2f} / {max(w):.2f}" if w else "-"
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["reasons"].items())) or "-"
        print(f"| {name} | {len(r['instances'])} | {r['episodes']} ({r['passed']}) | {agree} | {prec} | {fails} |")


if __name__ == "__main__":
    main()
