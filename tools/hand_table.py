"""The paper's Table 4 layout (hands) and the contact-map scores, from `contactart eval --hands` results.json
files of the three contact heads.

    python tools/hand_table.py Ours=runs/contact/eval-test/results.json \
        Affine=runs/contact-affine/eval-test/results.json Regression=runs/contact-regression/eval-test/results.json
    python tools/hand_table.py Ours=runs/contact/eval-test/results.json,runs/contact-s1/eval-test/results.json ...

Several comma-separated files under one NAME are seeds, or other categories (one `contactart eval --category C`
each): each cell is the mean ± std (sample std) over the NAME's files that hold that category.

Hand columns: Init and Closest (from the first file: they need no contact head, and every file computes the
same ones from the same seeded initial hands), then the `predicted` column of each file under its NAME, then
GT contacts (the refinement with the true contact points). Rows per category and metric (MPJPE, MPVPE,
PA-MPJPE, mm, camera frame, mean over the frames with contacts), per initial-hand setting, and the unweighted
mean over the categories all files hold. The paper's Table 4 (HOI4D) is printed beside for reference.
"""

from __future__ import annotations

import argparse
import statistics

from results_table import named_results  # tools/ is the script's folder, so first on sys.path

PAPER_TAB4 = {"MPVPE": {"Init": 71.6, "Closest": 60.5, "Regression": 52.4, "Affine": 54.1, "Ours": 49.9},
              "MPJPE": {"Init": 64.3, "Closest": 56.1, "Regression": 44.8, "Affine": 45.9, "Ours": 41.9}}
METRICS = ("MPJPE", "MPVPE", "PA-MPJPE")


def _fmt(vals: list[float], digits: int = 1) -> str:
    """A value, or mean ± std (sample std) over seeds."""
    if len(vals) == 1:
        return f"{vals[0]:.{digits}f}"
    return f"{statistics.mean(vals):.{digits}f} ± {statistics.stdev(vals):.{digits}f}"


def _load(ap: argparse.ArgumentParser, items: list[str]) -> list[tuple[str, list[dict]]]:
    """(NAME, [results.json, ...]) of each NAME=A.json[,B.json,...] argument: several files are seeds."""
    out = []
    for item in items:
        name, _, paths = item.partition("=")
        out.append((name, [r for _, r in named_results(ap, [f"{name}={p}" for p in paths.split(",")])]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", metavar="NAME=RESULTS.json[,RESULTS.json...]")
    args = ap.parse_args()
    runs = _load(ap, args.results)
    # each file holds the categories it was evaluated on (one eval per category is the usual case): a category
    # is reported when every NAME has at least one file with it, and its cells are over those files
    by: dict[str, dict[str, list[dict]]] = {}
    for name, rs in runs:
        for r in rs:
            for c in r["categories"]:
                by.setdefault(c, {n: [] for n, _ in runs})[name].append(r)
    cats = [c for c, named in by.items() if all(named[n] for n, _ in runs)]
    seeds = "; ".join(f"{c}: " + ", ".join(f"{n} {len(by[c][n])}" for n, _ in runs) for c in cats)
    print(f"Runs (seeds) per category and head: {seeds}; several: mean ± std over them.\n")
    print("Contact map, per point (%), test split:\n")
    print("| Category | Head | precision | recall | F1 | IoU |\n|---|---|---|---|---|---|")
    for c in cats:
        for name, _ in runs:
            sc = [r["categories"][c]["contact"] for r in by[c][name]]
            print(f"| {c} | {name} | " + " | ".join(_fmt([x[k] for x in sc], 2) for k in ("precision", "recall",
                                                                                        "F1", "IoU")) + " |")
    placed = [c for c in cats if all("placement" in r["categories"][c]["contact"] for n, _ in runs for r in by[c][n])]
    if placed:
        print("\nWhere the predicted contact points lie (%, mm; model.contact.contact_placement):\n")
        keys = ("in_contact_frames", "on_contact_part", "near", "median_mm", "frames_without_prediction")
        print("| Category | Head | in frames with contacts | on a part in contact | within the radius of a true "
              "point | median distance to one (mm) | contact frames without a prediction |\n|---|---|---|---|---|---|---|")
        for c in placed:
            for name, _ in runs:
                pl = [r["categories"][c]["contact"]["placement"] for r in by[c][name]]
                cells = [_fmt([x[k] for x in pl], 1) if all(x[k] is not None for x in pl) else "-" for k in keys]
                print(f"| {c} | {name} | " + " | ".join(cells) + " |")
    settings = list(by[cats[0]][runs[0][0]][0]["categories"][cats[0]]["hands"]["settings"]) if cats else []
    for init in settings:
        cols = ["Init", "Closest"] + [n for n, _ in runs] + ["GT contacts"]
        print(f"\nHands, initial hand `{init}` (mm, camera frame, mean over frames with contacts; Init, Closest "
              f"and GT contacts from the runs of {runs[0][0]}):\n")
        print("| Category | Metric | " + " | ".join(cols) + " | paper (HOI4D): Init / Closest / Regression / "
              "Affine / Ours |")
        print("|---|---|" + "---|" * (len(cols) + 1))
        mean: dict[tuple[str, str], list[list[float]]] = {}
        for c in cats:
            first = by[c][runs[0][0]]
            base = [r["categories"][c]["hands"]["settings"][init]["columns"] for r in first]
            for i, m in enumerate(METRICS):
                vals = [[b["init"]["contact"][m] for b in base], [b["closest"]["contact"][m] for b in base]]
                vals += [[r["categories"][c]["hands"]["settings"][init]["columns"]["predicted"]["contact"][m]
                          for r in by[c][name]] for name, _ in runs]
                vals.append([b["gt_contacts"]["contact"][m] for b in base])
                for col, v in zip(cols, vals, strict=True):
                    mean.setdefault((m, col), []).append(v)
                paper = " / ".join(str(PAPER_TAB4[m][k]) for k in ("Init", "Closest", "Regression", "Affine", "Ours")
                                   ) if m in PAPER_TAB4 else ""
                h = first[0]["categories"][c]["hands"]["settings"][init]
                rate = f", detected {100 * h['detection_rate']:.0f}%" if "detection_rate" in h else ""
                label = f"{c} ({h['frames']} frames{rate})" if i == 0 else ""
                print(f"| {label} | {m} | " + " | ".join(_fmt(v) for v in vals) + f" | {paper} |")
        if len(cats) > 1:
            for i, m in enumerate(METRICS):
                # the mean over categories of each column's per-category mean over seeds
                vals = [statistics.mean(statistics.mean(v) for v in mean[(m, col)]) for col in cols]
                print(f"| {'Mean' if i == 0 else ''} | {m} | " + " | ".join(f"{v:.1f}" for v in vals) + " | |")


if __name__ == "__main__":
    main()
