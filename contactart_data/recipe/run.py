"""Recipes: one YAML file names every stage and its parameters; `run` executes them in order, resumably."""

from __future__ import annotations

import copy
import dataclasses
import os
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import jsonschema
import yaml

from contactart_data.conventions.overrides import set_dotted
from contactart_data.errors import ContactArtError
from contactart_data.scale import RayOptions
from contactart_data.store.location import dataset_exists, is_s3
from contactart_data.store.schema import load_json_schema


class RecipeError(ContactArtError):
    """A recipe file is missing, malformed or breaks the recipe schema."""


T = TypeVar("T")


def load_recipe(path: str | os.PathLike, overrides: list[str] = ()) -> dict[str, Any]:
    """Read a recipe, apply `key.sub=value` overrides, and check it against schemas/recipe.schema.json."""
    path = Path(path)
    if not path.is_file():
        raise RecipeError(f"recipe not found: {path}")
    try:
        recipe = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise RecipeError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(recipe, dict):
        raise RecipeError(f"{path}: a recipe is a mapping of stages")
    recipe = copy.deepcopy(recipe)
    for assignment in overrides:
        set_dotted(recipe, assignment, RecipeError)
    validator = jsonschema.Draft202012Validator(load_json_schema("recipe.schema.json"))
    errors = sorted(validator.iter_errors(recipe), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        where = ".".join(str(p) for p in err.absolute_path) or "(top level)"
        if err.validator == "additionalProperties":
            unknown = sorted(set(err.instance) - set(err.schema.get("properties", {})))
            raise RecipeError(f"{path}: unknown key {where + '.' if where != '(top level)' else ''}{unknown[0]}"
                              f" (known: {', '.join(sorted(err.schema.get('properties', {})))})")
        raise RecipeError(f"{path}: {where}: {err.message}")
    return recipe


def stage_options(cls: type[T], section: dict[str, Any], stage: str, **fixed: Any) -> T:
    """A stage's options dataclass from its recipe section: the section's keys are the dataclass's fields (the
    recipe schema lists the same names; a test keeps them equal), so every default lives in the dataclass."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(section) - names)
    if unknown:
        raise RecipeError(f"unknown key {stage}.{unknown[0]} (known: {', '.join(sorted(names - set(fixed)))})")
    values = {**section, **fixed}
    for f in dataclasses.fields(cls):  # YAML's `fps: 5` is an int; the field (and what is stored) is a float
        v = values.get(f.name)
        if isinstance(f.default, float) and isinstance(v, int) and not isinstance(v, bool):
            values[f.name] = float(v)
    return cls(**values).check()


@dataclass
class RunSummary:
    """What `run` did, stage by stage."""

    path: str
    seconds: dict[str, float] = field(default_factory=dict)
    episodes: int = 0
    frames: int = 0
    views: int = 0
    rejected: Counter = field(default_factory=Counter)
    size_bytes: int = 0
    tag: str | None = None
    first_episode: str | None = None


def run_recipe(recipe: dict[str, Any], out: str | None = None, progress: bool = True,
               ray: RayOptions | None = None) -> RunSummary:
    """Run the recipe's stages in order: assets, record, render, label, tag; every stage resumes. `out` may be an
    S3 URL; with `ray`, record, render and label run one Ray task per episode (contactart_data/scale/)."""
    from contactart_data.store import Dataset, validate

    path = out or recipe.get("out") or f"data/{recipe['name']}"
    seed = int(recipe.get("seed", 0))
    assets = recipe["assets"]
    summary = RunSummary(path=str(path))
    if not dataset_exists(path):
        Dataset.create(path, categories=assets["categories"], split_seed=int(recipe.get("split", {}).get("seed", 0)),
                       description=f"recipe {recipe['name']}")
    ds = Dataset.open(path)
    missing = [c for c in assets["categories"] if c not in ds.categories]
    if missing:
        raise RecipeError(f"dataset {path} was created for {ds.categories}, not {missing[0]!r}")

    def timed(stage: str, fn):
        start = time.perf_counter()
        result = fn()
        summary.seconds[stage] = summary.seconds.get(stage, 0.0) + time.perf_counter() - start
        return result

    # assets + record
    from contactart_data.record.stage import RecordOptions, record_dataset

    # The top-level seed is the dataset seed the record stage derives instances and episodes from.
    rec_options = stage_options(RecordOptions, recipe.get("record") or {}, "record", seed=seed)
    instances = assets.get("instances", 1)
    indices = list(range(instances)) if isinstance(instances, int) else list(instances)
    imported = None
    if assets.get("partnet"):
        # Imported assets are a local folder beside the dataset (for an S3 dataset, in the temp folder): the
        # record stage bundles them into the store, and Ray tasks receive them packed.
        imported = (Path(tempfile.gettempdir()) / f"contactart-{recipe['name']}.assets" if is_s3(path)
                    else Path(f"{path}.assets"))
        timed("assets", lambda: _import_partnet(assets["partnet"], imported))
    for category in assets["categories"]:
        if indices:
            result = timed("record", lambda c=category: record_dataset(path, c, rec_options, instances=indices,
                                                                       progress=progress, ray=ray))
            summary.rejected.update(result.reasons if result.rejected else {})
        if imported is not None and _has_category(imported, category):
            result = timed("record", lambda c=category: record_dataset(path, c, rec_options,
                                                                       assets_dir=str(imported), progress=progress,
                                                                       ray=ray))
            summary.rejected.update(result.reasons if result.rejected else {})
    # render
    from contactart_data.render.stage import RenderOptions, render_dataset

    render = recipe.get("render")
    render_options = stage_options(RenderOptions, render, "render") if render else None
    if render_options is not None:
        timed("render", lambda: render_dataset(path, render_options, progress=progress, ray=ray))
    # label
    label = recipe.get("label")
    if label is not None:
        from contactart_data.label import LabelOptions, label_contacts

        label_options = stage_options(LabelOptions, label, "label")
        if render_options is None or render_options.stereo == "none":
            label_options = dataclasses.replace(label_options, depth="clean")  # no stereo depth to label
        timed("label", lambda: label_contacts(path, label_options, progress=progress, ray=ray))
    # tag
    ds = Dataset.open(path)
    tag = recipe.get("tag")
    if tag:
        if tag not in ds.tags():
            ds.tag(tag, message=f"recipe {recipe['name']}")
        summary.tag = tag
    timed("validate", lambda: validate(path))
    info = Dataset.open(path).info()
    summary.episodes, summary.frames, summary.views = info["episodes"], info["frames"], info["views"]
    summary.size_bytes = info["size_bytes"]
    ids = Dataset.open(path).episode_ids()
    summary.first_episode = ids[0] if ids else None
    return summary


def _import_partnet(folders: list[str], out: Path) -> None:
    from contactart_data.assets import import_partnet

    out.mkdir(parents=True, exist_ok=True)
    for folder in folders:
        name = Path(folder).name
        if not any(out.glob(f"*-pm{name}")):
            import_partnet(folder, out)


def _has_category(folder: Path, category: str) -> bool:
    from contactart_data.assets import list_assets

    return any(m["category"] == category for m in list_assets(folder))
