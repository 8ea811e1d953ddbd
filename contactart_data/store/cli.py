"""CLI verbs of the store: init, info, validate, log, tag."""

from __future__ import annotations

import json

import click
from rich.console import Console
from rich.table import Table

from contactart_data.conventions.categories import CATEGORIES
from contactart_data.store.dataset import Dataset
from contactart_data.store.validate import problems

_at = click.option("--at", "at", metavar="TAG|SNAPSHOT", default=None, help="Read at this tag or snapshot id.")


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


@click.command("init")
@click.argument("path", type=click.Path())
@click.option(
    "--categories",
    default=",".join(CATEGORIES),
    show_default=True,
    help="Comma-separated categories the dataset will hold.",
)
@click.option("--split-seed", default=0, show_default=True, help="Seed of the train/val/test split by instance.")
@click.option("--description", default="", help="Free text stored in the root attributes.")
def init_cmd(path: str, categories: str, split_seed: int, description: str) -> None:
    """Create an empty dataset at PATH.

    \b
    Examples:
      contactart init data/mine
      contactart init data/laptops --categories laptop --split-seed 3
    """
    cats = [c.strip() for c in categories.split(",") if c.strip()]
    ds = Dataset.create(path, categories=cats, split_seed=split_seed, description=description)
    click.echo(f"created {ds.path} (categories: {', '.join(ds.categories)}; snapshot {ds.snapshot_id})")


@click.command("info")
@click.argument("path", type=click.Path())
@_at
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def info_cmd(path: str, at: str | None, as_json: bool) -> None:
    """Summarise a dataset: categories, episodes, frames, views, splits, size and versions.

    \b
    Examples:
      contactart info data/demo
      contactart info data/demo --at v1
      contactart info data/demo --json
    """
    info = Dataset.open(path, at=at).info()
    if as_json:
        click.echo(json.dumps(info, indent=2, default=str))
        return
    table = Table(title=f"{info['path']} @ {info['version']}", show_header=False)
    table.add_row("snapshot", info["snapshot_id"])
    table.add_row("schema version", str(info["schema_version"]))
    table.add_row("categories", ", ".join(info["categories"]))
    per_cat = ", ".join(f"{k}: {v}" for k, v in sorted(info["episodes_per_category"].items()))
    table.add_row("episodes", f"{info['episodes']}" + (f" ({per_cat})" if per_cat else ""))
    table.add_row("frames", str(info["frames"]))
    table.add_row("views", str(info["views"]))
    reasons = ", ".join(f"{k}: {v}" for k, v in sorted(info["qa_reasons"].items()))
    table.add_row("QA failed", f"{info['qa_failed']}" + (f" ({reasons})" if reasons else ""))
    splits = ", ".join(f"{c}: {n['train']}/{n['val']}/{n['test']}" for c, n in info["splits_per_category"].items())
    rule = "stored" if info["split_rule"] != "hash" else "hash of split_seed, not stored"
    table.add_row("splits", f"train/val/test instances: {splits or '-'} ({rule})")
    hand = info["hand_model"]
    table.add_row("hand model", f"{hand['name']} ({hand['sha256'][:12]})" if hand else "-")
    table.add_row("size on disk", _size(info["size_bytes"]) + " (all versions)")
    tags = ", ".join(f"{k}={v[:8]}" for k, v in info["tags"].items())
    table.add_row("versions", f"{info['snapshots']} snapshots; tags: {tags or '-'}")
    Console().print(table)


@click.command("validate")
@click.argument("path", type=click.Path())
@_at
def validate_cmd(path: str, at: str | None) -> None:
    """Check a dataset against the schemas; exit code 2 names the first offending array or attribute.

    \b
    Examples:
      contactart validate data/demo
      contactart validate data/demo --at v1
    """
    found = problems(path, at=at)
    if found:
        for line in found[1:10]:
            click.echo(f"  also: {line}", err=True)
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise click.exceptions.Exit(_fail(f"invalid dataset {path}: {found[0]}{more}"))
    ds = Dataset.open(path, at=at)
    click.echo(f"ok: {path} @ {ds.ref} ({ds.snapshot_id}) follows schema_version {ds.attrs['schema_version']}")


def _fail(message: str) -> int:
    click.echo(f"error: {message}", err=True)
    return 2


@click.command("log")
@click.argument("path", type=click.Path())
@_at
def log_cmd(path: str, at: str | None) -> None:
    """Show the version history, newest first, with tags.

    \b
    Examples:
      contactart log data/demo
      contactart log data/demo --at v1
    """
    ds = Dataset.open(path, at=at)
    table = Table(title=f"{ds.path} history @ {ds.ref}")
    for col in ("snapshot", "written (UTC)", "tags", "message"):
        table.add_column(col)
    notes = ds.tag_messages()
    for v in ds.log():
        tags = ", ".join(f"{t} ({notes[t]})" if t in notes else t for t in v.tags)
        table.add_row(v.snapshot_id, v.written_at.strftime("%Y-%m-%d %H:%M:%S"), tags, v.message)
    Console().print(table)


@click.command("tag")
@click.argument("path", type=click.Path())
@click.argument("name")
@click.option("--message", "-m", default=None, help="Why this version is tagged; shown by `log`.")
@_at
def tag_cmd(path: str, name: str, message: str | None, at: str | None) -> None:
    """Tag the latest commit (or --at SNAPSHOT) with an immutable NAME.

    \b
    Examples:
      contactart tag data/demo v1
      contactart tag data/demo paper-release --at 6BQV8KS92224C9B9WAQ0
    """
    ds = Dataset.open(path)
    snapshot = ds.tag(name, message=message, at=at)
    click.echo(f"tagged {snapshot} as {name}" + (f": {message}" if message else ""))


commands = [init_cmd, info_cmd, validate_cmd, log_cmd, tag_cmd]
