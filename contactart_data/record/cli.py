"""CLI verb of the record stage."""

from __future__ import annotations

import click
from rich.console import Console
from rich.table import Table

from contactart_data.conventions.categories import CATEGORIES
from contactart_data.record.scripted import VARIETIES
from contactart_data.record.stage import OPERATORS, RecordOptions, parse_indices, record_dataset
from contactart_data.scale.cli_options import ray_option, ray_options

_D = RecordOptions()  # the defaults


@click.command("record")
@click.argument("dataset")
@click.option("--category", required=True, type=click.Choice(CATEGORIES), help="Object category to record.")
@click.option("--instances", default="0-7", show_default=True, help="Procedural instance indices: 0-7 or 0,2,5.")
@click.option("--episodes-per-instance", default=_D.episodes_per_instance, show_default=True,
              type=click.IntRange(min=1))
@click.option("--operator", default=_D.operator, show_default=True, type=click.Choice(OPERATORS))
@click.option("--input", "input_path", default=_D.input,
              help="Trajectory (.npz/.json) or video file (or camera index) for the operator.")
@click.option("--assets", "assets_dir", default=None, type=click.Path(),
              help="Record on these asset folders (imported or generated) instead of procedural instances.")
@click.option("--seed", default=_D.seed, show_default=True, help="Dataset seed: instances and episodes derive from it.")
@click.option("--fps", default=_D.fps, show_default=True, help="Recording rate (frames per second).")
@click.option("--sim-hz", default=_D.sim_hz, show_default=True, help="Physics rate (steps per second).")
@click.option("--workers", default=_D.workers, show_default=True, type=click.IntRange(min=1),
              help="Worker processes.")
@click.option("--keep-failed", is_flag=True, default=_D.keep_failed,
              help="Store episodes that fail QA (flagged) instead of rejecting them.")
@click.option("--max-attempts", default=_D.max_attempts, show_default=True, type=click.IntRange(min=1),
              help="Tries per episode (next seed each time) before it counts as rejected.")
@click.option("--variety", default=_D.variety, show_default=True, type=click.Choice(VARIETIES),
              help="The scripted operator's variety: wide also varies the grasp point, wrist and fingers.")
@ray_option
def record(dataset, category, instances, episodes_per_instance, operator, input_path, assets_dir, seed, fps,
           sim_hz, workers, keep_failed, max_attempts, variety, ray_address) -> None:
    """Record simulated hand-object episodes into DATASET (created if missing). Re-running resumes.

    \b
    Examples:
      contactart record data/demo --category laptop --instances 0-1 --episodes-per-instance 2
      contactart record data/demo --category drawer --workers 2 --keep-failed
      contactart record data/wide --category laptop --variety wide
      contactart record data/demo --category microwave --operator trajectory --input wave.npz
      contactart record data/demo --category microwave --operator video --input hand.mp4 --instances 0
      contactart record data/pm --category laptop --assets assets/partnet
      contactart record s3://bucket/demo --category laptop --ray auto
    """
    if input_path is not None and input_path.isdigit() and operator == "video":
        input_path = int(input_path)  # a camera index for live capture
    options = RecordOptions(
        episodes_per_instance=episodes_per_instance, operator=operator, input=input_path, seed=seed, fps=fps,
        sim_hz=sim_hz, workers=workers, keep_failed=keep_failed, max_attempts=max_attempts,
        variety=variety,
    )
    summary = record_dataset(dataset, category, options, instances=parse_indices(instances), assets_dir=assets_dir,
                             ray=ray_options(ray_address))
    table = Table(title=f"record {category} -> {dataset}", show_header=False)
    table.add_row("episodes planned", str(summary.planned))
    table.add_row("already present (skipped)", str(summary.skipped))
    table.add_row("written", f"{summary.written} ({summary.passed} passed QA, {summary.kept_failed} kept failed)")
    table.add_row("rejected", str(summary.rejected))
    table.add_row("QA failures by reason", ", ".join(f"{k}: {v}" for k, v in sorted(summary.reasons.items())) or "-")
    table.add_row("real-time factor", f"{summary.realtime_factor:.2f}")
    Console().print(table)


commands = [record]
