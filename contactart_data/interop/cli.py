"""CLI verbs of interop: `export` and `import-hdf5`."""

from __future__ import annotations

from pathlib import Path

import click

from contactart_data.interop.export import COMPRESSIONS, FORMATS, ExportOptions, export_dataset


@click.command("export")
@click.argument("dataset", type=click.Path())
# Plain strings, checked by ExportOptions.check(): an unknown value is then one line, as every user error here.
@click.option("--to", "to", required=True, help=f"Target format: {' | '.join(FORMATS)}.")
@click.option("--out", required=True, type=click.Path(), help="Output folder (created; resumed when it holds a "
              "partial export of the same episodes).")
@click.option("--episodes", default=ExportOptions.episodes,
              help="Episode ids, glob patterns or category:NAME, comma-separated (default: all).")
@click.option("--at", default=ExportOptions.at, help="Export this tag, branch or snapshot (default: main).")
@click.option("--force", is_flag=True, default=ExportOptions.force,
              help="Overwrite an earlier export in --out (a folder that holds no export is never deleted).")
@click.option("--compression", default=ExportOptions.compression, show_default=True,
              help=f"HDF5 compression of --to hdf5: {' | '.join(COMPRESSIONS)}.")
def export_cmd(dataset: str, to: str, out: str, episodes: str | None, at: str | None, force: bool,
               compression: str) -> None:
    """Export episodes to ManiSkill3 trajectories, plain HDF5 (one file per episode) or a LeRobot v3.0 dataset.

    \b
    maniskill: OUT/trajectory.h5 + trajectory.json (+ OUT/assets/); replay with ManiSkill's own tool:
      python -m mani_skill.trajectory.replay_trajectory --traj-path OUT/trajectory.h5 --use-env-states -b physx_cpu
    hdf5:      OUT/<episode>.h5 with every array, view and label set; back with `contactart import-hdf5`.
    lerobot:   OUT/meta/, OUT/data/, OUT/videos/ (LeRobot v3.0): MANO + object state, next-frame actions.
    Field-by-field mappings and what each format loses: docs/interop.md.

    \b
    Examples:
      contactart export data/quickstart --to maniskill --out exports/qs-maniskill
      contactart export data/quickstart --to hdf5 --out exports/qs-h5 --episodes 'laptop-*' --at v1
      contactart export data/quickstart --to lerobot --out exports/qs-lerobot --force
    """
    options = ExportOptions(to=to, episodes=episodes, at=at, force=force, compression=compression)
    summary = export_dataset(dataset, out, options)
    how = "resumed" if summary.resumed else "wrote"
    click.echo(f"{how} {len(summary.episodes)} episode(s) as {to} in {out} ({summary.bytes / 1e6:.1f} MB, "
               f"{summary.seconds:.1f} s)")


@click.command("import-hdf5")
@click.argument("files", nargs=-1, required=True, type=click.Path())
@click.option("--into", "into", required=True, type=click.Path(), help="Store to create (or add new episodes to).")
def import_hdf5_cmd(files: tuple[str, ...], into: str) -> None:
    """Import episode files written by `contactart export --to hdf5` into a store (a new one, or new episodes).

    \b
    Examples:
      contactart import-hdf5 exports/qs-h5/*.h5 --into data/qs-copy
    """
    from contactart_data.interop.hdf5 import import_hdf5

    paths = [Path(f) for f in files]
    if len(paths) == 1 and paths[0].is_dir():
        paths = sorted(paths[0].glob("*.h5"))
    imported = import_hdf5(paths, into)  # a folder or an s3:// URL (Path() would fold its "//")
    click.echo(f"imported {len(imported)} episode(s) into {into}")


commands = [export_cmd, import_hdf5_cmd]
