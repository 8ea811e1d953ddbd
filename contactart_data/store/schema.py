"""The machine-readable schemas in `schemas/`: attribute JSON Schemas and the array specification."""

from __future__ import annotations

import functools
import importlib.resources
import json
import re
from dataclasses import dataclass
from typing import Any

import jsonschema
import numpy as np

from contactart_data.errors import SchemaError

# Package data, found through importlib.resources so an installed wheel (not only a checkout) finds it.
SCHEMA_DIR = importlib.resources.files("contactart_data") / "schemas"
# 2: object label sets seed their surface samples from the whole asset id (docs/format.md, "Versions").
SCHEMA_VERSION = 2

_DIM = re.compile(r"^([A-Za-z][A-Za-z0-9]*)(?:\+(\d+))?$")


@dataclass(frozen=True)
class ArraySpec:
    """What one stored array must look like."""

    name: str
    dtype: np.dtype
    shape: tuple[str | int, ...]
    units: str | None
    frame: str | None
    required: bool
    description: str


@dataclass(frozen=True)
class GroupSpec:
    """A kind of group (episode, view) with its path pattern, attribute schema and arrays."""

    kind: str
    path: str
    attrs_schema: str | None
    arrays: dict[str, ArraySpec]


@functools.cache
def load_json_schema(name: str) -> dict[str, Any]:
    """Load one JSON Schema file from `schemas/` by file name."""
    path = SCHEMA_DIR / name
    if not path.is_file():
        raise SchemaError(f"schema file missing: {path}")
    return json.loads(path.read_text())


@functools.cache
def group_specs() -> dict[str, GroupSpec]:
    """The group and array specifications of `schemas/arrays.json`, checked against their own schema."""
    raw = load_json_schema("arrays.json")
    jsonschema.validate(raw, load_json_schema("array_spec.schema.json"))
    specs = {}
    for kind, group in raw["groups"].items():
        arrays = {
            name: ArraySpec(
                name=name,
                dtype=np.dtype(a["dtype"]),
                shape=tuple(a["shape"]),
                units=a["units"],
                frame=a["frame"],
                required=a["required"],
                description=a["description"],
            )
            for name, a in group["arrays"].items()
        }
        specs[kind] = GroupSpec(kind, group["path"], group.get("attrs_schema"), arrays)
    return specs


def check_attrs(attrs: dict[str, Any], schema_name: str, where: str) -> None:
    """Raise SchemaError naming the first attribute of `where` that breaks the schema."""
    validator = jsonschema.Draft202012Validator(load_json_schema(schema_name))
    errors = sorted(validator.iter_errors(attrs), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        key = ".".join(str(p) for p in err.absolute_path) or "(attributes)"
        raise SchemaError(f"{where}: attribute {key}: {err.message}")


def match_shape(spec: ArraySpec, shape: tuple[int, ...], dims: dict[str, int], where: str) -> None:
    """Check `shape` against the spec's pattern, binding symbolic dims (T, L, ...) in `dims`."""
    if len(shape) != len(spec.shape):
        raise SchemaError(f"{where}: shape {list(shape)}, expected {list(spec.shape)} ({len(spec.shape)} dims)")
    for size, want in zip(shape, spec.shape, strict=True):
        if isinstance(want, int):
            if size != want:
                raise SchemaError(f"{where}: shape {list(shape)}, expected {list(spec.shape)}")
            continue
        symbol, offset = _DIM.match(want).groups()
        base = size - int(offset or 0)
        if base < 0 or dims.setdefault(symbol, base) != base:
            raise SchemaError(
                f"{where}: shape {list(shape)} disagrees with {list(spec.shape)} where {symbol}={dims[symbol]}"
            )


def check_array(spec: ArraySpec, dtype: np.dtype, shape: tuple[int, ...], dims: dict[str, int], where: str) -> None:
    """Check one array's dtype and shape against its spec."""
    if np.dtype(dtype) != spec.dtype:
        raise SchemaError(f"{where}: dtype {np.dtype(dtype)}, expected {spec.dtype}")
    match_shape(spec, shape, dims, where)


def prepare_array(spec: ArraySpec, value: Any, dims: dict[str, int], where: str) -> np.ndarray:
    """Turn user data into the stored dtype, refusing lossy casts, wrong shapes and NaN values."""
    arr = np.asarray(value)
    if arr.dtype != spec.dtype:
        if not np.can_cast(arr.dtype, spec.dtype, casting="same_kind"):
            raise SchemaError(f"{where}: dtype {arr.dtype} cannot be stored as {spec.dtype}")
        arr = arr.astype(spec.dtype)
    match_shape(spec, arr.shape, dims, where)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise SchemaError(f"{where}: {bad} NaN or infinite values")
    return np.ascontiguousarray(arr)
