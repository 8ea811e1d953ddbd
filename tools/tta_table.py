"""The paper's Table 7 (w/o and w/ TTA, the same checkpoints) as mean ± std over training seeds, from
`contactart eval --tta` results.json files.

    python tools/tta_table.py RESULTS.json [RESULTS.json ...]

Each file is one seed's evaluation (of one or more categories). Per category and metric: the mean ± sample std
(n - 1) over the files holding that category, without and with TTA, the relative change of the means, and in
how many seeds TTA moved the metric the right way (down for R_err and T_err, up for 5°5cm and mIoU; ties count
as not). The Average row is the unweighted mean of the category means, as the paper's Average is; it carries a
std only when every category has the same number of seeds (then per seed index, the Average over categories).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactart_data.model.metrics import TABLE_METRICS  # noqa: E402

LOWER_IS_BETTER = {"R_err", "T_err"}


def _mean_std(xs: list[float]) -> tuple[float, float | None]:
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else None)


def _fmt(mean: float, std: float | None) -> str:
    return f"{mean:.2f}" if std is None else f"{mean:.2f} ± {std:.2f}"


def seed_values(results: list[dict]) -> dict[str, dict[str, tuple[list[float], list[float]]]]:
    """category -> metric key -> (values w/o TTA, values w/ TTA), one per results file holding the category."""
    out: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    for r in results:
        if "categories_tta" not in r:
            raise SystemExit(f"a results file of {sorted(r.get('categories', {}))} has no TTA figures: "
                             "evaluate with `contactart eval ... --tta`")
        for cat, plain in r["categories"].items():
            tta = r["categories_tta"][cat]
            per = out.setdefault(cat, {})
            for key, _, _ in TABLE_METRICS:
                per.setdefault(key, ([], []))
                per[key][0].append(float(plain[key]))
                per[key][1].append(float(tta[key]))
    return out


def table_rows(values: dict[str, dict[str, tuple[list[float], list[float]]]]) -> list[list[str]]:
    """[category, metric label, seeds, w/o, w/, change %, seeds improved] rows, categories sorted, then Average."""
    rows = []
    cats = sorted(values)
    for cat in cats:
        for i, (key, label, _) in enumerate(TABLE_METRICS):
            wo, w = values[cat][key]
            better = sum((b < a) if key in LOWER_IS_BETTER else (b > a) for a, b in zip(wo, w, strict=True))
            m0, m1 = statistics.fmean(wo), statistics.fmean(w)
            change = f"{100 * (m1 - m0) / abs(m0):+.1f}" if m0 else "-"
            rows.append([cat if i == 0 else "", label, str(len(wo)), _fmt(*_mean_std(wo)), _fmt(*_mean_std(w)),
                         change, f"{better}/{len(wo)}"])
    same_n = len({len(values[c][TABLE_METRICS[0][0]][0]) for c in cats}) == 1
    for i, (key, label, _) in enumerate(TABLE_METRICS):
        cells = []
        for j in (0, 1):
            if same_n:      # per seed index, the Average over categories; then mean ± std over seeds
                n = len(values[cats[0]][key][j])
                per_seed = [statistics.fmean(values[c][key][j][s] for c in cats) for s in range(n)]
                cells.append(_mean_std(per_seed))
            else:
                cells.append((statistics.fmean(statistics.fmean(values[c][key][j]) for c in cats), None))
        (m0, s0), (m1, s1) = cells
        change = f"{100 * (m1 - m0) / abs(m0):+.1f}" if m0 else "-"
        rows.append(["Average" if i == 0 else "", label, "", _fmt(m0, s0), _fmt(m1, s1), change, ""])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", metavar="RESULTS.json")
    args = ap.parse_args()
    values = seed_values([json.loads(Path(p).read_text()) for p in args.results])
    print("| Category | Metric | seeds | w/o TTA | w/ TTA | change % | seeds improved |")
    print("|---|---|---|---|---|---|---|")
    for row in table_rows(values):
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
