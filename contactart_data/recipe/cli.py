"""CLI verb `run`."""

from __future__ import annotations

import click
from rich.console import Console
from rich.table import Table

from contactart_data.recipe.run import load_recipe, run_recipe
from contactart_data.scale.cli_options import ray_option, ray_options


@click.command("run")
@click.argument("recipe", type=click.Path())
@click.option("--out", default=None, help="Dataset folder or s3:// URL (default: the recipe's `out`).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a recipe value, e.g. --set record.fps=5 --set 'assets.categories=[laptop]'.")
@ray_option
def run(recipe: str, out: str | None, overrides: tuple[str, ...], ray_address: str | None) -> None:
    """Run a recipe: assets, record, render, label, tag, validate. Re-running resumes where it stopped.

    The recipe is checked against schemas/recipe.schema.json before any work starts.

    \b
    Examples:
      contactart run recipes/quickstart.yaml
      contactart run recipes/quickstart.yaml --out data/qs2 --set render.views=4
      contactart run recipes/partnet.yaml --set 'assets.partnet=[../shared/data/partnet_mobility/7310]'
      contactart run recipes/contactart5.yaml --out s3://bucket/contactart5 --ray auto
    """
    spec = load_recipe(recipe, list(overrides))
    summary = run_recipe(spec, out=out, ray=ray_options(ray_address))
    table = Table(title=f"run {spec['name']} -> {summary.path}", show_header=False)
    table.add_row("episodes", str(summary.episodes))
    table.add_row("frames", str(summary.frames))
    table.add_row("views", str(summary.views))
    table.add_row("QA rejections by reason", ", ".join(f"{k}: {v}" for k, v in sorted(summary.rejected.items())) or "-")
    for stage, seconds in summary.seconds.items():
        table.add_row(f"time: {stage}", f"{seconds:.1f} s")
    table.add_row("store size", f"{summary.size_bytes / 2**20:.1f} MiB")
    table.add_row("tag", summary.tag or "-")
    Console().print(table)
    click.echo(f"dataset: {summary.path}")
    if summary.first_episode:
        click.echo(f"view an episode: .venv/bin/contactart view {summary.path} --episode {summary.first_episode} "
                   f"--save {summary.first_episode}.rrd && .venv/bin/rerun {summary.first_episode}.rrd")


commands = [run]
