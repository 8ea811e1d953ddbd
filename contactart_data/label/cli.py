"""CLI verb of the label stage."""

from __future__ import annotations

import click
from rich.console import Console
from rich.table import Table

from contactart_data.label.stage import LabelOptions, label_contacts
from contactart_data.scale.cli_options import ray_option, ray_options


@click.command("label-contacts")
@click.argument("dataset")
@click.option("--threshold", default=LabelOptions.threshold, show_default=True, help="Contact distance threshold in metres.")
@click.option("--surface-samples", default=LabelOptions.surface_samples, show_default=True,
              help="Surface samples per instance: a count, or 'auto' for one per (6 mm)^2 of surface (>= 4096).")
@click.option("--points", default=LabelOptions.points, show_default=True, help="Points per labelled partial point cloud.")
@click.option("--depth", default=LabelOptions.depth, show_default=True, type=click.Choice(["stereo", "clean", "both"]),
              help="Which rendered depth the point clouds are back-projected from.")
@click.option("--episodes", default=None,
              help="Episode ids, glob patterns or category:NAME, comma-separated (default: all).")
@ray_option
def label_contacts_cmd(dataset: str, threshold: float, surface_samples: str, points: int, depth: str,
                       episodes: str | None, ray_address: str | None) -> None:
    """Contact labels: object-level contact maps per episode, labelled partial point clouds per rendered view.

    The object map holds each surface sample's distance to the hand and its contact label, per frame. Each
    rendered view and frame gets a point cloud cropped around hand and object, with part, NOCS and contact
    labels per point (labels from the clean geometry, points from --depth) and the GT in the camera frame.

    Re-running computes only what is missing; another --threshold or --surface-samples writes a new label set
    beside the old one, named by its parameters (e.g. object_sauto_t5mm, object_s4096_t10mm).

    \b
    Examples:
      contactart label-contacts data/demo
      contactart label-contacts data/demo --threshold 0.01 --episodes 'laptop-*'
      contactart label-contacts data/demo --surface-samples 4096
      contactart label-contacts s3://bucket/demo --ray auto
    """
    options = LabelOptions(threshold=threshold, surface_samples=surface_samples, points=points, depth=depth)
    summary = label_contacts(dataset, options, episodes=episodes, ray=ray_options(ray_address))
    table = Table(title=f"label-contacts {dataset}: {summary.labelset}", show_header=False)
    table.add_row("episodes labelled", str(summary.labelled))
    table.add_row("already labelled (skipped)", str(summary.skipped))
    table.add_row("frames", str(summary.frames))
    table.add_row("point-cloud sets (episode x view x depth)", f"{summary.clouds} ({summary.cloud_frames} frames)")
    if summary.seconds and summary.frames:
        table.add_row("frames/s", f"{summary.frames / summary.seconds:.1f}")
    for category, share in sorted(summary.agreement.items()):
        table.add_row(f"physics contacts with a labelled contact within 1 cm ({category})", f"{share:.3f}")
    Console().print(table)


commands = [label_contacts_cmd]
