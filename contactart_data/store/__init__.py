"""The dataset store: zarr v3 in an icechunk repository, with atomic batch commits and immutable tags."""

from __future__ import annotations

from contactart_data.store.dataset import Dataset, EpisodeReader, Version, WriteBatch, read_frames_batch
from contactart_data.store.location import S3Location, dataset_exists, is_s3, parse_location
from contactart_data.store.schema import SCHEMA_VERSION, ArraySpec, group_specs
from contactart_data.store.validate import problems, validate

__all__ = [
    "SCHEMA_VERSION",
    "ArraySpec",
    "Dataset",
    "EpisodeReader",
    "S3Location",
    "Version",
    "WriteBatch",
    "dataset_exists",
    "group_specs",
    "is_s3",
    "parse_location",
    "problems",
    "read_frames_batch",
    "validate",
]
