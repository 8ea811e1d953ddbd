"""The paper's Table 4 layout (hands) and the contact-map scores, from `contactart eval --hands` results.json
files of the three contact heads.

    python tools/hand_table.py Ours=runs/contact/eval-test/results.json \
        Affine=runs/contact-affine/eval-test/results.json Regression=runs/contact-regression/eval-test/results.json

Hand columns: Init and Closest (from the first file: they need no contact head, and every file computes the
same ones from the same seeded initial hands), then the `predicted` column of each file under its NAME, then
GT contacts (the refinement with the true contact points). Rows per category and metric (MPJPE, MPVPE,
PA-MPJPE, mm, camera frame, mean over the frames with contacts), per initial-hand setting, and the unweighted
mean over the categories all files hold. The paper's Table 4 (HOI4D) is printed beside for reference.
"""

from __future__ import annotations

import argparse

from results_table import named_results  # tools/ is the script's folder, so first on sys.path

PAPER_TAB4 = {"MPVPE": {"Init": 71.6, "Closest": 60.5, "Regression": 52.4, "Affine": 54.1, "Ours": 49.9},
              "MPJPE": {"Init": 64.3, "Closest": 56.1, "Regression": 44.8, "Affine": 45.9, "Ours": 41.9}}
METRICS = ("MPJPE", "MPVPE", "PA-MPJPE")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", metavar="NAME=RESULTS.json")
    args = ap.parse_args()
    runs = named_results(ap, args.results)
    cats = [c for c in runs[0][1]["categories"] if all(c in r["categories"] for _, r in runs)]
    first = runs[0][1]["categories"]
    print("Contact map, per point (%), test split:\n")
    print("| Category | Head | precision | recall | F1 | IoU |\n|---|---|---|---|---|---|")
    for c in cats:
        for name, r in runs:
            s = r["categories"][c]["contact"]
            print(f"| {c} | {name} | {s['precision']:.1f} | {s['recall']:.1f} | {s['F1']:.1f} | {s['IoU']:.1f} |")
    settings = list(first[cats[0]]["hands"]["settings"]) if cats else []
    for init in settings:
        cols = ["Init", "Closest"] + [n for n, _ in runs] + ["GT contacts"]
        print(f"\nHands, initial hand `{init}` (mm, camera frame, mean over frames with contacts):\n")
        print("| Category | Metric | " + " | ".join(cols) + " | paper (HOI4D): Init / Closest / Regression / "
              "Affine / Ours |")
        print("|---|---|" + "---|" * (len(cols) + 1))
        mean: dict[tuple[str, str], list[float]] = {}
        for c in cats:
            base = first[c]["hands"]["settings"][init]["columns"]
            for i, m in enumerate(METRICS):
                vals = [base["init"]["contact"][m], base["closest"]["contact"][m]]
                vals += [r["categories"][c]["hands"]["settings"][init]["columns"]["predicted"]["contact"][m]
                         for _, r in runs]
                vals.append(base["gt_contacts"]["contact"][m])
                for col, v in zip(cols, vals, strict=True):
                    mean.setdefault((m, col), []).append(v)
                paper = " / ".join(str(PAPER_TAB4[m][k]) for k in ("Init", "Closest", "Regression", "Affine", "Ours")
                                   ) if m in PAPER_TAB4 else ""
                h = first[c]["hands"]["settings"][init]
                rate = f", detected {100 * h['detection_rate']:.0f}%" if "detection_rate" in h else ""
                label = f"{c} ({h['frames']} frames{rate})" if i == 0 else ""
                print(f"| {label} | {m} | " + " | ".join(f"{v:.1f}" for v in vals) + f" | {paper} |")
        for i, m in enumerate(METRICS):
            vals = [sum(mean[(m, col)]) / len(mean[(m, col)]) for col in cols]
            print(f"| {'Mean' if i == 0 else ''} | {m} | " + " | ".join(f"{v:.1f}" for v in vals) + " | |")


if __name__ == "__main__":
    main()
