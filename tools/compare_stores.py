"""Compare two contactart datasets array by array: the stored data of a refactor should be bit-identical.

    python tools/compare_stores.py A B [--at REF] [--at-b REF] [--ignore-attr KEY ...] [--max-lines N]

A and B are folders or S3 URLs (`s3://bucket/prefix`, endpoint and keys from AWS_ENDPOINT_URL,
AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY). Both icechunk repositories are opened read-only at REF (a tag, branch or snapshot id; default: branch main;
`--at-b REF` opens B at its own REF, e.g. A at a snapshot of its history against B's main) straight through
icechunk and zarr, independently of the contactart_data code under test. Every group and array is walked
recursively; compared are the set of nodes, each array's dtype, shape, bytes and storage
layout (chunks, shards, codecs, fill value), and the attributes of every group and array (JSON-equal, leaf by
leaf; an array counts as identical only when its attributes are too). One line per difference, then a
summary; exit 0 when identical, 1 otherwise.

`--ignore-attr KEY` (repeatable) leaves out attribute leaves whose key or dotted path matches KEY (fnmatch
patterns, e.g. `created_with.*`); differences among them are still counted in the summary. Two runs of the
quickstart recipe with the same code on the same machine need none: every array and attribute is identical
(only icechunk's snapshot ids and commit times differ, and they are not compared). Across environments the
recorded package versions (`created_with.*`, `render.software.*`, `software.*`) may legitimately differ.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import sys
from typing import Any

import icechunk
import numpy as np
import zarr

icechunk.set_logs_filter("error")
def storage(path: str) -> icechunk.Storage:
    """A folder, or `s3://bucket/prefix` with the endpoint and keys of the AWS_* environment variables."""
    if not path.startswith("s3://"):
        return icechunk.local_filesystem_storage(path)
    bucket, _, prefix = path[len("s3://"):].partition("/")
    endpoint = os.environ.get("AWS_ENDPOINT_URL") or None
    return icechunk.s3_storage(
        bucket=bucket, prefix=prefix.strip("/") or None, endpoint_url=endpoint,
        allow_http=bool(endpoint and endpoint.startswith("http://")), force_path_style=endpoint is not None,
        region=os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1",
        access_key_id=os.environ.get("AWS_ACCESS_KEY_ID"), secret_access_key=os.environ.get("AWS_SECRET_ACCESS_KEY"))


def open_root(path: str, at: str | None) -> tuple[zarr.Group, list[str]]:
    """The root group of the icechunk repository at `path`, read-only at `at`, and the repository's tags."""
    repo = icechunk.Repository.open(storage(path))
    tags = sorted(repo.list_tags())
    if at is None or at in repo.list_branches():
        session = repo.readonly_session(branch=at or "main")
    elif at in tags:
        session = repo.readonly_session(tag=at)
    else:
        session = repo.readonly_session(snapshot_id=at)
    return zarr.open_group(session.store, mode="r"), tags


def nodes(root: zarr.Group) -> dict[str, zarr.Group | zarr.Array]:
    """Every node under `root` (root included, as '/'), by path."""
    found: dict[str, zarr.Group | zarr.Array] = {"/": root}
    found.update({f"/{path}": node for path, node in root.members(max_depth=None)})
    return found


