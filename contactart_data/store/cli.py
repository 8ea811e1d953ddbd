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
    table.add_row("size of this version", _size(info["version_bytes"]) + " (its arrays' chunks and metadata)")
    table.add_row("size on disk", _size(info["size_bytes"]) + " (all versions)")
    tags = ", ".join(f"{k}={v[:8]}" for k, v in info["tags"].items())
    table.add_row("versions", f"{info['snapshots']} snapshots; tags: {tags or '-'}")
    Console().print(table)


@click.command("validate")
@click.argument("path", type=click.Path())
@_at
@click.option("--deep", is_flag=True, help="Also read every chunk and verify its checksum (reads the whole version).")
def validate_cmd(path: str, at: str | None, deep: bool) -> None:
    """Check a dataset against the schemas; exit code 2 names the first offending array or attribute.

    With --deep, every chunk of the version is read and its CRC32C checked; each bad chunk is reported as
    `episode / array / chunk index: checksum mismatch` (or `does not decode`) with the snapshot that last
    wrote it, and the exit code is 2.

    \b
    Examples:
      contactart validate data/demo
      contactart validate data/demo --at v1 --deep
    """
    found = problems(path, at=at)
    if found:
        for line in found[1:10]:
            click.echo(f"  also: {line}", err=True)
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise click.exceptions.Exit(_fail(f"invalid dataset {path}: {found[0]}{more}"))
    ds = Dataset.open(path, at=at)
    if deep:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from contactart_data.store.integrity import deep_check

        columns = [TextColumn("[bold]validate --deep"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
        with Progress(*columns, transient=True) as bar:
            task = bar.add_task("arrays", total=None)
            report = deep_check(path, at=at, progress=lambda done, total: bar.update(task, completed=done,
                                                                                     total=total))
        if report.bad:
            for bad in report.bad[1:10]:
                click.echo(f"  also: {bad}", err=True)
            more = f" (and {len(report.bad) - 1} more)" if len(report.bad) > 1 else ""
            raise click.exceptions.Exit(_fail(f"damaged dataset {path}: {report.bad[0]}{more}"))
        unverified = (f"; {report.without_checksum} arrays written before checksums were decoded, not verified"
                      if report.without_checksum else "")
        click.echo(f"ok: {path} @ {ds.ref} ({ds.snapshot_id}) follows schema_version {ds.attrs['schema_version']}; "
                   f"{report.chunks} chunks of {report.arrays} arrays read, checksums match{unverified}")
        return
    click.echo(f"ok: {path} @ {ds.ref} ({ds.snapshot_id}) follows schema_version {ds.attrs['schema_version']}")


@click.command("gc")
@click.argument("path", type=click.Path())
@click.option("--dry-run", is_flag=True, help="Report what would be removed; remove nothing.")
@click.option("--expire-older-than", "days", type=float, default=None, metavar="DAYS",
              help="First expire snapshots older than DAYS (their history; tagged versions and branch tips stay).")
def gc_cmd(path: str, dry_run: bool, days: float | None) -> None:
    """Remove chunks, manifests and snapshots that no branch, tag or snapshot reaches, and report the bytes freed.

    What is unreachable: the writes of a run killed before its commit, of a commit that failed (a full disk),
    and, with --expire-older-than, the history of expired snapshots. Every version you can `--at` stays,
    unless you expire it. Refused while a writer has a batch open.

    \b
    Examples:
      contactart gc data/demo --dry-run
      contactart gc data/demo
      contactart gc data/demo --expire-older-than 30
    """
    from contactart_data.store.integrity import collect_garbage

    report = collect_garbage(path, dry_run=dry_run, expire_older_than_days=days)
    verb = "would free" if dry_run else "freed"
    expired = f"; expired {report.snapshots_expired} snapshots" if days is not None and not dry_run else ""
    click.echo(f"{verb} {_size(report.bytes_deleted)} ({report.bytes_deleted} bytes): {report.chunks_deleted} chunks, "
               f"{report.manifests_deleted} manifests, {report.snapshots_deleted} snapshots{expired}")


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


commands = [init_cmd, info_cmd, validate_cmd, gc_cmd, log_cmd, tag_cmd]
