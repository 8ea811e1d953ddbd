"""Figure and tables of docs/stereo.md: the box scene through the simulated D415, and a sweep of its knobs.

    .venv/bin/python docs/make_stereo_figures.py --out docs/img/stereo_errors.png --sweep

Renders the analytic box scene of contactart_data.render.stereo_eval with the D415 preset, prints the tables
of docs/stereo.md and draws the figure (OpenCV only, no matplotlib). `--width/--height` shrink the colour
camera for a quick check; the documented numbers are at 640 x 480.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import cv2
import numpy as np

from contactart_data.render.stereo_eval import run_box_scene


def _bars(title: str, rows: list[dict[str, Any]], size=(560, 300)) -> np.ndarray:
    """A bar chart per bin: median relative error (blue), outliers > 2% (orange), invalid (red), all in %."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    left, bottom, top = 30, h - 45, 40
    series = [
        ([100 * (r["median_rel"] or 0) for r in rows], (200, 120, 40), 1.0),
        ([100 * (r["outliers"] or 0) for r in rows], (40, 150, 240), 10.0),
        ([100 * (1 - r["valid"]) if r["valid"] is not None else 0 for r in rows], (60, 60, 220), 10.0),
    ]
    slot = (w - left - 20) / max(len(rows), 1)
    bar = (slot - 8) / len(series)
    cv2.line(img, (left, bottom), (w - 10, bottom), (0, 0, 0), 1)
    for k, (vals, colour, floor) in enumerate(series):
        vmax = max(floor, max(vals) * 1.15)
        for i, val in enumerate(vals):
            x = int(left + i * slot + 4 + k * bar)
            hh = int((bottom - top) * val / vmax)
            cv2.rectangle(img, (x, bottom - hh), (int(x + bar) - 2, bottom), colour, -1)
            cv2.putText(
                img,
                f"{val:.1f}" if k else f"{val:.2f}",
                (x, bottom - hh - 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.3,
                tuple(int(c * 0.7) for c in colour),
                1,
            )
    for i, r in enumerate(rows):
        x = int(left + i * slot + 4)
        cv2.putText(img, r["bin"], (x, bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1)
        cv2.putText(img, f"n={r['pixels']}", (x, bottom + 32), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (90, 90, 90), 1)
    cv2.putText(
        img,
        "% of pixels - blue: median |err|/depth  orange: err > 2%  red: invalid (own scale each)",
        (10, h - 4),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.34,
        (60, 60, 60),
        1,
    )
    return img


def _colour_depth(d: np.ndarray, lo: float = 0.3, hi: float = 1.6) -> np.ndarray:
    x = np.clip((d - lo) / (hi - lo), 0, 1)
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[d <= 0] = 0
    return img


def figure(result: dict[str, Any]) -> np.ndarray:
    """Panels: IR left, clean depth, stereo depth, error map; then the two histograms."""
    clean, stereo, label = result["clean"], result["stereo"], result["label"]
    h, w = clean.shape
    ir = cv2.cvtColor(cv2.resize(result["ir_left"], (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
    err = np.abs(stereo - clean) / np.maximum(clean, 1e-6)
    err_img = cv2.applyColorMap((255 * np.clip(err / 0.03, 0, 1)).astype(np.uint8), cv2.COLORMAP_INFERNO)
    err_img[stereo <= 0] = (255, 255, 255)
    err_img[label < 0] = 0
    panels = [ir, _colour_depth(clean), _colour_depth(stereo), err_img]
    names = [
        "left IR (pattern)",
        "clean depth",
        "stereo depth (0 = black)",
        "|err|/depth 0-3% (white = invalid)",
    ]
    small = []
    for p, n in zip(panels, names, strict=True):
        p = cv2.resize(p, (280, int(280 * h / w)), interpolation=cv2.INTER_AREA)
        cv2.putText(p, n, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(p, n, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        small.append(p)
    top = np.concatenate(small, axis=1)
    m = result["metrics"]
    bars = np.concatenate(
        [
            _bars("object pixels by clean depth", m["by_depth"], (560, 300)),
            _bars("object pixels by distance to a depth edge", m["by_edge_distance"], (560, 300)),
        ],
        axis=1,
    )
    return np.concatenate([top, bars], axis=0)


SWEEP = (
    ("default (fast matcher)", {}),
    ("d415 matcher (7x7, P1 8, P2 32 per px, uniqueness 15)", {"matcher": "d415"}),
    ("no IR noise", {"speckle_shape": 0.0, "thermal_sigma": 0.0}),
    ("strong IR noise (speckle shape 100, thermal 2)", {"speckle_shape": 100.0, "thermal_sigma": 2.0}),
    ("optical blur 0.6 px", {"blur_sigma": 0.6}),
    ("optical blur 1.2 px", {"blur_sigma": 1.2}),
    ("projector power 0.1", {"projector_power": 0.1}),
    ("projector power 1.0 (SAPIEN's)", {"projector_power": 1.0}),
    ("visible light leak 1.0 (no IR mode)", {"ambient_ir": 1.0}),
    ("IR 424x240", {"ir_width": 424}),
)


def sweep(width: int = 640, height: int = 480) -> list[dict[str, Any]]:
    """Metrics of the knob variations in SWEEP, one box-scene render each."""
    from contactart_data.render.stereo import d415

    rows = []
    for name, knobs in SWEEP:
        knobs = dict(knobs)
        cfg = d415(knobs.pop("ir_width", 848), matcher=knobs.pop("matcher", "fast"), **knobs)
        m = run_box_scene(cfg, width, height, repeats=2)["metrics"]
        rows.append(
            {
                "variant": name,
                **{k: m[k] for k in ("valid_fraction", "median_abs_rel_error", "p95_abs_rel_error")},
                "edge": m["edge"],
                "ir_saturated": m["ir_saturated"],
                "timing_s": m["timing_s"],
                "dark_box_valid": m["by_box"][4]["valid"],
                "dark_box_median_rel": m["by_box"][4]["median_rel"],
            }
        )
    return rows


def _pct(x: float | None, nd: int = 2) -> str:
    return "-" if x is None else f"{100 * x:.{nd}f}"


def sweep_table(rows: list[dict[str, Any]]) -> str:
    """The sweep as a markdown table."""
    lines = [
        "| variant | valid % | median err % | p95 err % | err near edge / interior % | invalid near edge / "
        "interior % | dark box valid % / err % | IR saturated % | match s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = r["edge"]
        lines.append(
            f"| {r['variant']} | {_pct(r['valid_fraction'], 1)} | {_pct(r['median_abs_rel_error'])} | "
            f"{_pct(r['p95_abs_rel_error'])} | {_pct(e['mean_abs_rel_error_near_edge'])} / "
            f"{_pct(e['mean_abs_rel_error_interior'])} | {_pct(e['invalid_near_edge'], 1)} / "
            f"{_pct(e['invalid_interior'], 1)} | {_pct(r['dark_box_valid'], 1)} / {_pct(r['dark_box_median_rel'])} | "
            f"{_pct(r['ir_saturated'], 1)} | {r['timing_s']['match']:.3f} |"
        )
    return "\n".join(lines)


def bins_table(rows: list[dict[str, Any]], what: str) -> str:
    """A histogram (by depth or by edge distance) as a markdown table."""
    lines = [
        f"| {what} | pixels | valid % | median err % | p90 err % | err > 2% (of valid) % |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['bin']} | {r['pixels']} | {_pct(r['valid'], 1)} | {_pct(r['median_rel'])} | "
            f"{_pct(r['p90_rel'])} | {_pct(r['outliers'], 1)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command line: render the box scene, print metrics and tables, write the figure, optionally sweep knobs."""
    from contactart_data.render.stereo import d415

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="PNG to write (e.g. docs/img/stereo_errors.png)")
    parser.add_argument("--matcher", default="fast")
    parser.add_argument("--ir-width", type=int, default=848)
    parser.add_argument("--width", type=int, default=640, help="colour camera width (docs: 640)")
    parser.add_argument("--height", type=int, default=480, help="colour camera height (docs: 480)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sweep", action="store_true", help="also print the knob sweep table")
    parser.add_argument("--json", action="store_true", help="print the full metrics as JSON")
    args = parser.parse_args(argv)
    cfg = d415(args.ir_width, matcher=args.matcher)
    result = run_box_scene(cfg, args.width, args.height, repeats=args.repeats)
    m = result["metrics"]
    if args.json:
        print(json.dumps(m, indent=1))
    print(
        f"object pixels {m['pixels']}: valid {_pct(m['valid_fraction'], 1)} %, median |err|/depth "
        f"{_pct(m['median_abs_rel_error'])} % ({1000 * m['median_abs_error_m']:.2f} mm), timing {m['timing_s']}"
    )
    print(json.dumps(m["edge"]))
    print(bins_table(m["by_depth"], "clean depth"))
    print(bins_table(m["by_edge_distance"], "distance to depth edge"))
    print(bins_table(m["by_box"], "box"))
    if args.out:
        cv2.imwrite(args.out, figure(result))
    if args.sweep:
        print(sweep_table(sweep(args.width, args.height)))


if __name__ == "__main__":
    main()
