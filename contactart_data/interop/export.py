"""`contactart export`: a dataset's episodes out to ManiSkill3, HDF5 or LeRobot (docs/interop.md).

The output folder carries a marker, `.contactart-export.json`: {format, dataset, snapshot, episodes, complete}.
A re-run of the same export (same format, snapshot and episodes) resumes from what the folder holds; a folder
holding anything else, or a complete export, is refused without `force` (which empties it first). Each format
writes its files so that an interrupted run leaves only `*.partial` files or whole ones.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from contactart_data.errors import InteropError
from contactart_data.store import Dataset

FORMATS = ("maniskill", "hdf5", "lerobot")
COMPRESSIONS = ("gzip", "lzf")
MARKER = ".contactart-export.json"


@dataclass(frozen=True)
class ExportOptions:
    """What to export, where, and how."""

    to: str = "hdf5"  # maniskill | hdf5 | lerobot
    episodes: str | None = None  # the store's episode selector (Dataset.select_episodes); None: all
    at: str | None = None  # tag, branch or snapshot; None: the tip of main
    force: bool = False  # empty an existing output folder first
    compression: str = "gzip"  # hdf5: gzip (portable) or lzf (faster, h5py-only)

    def check(self) -> ExportOptions:
        """Raise InteropError naming the first bad option; return self."""
        if self.to not in FORMATS:
            raise InteropError(f"unknown export format {self.to!r}; known: {', '.join(FORMATS)}")
        if self.compression not in COMPRESSIONS:
            raise InteropError(f"unknown compression {self.compression!r}; known: {', '.join(COMPRESSIONS)}")
        return self


@dataclass
class ExportSummary:
    """What an export did."""

    format: str
    out: Path
    episodes: list[str] = field(default_factory=list)
    resumed: bool = False
    bytes: int = 0
    seconds: float = 0.0


def _prepare_out(out: Path, job: dict[str, Any], force: bool) -> bool:
    """Make `out` ready for `job`; True when it resumes a partial export of the same job. `force` empties a
    folder holding an earlier export (and nothing else: a folder without the marker is refused)."""
    marker = out / MARKER
    if out.exists() and not out.is_dir():
        raise InteropError(f"--out {out} is a file, not a folder")
    if out.exists() and any(out.iterdir()):
        if not marker.is_file():
            # Even with --force: a folder this command did not write is never deleted.
            raise InteropError(f"--out {out} exists, is not empty and holds no export ({MARKER}); choose a new "
                               "or empty folder")
        if force:
            shutil.rmtree(out)
        else:
            try:
                old = json.loads(marker.read_text())
            except (OSError, ValueError):
                raise InteropError(f"--out {out}: unreadable {MARKER}; pass --force to replace it") from None
            if old.get("complete"):
                raise InteropError(f"--out {out} already holds a complete {old.get('format')} export; "
                                   "pass --force to overwrite it")
            if {k: old.get(k) for k in job} != job:
                raise InteropError(f"--out {out} holds a partial export of something else; pass --force to "
                                   "replace it")
            return True
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({**job, "complete": False}, indent=1))
    return False


def _folder_bytes(out: Path) -> int:
    return sum(p.stat().st_size for p in out.rglob("*") if p.is_file())


def export_dataset(
    path: str | Path, out: str | Path, options: ExportOptions | None = None, *, progress: bool = True
) -> ExportSummary:
    """Export the selected episodes of the dataset at `path` into the folder `out`; resumes; see the module doc."""
    o = (options or ExportOptions()).check()
    ds = Dataset.open(path, at=o.at)
    episodes = ds.select_episodes(o.episodes)
    if not episodes:
        raise InteropError(f"dataset {path} has no episodes to export")
    out = Path(out)
    if isinstance(ds.path, Path):
        src = ds.path.resolve()
        if out.resolve() == src or src.is_relative_to(out.resolve()) or out.resolve().is_relative_to(src):
            raise InteropError(f"--out {out} overlaps the dataset {path}: export to a folder outside it")
        source = str(src)
    else:
        source = str(ds.path)  # an S3 URL
    job = {"format": o.to, "dataset": source, "snapshot": ds.snapshot_id, "episodes": episodes}
    if o.to == "hdf5":
        job["compression"] = o.compression
    summary = ExportSummary(o.to, out, episodes)
    start = time.perf_counter()
    summary.resumed = _prepare_out(out, job, o.force)
    columns = [TextColumn(f"[bold]export {o.to}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task(o.to, total=len(episodes))

        def advance(_episode_id: str) -> None:
            bar.advance(task)

        if o.to == "maniskill":
            from contactart_data.interop.maniskill import export_maniskill

            export_maniskill(ds, episodes, out, progress=advance)
        elif o.to == "hdf5":
            from contactart_data.interop.hdf5 import export_episode_hdf5

            for eid in episodes:
                target = out / f"{eid}.h5"
                if not target.is_file():  # written atomically: a file there is whole
                    export_episode_hdf5(ds, eid, target, o.compression)
                advance(eid)
        else:
            from contactart_data.interop.lerobot import export_lerobot

            export_lerobot(ds, episodes, out, progress=advance)
    (out / MARKER).write_text(json.dumps({**job, "complete": True}, indent=1))
    summary.bytes = _folder_bytes(out)
    summary.seconds = time.perf_counter() - start
    return summary
