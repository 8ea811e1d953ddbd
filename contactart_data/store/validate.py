"""Check a stored dataset against the schemas in `schemas/`."""

from __future__ import annotations

import os

import zarr

from contactart_data.errors import SchemaError, StoreError
from contactart_data.store.dataset import Dataset
from contactart_data.store.schema import SCHEMA_VERSION, GroupSpec, check_array, check_attrs, group_specs


def problems(path: str | os.PathLike, at: str | None = None, limit: int = 50) -> list[str]:
    """All schema violations of the dataset at a version (at most `limit`), first offending item first."""
    ds = Dataset.open(path, at=at, check_schema=False)
    found: list[str] = []

    def note(fn, *args) -> None:
        try:
            fn(*args)
        except SchemaError as exc:
            found.append(str(exc))

    version = ds.attrs.get("schema_version")
    if isinstance(version, int) and version > SCHEMA_VERSION:
        return [f"/: attribute schema_version: {version} is newer than this contactart_data reads ({SCHEMA_VERSION})"]
    note(check_attrs, ds.attrs, "root_attrs.schema.json", "/")
    if "episodes" not in ds.root:
        return [*found, "/episodes: required group missing"]
    specs = group_specs()
    for eid in ds.episode_ids():
        if len(found) >= limit:
            break
        group = ds.root[f"episodes/{eid}"]
        attrs = dict(group.attrs)
        where = f"episodes/{eid}"
        note(check_attrs, attrs, specs["episode"].attrs_schema, where)
        dims = {"T": int(attrs["n_frames"])} if isinstance(attrs.get("n_frames"), int) else {}
        _check_group(group, specs["episode"], where, dims, note, found, skip=("views", "labels"))
        if "labels" in group:
            for labelset in sorted(group["labels"].group_keys()):
                lgroup = group[f"labels/{labelset}"]
                lattrs = dict(lgroup.attrs)
                lwhere = f"{where}/labels/{labelset}"
                kind = lattrs.get("kind")
                if kind not in specs or not specs[kind].path.endswith("/labels/{labelset}"):
                    found.append(f"{lwhere}: attribute kind: unknown label kind {kind!r}")
                    continue
                note(check_attrs, lattrs, specs[kind].attrs_schema, lwhere)
                _check_group(lgroup, specs[kind], lwhere, dict(dims), note, found)
        if "views" in group:
            for view in sorted(group["views"].group_keys()):
                vgroup = group[f"views/{view}"]
                vattrs = dict(vgroup.attrs)
                vwhere = f"{where}/views/{view}"
                note(check_attrs, vattrs, specs["view"].attrs_schema, vwhere)
                vdims = dict(dims)
                if isinstance(vattrs.get("height"), int) and isinstance(vattrs.get("width"), int):
                    vdims.update(Hpx=vattrs["height"], Wpx=vattrs["width"])
                _check_group(vgroup, specs["view"], vwhere, vdims, note, found)
    return found[:limit]


def _check_group(group: zarr.Group, spec: GroupSpec, where: str, dims: dict, note, found, skip=()) -> None:
    present = {name: arr for name, arr in group.arrays()}
    for sub in sorted(group.group_keys()):
        if sub in skip:
            continue
        for name, arr in group[sub].arrays():
            present[f"{sub}/{name}"] = arr
    for name, aspec in spec.arrays.items():
        if name not in present:
            if aspec.required:
                found.append(f"{where}/{name}: required array missing")
            continue
        arr = present[name]
        note(check_array, aspec, arr.dtype, arr.shape, dims, f"{where}/{name}")
    for name in sorted(set(present) - set(spec.arrays)):
        found.append(f"{where}/{name}: not an array of the schema (schemas/arrays.json)")


def validate(path: str | os.PathLike, at: str | None = None) -> None:
    """Raise SchemaError naming the first offending array or attribute; return None for a valid store."""
    found = problems(path, at=at, limit=50)
    if found:
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise SchemaError(f"invalid dataset {path}: {found[0]}{more}")


__all__ = ["StoreError", "problems", "validate"]
