"""CLI verb of the viewer."""

from __future__ import annotations

import os
import sys

import click

from contactart_data.errors import ContactArtError


@click.command("view")
@click.argument("dataset", type=click.Path())
@click.option("--episode", "episode_id", required=True, help="Episode id (see `contactart info DATASET --json`).")
@click.option("--views", default=None,
              help="Comma-separated view names to show, or 'none' (default: all rendered views).")
@click.option("--save", "save", default=None, type=click.Path(), help="Write a .rrd file instead of opening a viewer.")
@click.option("--spawn", is_flag=True, help="Open a native rerun viewer (needs a display).")
@click.option("--serve", is_flag=True, help="Serve the episode to rerun's web viewer on localhost until Ctrl-C.")
@click.option("--every", default=1, show_default=True, help="Log every K-th frame (long episodes, small laptops).")
@click.option("--max-points", default=20000, show_default=True, help="Most contact-map points logged per frame.")
@click.option("--at", default=None, metavar="TAG|SNAPSHOT", help="Read the dataset at this version.")
def view(dataset, episode_id, views, save, spawn, serve, every, max_points, at) -> None:
    """Show an episode in rerun: posed part meshes and boxes, the hand, contacts, and the cameras.

    Without a display the default is --save EPISODE.rrd; the command that opens it is printed.

    \b
    Examples:
      contactart view data/demo --episode laptop-3643-scripted-e000 --save ep.rrd
      contactart view data/demo --episode laptop-3643-scripted-e000 --views 0,1 --every 2 --spawn
    """
    from contactart_data.view.episode import view_episode

    if sum(bool(x) for x in (spawn, save, serve)) > 1:
        raise ContactArtError("use one of --save, --spawn and --serve")
    if not spawn and not serve and save is None:
        if os.environ.get("DISPLAY") and sys.stdout.isatty():
            spawn = True
        else:
            save = f"{episode_id}.rrd"
    if views == "none":
        chosen = []
    else:
        chosen = [v.strip() for v in views.split(",") if v.strip()] if views else None
    info = view_episode(dataset, episode_id, at=at, views=chosen, save=save, spawn=spawn, serve=serve,
                        every=every, max_points=max_points)
    click.echo(f"logged {len(info['frames'])} frames, {len(info['views'])} views, contact map "
               f"{info['labelset'] or '(none: run contactart label-contacts)'}")
    if save:
        click.echo(f"wrote {save}; open it with: .venv/bin/rerun {save}")
    if serve:
        import time

        click.echo("serving to the web viewer at http://localhost:9090 (Ctrl-C stops)")
        while True:
            time.sleep(1)


commands = [view]
