"""`contactart render`: re-render stored episodes from seeded cameras (a thin shell over `render_dataset`)."""

from __future__ import annotations

import click

from contactart_data.render.stage import RenderOptions, render_dataset
from contactart_data.scale.cli_options import ray_option, ray_options


@click.command("render")
@click.argument("dataset")
@click.option(
    "--views", default=RenderOptions.views, show_default=True, help="Views per episode; only the missing ones are rendered."
)
@click.option("--width", default=RenderOptions.width, show_default=True, help="Image width in pixels.")
@click.option("--height", default=RenderOptions.height, show_default=True, help="Image height in pixels.")
@click.option("--stereo", default=RenderOptions.stereo, show_default=True, help="Simulated depth sensor: d415 or none.")
@click.option(
    "--stereo-width", default=RenderOptions.stereo_width, show_default=True, help="IR image width of the sensor (848, 424, 1280)."
)
@click.option(
    "--stereo-matcher",
    default=RenderOptions.stereo_matcher,
    show_default=True,
    help="SGBM parameters: fast or d415 (docs/stereo.md).",
)
@click.option("--save-ir", is_flag=True, help="Also store the left/right IR images (ir_left, ir_right).")
@click.option(
    "--cameras",
    default=RenderOptions.cameras,
    show_default=True,
    help="ring, hemisphere, egocentric, or a JSON file of cameras.",
)
@click.option(
    "--episodes", default=None, help="Comma-separated episode ids or globs, or category:NAME (default: all)."
)
@click.option(
    "--shader", default=RenderOptions.shader, show_default=True, help="SAPIEN camera shader: minimal, default or rt."
)
@click.option(
    "--seed", default=RenderOptions.seed, show_default=True, help="Seed of cameras, lights, materials and sensor noise."
)
@click.option("--no-randomise", is_flag=True, help="Fixed lights and the assets' own colours.")
@click.option(
    "--workers", default=1, show_default=True, help="Worker processes (one renderer each, one per episode)."
)
@ray_option
@click.option("--quiet", is_flag=True, help="No progress bar.")
def render(
    dataset: str,
    views: int,
    width: int,
    height: int,
    stereo: str,
    stereo_width: int,
    stereo_matcher: str,
    save_ir: bool,
    cameras: str,
    episodes: str | None,
    shader: str,
    seed: int,
    no_randomise: bool,
    workers: int,
    ray_address: str | None,
    quiet: bool,
) -> None:
    """Render RGB, depth, part segmentation and D415 stereo depth of stored episodes into DATASET.

    Nothing is simulated again: each frame sets the recorded link poses and hand. Each view is sampled from
    (seed, episode, view index), so re-running renders only missing views, and --views 8 after --views 4
    adds views 4-7 and leaves 0-3 as they are. One commit per episode.

    \b
    Examples:
      contactart render data/demo --views 4 --width 320 --height 240
      contactart render data/demo --views 8                      # adds views 4..7
      contactart render data/demo --episodes 'laptop-*' --cameras egocentric --stereo none
      contactart render data/demo --cameras cams.json --save-ir --workers 2
      contactart render s3://bucket/demo --ray auto              # one Ray task per episode
    """
    options = RenderOptions(
        views=views,
        width=width,
        height=height,
        stereo=stereo,
        cameras=cameras,
        shader=shader,
        seed=seed,
        save_ir=save_ir,
        randomise=not no_randomise,
        stereo_width=stereo_width,
        stereo_matcher=stereo_matcher,
    ).check()
    summary = render_dataset(dataset, options, episodes=episodes, workers=workers, progress=not quiet,
                             ray=ray_options(ray_address))
    click.echo(
        f"rendered {summary.views_added} views ({summary.frames_rendered} frame-views) of {summary.episodes} episodes "
        f"in {summary.seconds:.1f} s; {summary.views_kept} views were already there"
    )


commands = [render]
