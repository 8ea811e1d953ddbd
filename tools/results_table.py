"""Side-by-side results in the paper's Table 2 layout, from `contactart eval` results.json files.

    python tools/results_table.py NAME=RESULTS.json[,RESULTS.json ...] [NAME=... ...] [--paper]

One column per NAME, a row per (category, metric) and the unweighted Average over the categories the column
holds; a column of several files (comma-separated: one `contactart eval` per category) holds the union of their
categories, each from one file only; `--paper` adds the paper's HOI4D columns (real data, its own test set: for
reference only, not comparable number for number) and their Average over the paper's 4 categories.

A NAME given more than once is one column over training seeds, one argument per seed (each may hold any of
the categories): per category the mean ± sample std (n - 1) over the seeds holding it; the Average is the
unweighted mean of the category means, with a std only when every category has the same number of seeds (then
per seed, the Average over categories), as tools/tta_table.py does. A NAME given once prints as before.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.model.evaluate import PAPER_HOI4D  # noqa: E402
from contactart_data.model.metrics import TABLE_METRICS, average_row  # noqa: E402


def named_results(ap: argparse.ArgumentParser, items: list[str]) -> list[tuple[str, dict]]:
    """(NAME, parsed results.json) of each NAME=RESULTS.json argument; a malformed one, a missing or
    unreadable file is the parser's error (one line, exit 2)."""
    out = []
    for item in items:
        name, _, path = item.partition("=")
        if not path:
            ap.error(f"{item!r}: use NAME=RESULTS.json")
        files = []
        for one in path.split(","):
            if not Path(one).is_file():
                ap.error(f"{name}: no results file {one} (`contactart eval ... --out DIR` writes DIR/results.json)")
            try:
                files.append(json.loads(Path(one).read_text()))
            except json.JSONDecodeError as exc:
                ap.error(f"{name}: {one} is not valid JSON ({exc.msg}, line {exc.lineno})")
        if len(files) == 1:           # one file is taken whole (tools/hand_table.py reads its other keys)
            out.append((name, files[0]))
            continue
        merged: dict = {"categories": {}}
        for one, r in zip(path.split(","), files, strict=True):
            for cat, row in r["categories"].items():
                if cat in merged["categories"]:
                    ap.error(f"{name}: category {cat} is in more than one of its files ({one})")
                merged["categories"][cat] = row
        merged["Average"] = average_row(merged["categories"])
        out.append((name, merged))
    return out


def _cell(mean: float, std: float | None) -> str:
    return f"{mean:.2f}" if std is None else f"{mean:.2f} ± {std:.2f}"


def seed_column(seeds: list[dict]) -> dict:
    """One column over seeds: {"categories": {cat: {key: cell}}, "Average": {key: cell}} with each cell the
    formatted mean (± sample std over the seeds holding the category, when more than one does)."""
    cats: list[str] = []
    for r in seeds:
        cats += [c for c in r["categories"] if c not in cats]
    vals = {c: {key: [float(r["categories"][c][key]) for r in seeds if c in r["categories"]]
                for key, _, _ in TABLE_METRICS} for c in cats}
    out: dict = {"categories": {c: {key: _cell(statistics.fmean(xs), statistics.stdev(xs) if len(xs) > 1 else None)
                                    for key, xs in per.items()} for c, per in vals.items()}, "Average": {}}
    every = len(seeds) > 1 and all(c in r["categories"] for r in seeds for c in cats)
    for key, _, _ in TABLE_METRICS:
        if every:       # per seed, the Average over categories; then mean ± std over seeds
            averages = [statistics.fmean(vals[c][key][i] for c in cats) for i in range(len(seeds))]
            out["Average"][key] = _cell(statistics.fmean(averages), statistics.stdev(averages))
        else:
            out["Average"][key] = _cell(statistics.fmean(statistics.fmean(vals[c][key]) for c in cats), None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", metavar="NAME=RESULTS.json")
    ap.add_argument("--paper", action="store_true", help="add the paper's HOI4D columns (Tab 2)")
    args = ap.parse_args()
    grouped: dict[str, list[dict]] = {}
    for name, r in named_results(ap, args.results):
        grouped.setdefault(name, []).append(r)
    cols = [(name, seed_column(seeds)) for name, seeds in grouped.items()]
    cats = []
    for _, r in cols:
        cats += [c for c in r["categories"] if c not in cats]
    paper = list(PAPER_HOI4D) if args.paper else []
    head = [n for n, _ in cols] + [f"paper {p} (HOI4D)" for p in paper]
    print("| Category | Metric | " + " | ".join(head) + " |")
    print("|---|---|" + "---|" * len(head))
    for cat in [*cats, "Average"]:
        for i, (key, label, _) in enumerate(TABLE_METRICS):
            row = []
            for _, r in cols:
                v = r["Average"] if cat == "Average" else r["categories"].get(cat)
                row.append(v[key] if v else "-")
            for p in paper:
                v = PAPER_HOI4D[p].get(cat)
                row.append(f"{v[i]:.2f}" if v else "-")
            print(f"| {cat if i == 0 else ''} | {label} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
