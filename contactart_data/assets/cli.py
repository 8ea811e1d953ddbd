"""`contactart assets ...`: generate procedural instances, import PartNet-Mobility objects, list asset folders."""

from __future__ import annotations

import shutil
from pathlib import Path

import click
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from contactart_data.assets.meta import list_assets
from contactart_data.assets.partnet import COLLISIONS, import_partnet
from contactart_data.assets.procedural import generate_instance
from contactart_data.conventions.categories import CATEGORIES


@click.group()
def assets() -> None:
    """Articulated object assets: procedural categories and PartNet-Mobility import.

    \b
    Examples:
      contactart assets generate --category laptop --count 16 --seed 0 --out data/assets
      contactart assets import ../shared/data/partnet_mobility/7310 --out data/assets
      contactart assets list data/assets
    """


@assets.command()
@click.option("--category", required=True, type=click.Choice(CATEGORIES), help="Object category.")
@click.option(
    "--count", default=16, show_default=True, type=click.IntRange(min=1), help="Number of instances."
)
@click.option(
    "--seed",
    default=0,
    show_default=True,
    type=click.IntRange(min=0),
    help="First seed; seeds are seed..seed+count-1.",
)
@click.option(
    "--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path), help="Output folder."
)
def generate(category: str, count: int, seed: int, out_dir: Path) -> None:
    """Write COUNT seeded instances of CATEGORY, one folder each (<category>-<seed>).

    The same seed always gives byte-identical files; an existing instance folder is replaced.

    \b
    Examples:
      contactart assets generate --category laptop --count 16 --seed 0 --out data/assets
      contactart assets generate --category drawer --count 4 --seed 100 --out data/assets
    """
    with Progress(transient=True) as progress:
        task = progress.add_task(f"generating {category}", total=count)
        for s in range(seed, seed + count):
            generate_instance(category, s, out_dir)
            progress.advance(task)
    click.echo(f"wrote {count} {category} instances (seeds {seed}..{seed + count - 1}) to {out_dir}")


@assets.command("import")
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path), help="Output folder."
)
@click.option(
    "--category",
    type=click.Choice(CATEGORIES),
    default=None,
    help="Category for all PATHS, overriding meta.json model_cat (needed for unknown ones).",
)
@click.option(
    "--scale",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Factor from PartNet units to metres [default: per-category size].",
)
@click.option(
    "--collision",
    type=click.Choice(COLLISIONS),
    default="coacd",
    show_default=True,
    help="coacd: collide CoACD's convex pieces of each link (computed once, cached in the asset folder); "
    "original: PartNet's collision meshes, each collided as its convex hull.",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=None,
    help="CoACD runs at once [default: one per CPU, at most 8; each may hold ~2 GB].",
)
def import_cmd(paths: tuple[Path, ...], out_dir: Path, category: str | None, scale: float | None,
               collision: str, jobs: int | None) -> None:
    """Import PartNet-Mobility object folders (mobility.urdf, textured_objs/, semantics.txt, meta.json).

    Each becomes <category>-pm<id> in the canonical frame (+z up, +x front, metres), with its meshes copied.
    Each link's collision mesh is decomposed into convex pieces by CoACD (1-100 s a mesh, --jobs at once; once:
    a re-import reuses the pieces kept in the asset folder); meta.json records the method and how far the
    collision surface lies from the visual one (`contactart assets list` shows it).

    \b
    Examples:
      contactart assets import ../shared/data/partnet_mobility/10211 --out data/assets
      contactart assets import ../shared/data/partnet_mobility/* --out data/assets
      contactart assets import my_objects/12345 --category safe --out data/assets
      contactart assets import ../shared/data/partnet_mobility/7310 --collision original --out data/assets
    """
    written = []
    with Progress() as progress:
        task = progress.add_task("importing", total=len(paths))
        links = progress.add_task("decomposing collisions", total=None)
        for path in paths:
            def on_link(done: int, total: int, name: str, path=path) -> None:
                progress.update(links, completed=done, total=total, description=f"{path.name}: link {name} decomposed")

            written.append(import_partnet(path, out_dir, category=category, scale=scale, collision=collision,
                                          on_link=on_link, jobs=jobs))
            progress.advance(task)
    for folder in written:
        click.echo(f"wrote {folder}")


@assets.command("list")
@click.argument("root", type=click.Path(path_type=Path))
def list_cmd(root: Path) -> None:
    """Show a table of the assets under ROOT: category, id, source, parts and joints.

    \b
    Examples:
      contactart assets list data/assets
    """
    metas = list_assets(root)
    if not metas:
        click.echo(f"no assets (folders with meta.json) in {root}", err=True)
        return
    # Narrower than the table (80 columns): category and id stay whole, the other cells fold onto more lines
    # instead of ending in an ellipsis, so nothing a user would copy is cut.
    table = Table(title=f"{len(metas)} assets in {root}")
    for name, key in (("category", "category"), ("id", "id")):
        table.add_column(name, no_wrap=True, min_width=max(len(name), *(len(str(m[key])) for m in metas)))
    for name in ("source", "parts", "joints", "collision", "p95 / max mm", "volume x"):
        table.add_column(name, overflow="fold")
    for meta in metas:
        parts = ", ".join(f"{p['link']}:{p['role']}" for p in meta["parts"])
        joints = ", ".join(
            f"{p['joint']['name']}:{p['joint']['type']}"
            + (
                f"[{p['joint']['limits'][0]:.3g},{p['joint']['limits'][1]:.3g}]"
                if p["joint"]["limits"]
                else ""
            )
            for p in meta["parts"]
            if p["joint"] and p["joint"]["type"] != "fixed"
        )
        table.add_row(meta["category"], meta["id"], meta["source"]["kind"], parts, joints, *_fidelity_cells(meta))
    # Not a terminal (a pipe, a file, a test): wide enough for the collision columns instead of rich's 80.
    Console(width=shutil.get_terminal_size(fallback=(200, 24)).columns).print(table)


def _fidelity_cells(meta: dict) -> tuple[str, str, str]:
    """The collision method, the worst link's collision-to-visual p95 / max distance (mm) and volume ratio."""
    col = meta.get("collision")
    if not col:
        return "-", "-", "-"
    links = [f for f in col["fidelity"].values() if f["p95"] is not None]
    p95 = max((f["p95"] for f in links), default=None)
    worst = max((f["max"] for f in links), default=None)
    ratios = [f["volume_ratio"] for f in links if f["volume_ratio"] is not None]
    dist = "-" if p95 is None else f"{1000 * p95:.1f} / {1000 * worst:.1f}"
    return col["method"], dist, (f"{min(ratios):.2f}-{max(ratios):.2f}" if ratios else "-")


commands = [assets]
