"""The label stage: object-level contact maps for every episode, written beside the episode, resumable."""

from __future__ import annotations

import fnmatch
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from contactart_data.errors import ContactArtError
from contactart_data.label.contact import (
    EXACT_WITHIN,
    auto_sample_count,
    contact_distances,
    hand_vertices,
    physics_agreement,
    posed_samples,
    surface_samples,
)
from contactart_data.store import Dataset


def labelset_name(threshold: float, surface_samples: int | str) -> str:
    """Name of an object-level label set: its parameters, so different settings never mix."""
    return f"object_s{surface_samples}_t{threshold * 1000:g}mm"


def parse_samples(value: str | int) -> int | str:
    """'auto' or a positive sample count."""
    if value == "auto":
        return "auto"
    try:
        count = int(value)
    except (TypeError, ValueError):
        count = 0
    if count < 1:
        raise ContactArtError(f"--surface-samples must be 'auto' or a count >= 1, got {value!r}")
    return count


def select_episodes(ids: list[str], selector: str | None) -> list[str]:
    """Episode ids matching a comma-separated list of ids or glob patterns (all when None)."""
    if not selector:
        return ids
    patterns = [p.strip() for p in selector.split(",") if p.strip()]
    chosen = [e for e in ids if any(fnmatch.fnmatchcase(e, p) for p in patterns)]
    if not chosen:
        raise ContactArtError(f"--episodes {selector!r} matches none of the {len(ids)} episodes")
    return chosen


@dataclass
class LabelSummary:
    """What a label run did."""

    labelset: str
    labelled: int = 0
    skipped: int = 0
    frames: int = 0
    seconds: float = 0.0
    agreement: dict = field(default_factory=dict)  # category -> pooled physics agreement


def label_episode(
    ds: Dataset, episode_id: str, threshold: float, count: int | str, asset_cache: Path, model
) -> tuple:
    """Label one episode: (attrs, arrays) of its object-level contact set."""
    ep = ds.episode(episode_id)
    asset_id = ep.attrs["asset_id"]
    folder = ds.export_asset(asset_id, asset_cache)
    meta = ds.asset_meta(asset_id)
    requested = count
    if count == "auto":
        count = auto_sample_count(folder, meta, ep.attrs["link_names"])
    # The samples depend on the instance only, so every episode of an instance shares them.
    seed = int.from_bytes(asset_id.encode()[:8].ljust(8, b"\0"), "little") % (2**31)
    points, normals, links = surface_samples(folder, meta, ep.attrs["link_names"], count, seed)
    world = posed_samples(ep["sim/link_pose"], points.astype(np.float64), links)
    verts = hand_vertices(model, ep["sim/hand_pose"], ep["sim/hand_shape"], ep["sim/hand_trans"])
    distance = contact_distances(world, verts, np.asarray(model.f))
    contact = distance < threshold
    agreement = physics_agreement(ep["sim/contact_position"], ep["sim/contact_offsets"], world, contact)
    attrs = {
        "kind": "object_contact",
        "threshold": float(threshold),
        "surface_samples": int(count),
        "surface_samples_requested": requested,
        "seed": seed,
        "hand_model": dict(ds.hand_model or {}),
        "exact_within": EXACT_WITHIN,
        "agreement": agreement,
    }
    arrays = {
        "sample_points": points,
        "sample_normals": normals,
        "sample_links": links,
        "distance": np.minimum(distance, 60000.0).astype(np.float16),
        "contact": contact,
    }
    return attrs, arrays


def label_contacts(
    path: str | os.PathLike,
    *,
    threshold: float = 0.005,
    surface_samples: int | str = "auto",
    episodes: str | None = None,
    progress: bool = True,
) -> LabelSummary:
    """Compute object-level contact maps for the dataset's episodes; skips episodes already labelled."""
    from contactart_data.hand import hand_model_identity, load_hand_model

    if not threshold > 0:
        raise ContactArtError(f"--threshold must be > 0 m, got {threshold}")
    surface_samples = parse_samples(surface_samples)
    ds = Dataset.open(path)
    name = labelset_name(threshold, surface_samples)
    summary = LabelSummary(name)
    ids = select_episodes(ds.episode_ids(), episodes)
    if not ids:
        raise ContactArtError(f"{path} has no episodes: run `contactart record {path} --category ...` first")
    model = load_hand_model()
    if ds.hand_model and ds.hand_model.get("sha256") != hand_model_identity(model)["sha256"]:
        raise ContactArtError(
            f"{path} was recorded with hand model {ds.hand_model['name']} ({ds.hand_model['sha256'][:12]}), "
            f"but {hand_model_identity(model)['name']} is active: set --mano-dir / CONTACTART_MANO_DIR to match"
        )
    todo = [e for e in ids if name not in ds.episode(e).label_sets()]
    summary.skipped = len(ids) - len(todo)
    pooled: dict[str, list[int]] = {}
    start = time.perf_counter()
    columns = [TextColumn("[bold]label"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    with tempfile.TemporaryDirectory(prefix="contactart-label-") as cache, Progress(
        *columns, disable=not progress
    ) as bar:
        job = bar.add_task("label", total=len(todo))
        for eid in todo:
            attrs, arrays = label_episode(ds, eid, threshold, surface_samples, Path(cache), model)
            with ds.write(f"label {name} {eid}") as batch:
                batch.add_labels(eid, name, attrs, arrays)
            category = ds.episode(eid).attrs["category"]
            agg = pooled.setdefault(category, [0, 0])
            agg[0] += round(attrs["agreement"]["physics_matched"] * attrs["agreement"]["physics_contacts"]) if (
                attrs["agreement"]["physics_contacts"]) else 0
            agg[1] += attrs["agreement"]["physics_contacts"]
            summary.labelled += 1
            summary.frames += int(arrays["contact"].shape[0])
            bar.update(job, advance=1)
    summary.seconds = time.perf_counter() - start
    summary.agreement = {c: (m / n if n else float("nan")) for c, (m, n) in pooled.items()}
    return summary