def leaves(value: Any, prefix: str = "") -> dict[str, str]:
    """JSON leaves of an attribute tree by dotted path, each as canonical JSON (so NaN equals NaN)."""
    if isinstance(value, dict) and value:
        out: dict[str, str] = {}
        for key, sub in value.items():
            out.update(leaves(sub, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: json.dumps(value, sort_keys=True)}


def ignored(path: str, patterns: list[str]) -> bool:
    """Whether a dotted leaf path, one of its prefixes or one of its keys matches a pattern."""
    parts = path.split(".")
    names = parts + [".".join(parts[:i]) for i in range(2, len(parts) + 1)]
    return any(fnmatch.fnmatchcase(name, p) for name in names for p in patterns)


def short(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def compare_attrs(a: dict[str, Any], b: dict[str, Any], patterns: list[str]) -> tuple[list[str], int]:
    """(one line per differing attribute leaf, count of differing leaves that match `patterns`)."""
    la, lb = leaves(a), leaves(b)
    lines, skipped = [], 0
    for key in sorted(la.keys() | lb.keys()):
        va, vb = la.get(key, "<absent>"), lb.get(key, "<absent>")
        if va == vb:
            continue
        if ignored(key, patterns):
            skipped += 1
        else:
            lines.append(f"attr {key}: {short(va)} != {short(vb)}")
    return lines, skipped


def layout(arr: zarr.Array) -> dict[str, Any]:
    meta = arr.metadata.to_dict()
    return {k: meta.get(k) for k in ("chunk_grid", "chunk_key_encoding", "codecs", "fill_value", "dimension_names")}


def compare_arrays(a: zarr.Array, b: zarr.Array) -> list[str]:
    """One line per way the two arrays differ: dtype, shape, layout, values or bytes."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return [f"dtype/shape {a.dtype}{list(a.shape)} != {b.dtype}{list(b.shape)}"]
    lines = []
    if layout(a) != layout(b):
        text_a, text_b = (json.dumps(layout(x), sort_keys=True, default=str) for x in (a, b))
        lines.append(f"layout {short(text_a, 200)} != {short(text_b, 200)}")
    va, vb = np.asarray(a[...]), np.asarray(b[...])
    numeric = va.dtype.kind in "biufc"
    if numeric:
        equal = bool(np.array_equal(va, vb, equal_nan=va.dtype.kind in "fc"))
    else:
        equal = va.tolist() == vb.tolist()
    if not equal:
        differ = ~((va == vb) | (np.isnan(va) & np.isnan(vb))) if va.dtype.kind in "fc" else va != vb
        detail = f"{int(np.count_nonzero(differ))} of {va.size} elements differ"
        if numeric and va.dtype.kind != "b":
            diff = np.abs(va[differ].astype(np.complex128 if va.dtype.kind == "c" else np.float64)
                          - vb[differ].astype(np.complex128 if va.dtype.kind == "c" else np.float64))
            detail += f", max abs diff {np.nanmax(diff) if np.isfinite(diff).any() else np.nan:.6g}"
        lines.append(f"values: {detail}")
    elif numeric and va.tobytes() != vb.tobytes():
        lines.append("bytes differ (values equal: signed zeros or NaN payloads)")
    return lines


def kind(node: zarr.Group | zarr.Array | None) -> str:
    return "absent" if node is None else type(node).__name__


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", help="first dataset (icechunk repository folder)")
    parser.add_argument("b", help="second dataset")
    parser.add_argument("--at", default=None, help="tag, branch or snapshot id opened in both (default: main)")
    parser.add_argument("--at-b", default=None, help="open B at this ref instead of --at's")
    parser.add_argument("--ignore-attr", action="append", default=[], metavar="KEY",
                        help="attribute key or dotted path (fnmatch pattern) left out; repeatable")
    parser.add_argument("--max-lines", type=int, default=200, help="difference lines printed at most")
    args = parser.parse_args(argv)
    patterns: list[str] = args.ignore_attr

    at_b = args.at if args.at_b is None else args.at_b
    (root_a, tags_a), (root_b, tags_b) = open_root(args.a, args.at), open_root(args.b, at_b)
    nodes_a, nodes_b = nodes(root_a), nodes(root_b)
    out: list[str] = []
    if tags_a != tags_b and at_b == args.at:
        out.append(f"tags: {tags_a} != {tags_b}")
    arrays = same_arrays = groups = attr_differ = attr_skipped = 0
    for path in sorted(nodes_a.keys() | nodes_b.keys()):
        na, nb = nodes_a.get(path), nodes_b.get(path)
        if na is None or nb is None or type(na) is not type(nb):
            out.append(f"{path}: {kind(na)} != {kind(nb)}")
            arrays += isinstance(na, zarr.Array) or isinstance(nb, zarr.Array)
            groups += isinstance(na, zarr.Group) or isinstance(nb, zarr.Group)
            attr_differ += isinstance(na, zarr.Group) or isinstance(nb, zarr.Group)
            continue
        lines, skipped = compare_attrs(dict(na.attrs), dict(nb.attrs), patterns)
        attr_skipped += skipped
        if isinstance(na, zarr.Array) and isinstance(nb, zarr.Array):
            arrays += 1
            lines += compare_arrays(na, nb)
            same_arrays += not lines  # an array is identical in data, layout and attributes
        else:
            groups += 1
            attr_differ += bool(lines)
        out += [f"{path}: {line}" for line in lines]
    for line in out[: args.max_lines]:
        print(line)
    if len(out) > args.max_lines:
        print(f"... {len(out) - args.max_lines} more difference lines")
    print(f"{arrays} arrays compared, {same_arrays} identical, {arrays - same_arrays} differ; "
          f"attrs: {groups} groups compared, {attr_differ} differ; "
          f"{attr_skipped} differing attribute values ignored ({', '.join(patterns) or 'no --ignore-attr'})")
    return 0 if not out else 1


if __name__ == "__main__":
    sys.exit(main())
