"""Episodes out as self-contained HDF5 files, and back into a store bit for bit.

One file per episode holds every array of the episode with the store's dtypes and chunk shapes, under the
store's own paths (docs/format.md):

    /                                       file attributes below
    /assets/<asset_id>/bundle               uint8 [N]: the episode's asset, the store's deterministic tar
    /episodes/<episode_id>/sim/<array>      simulation state (sim/time, sim/link_pose, ..., sim/contact_links)
    /episodes/<episode_id>/views/<view>/<array>          rgb, depth, segmentation, stereo_depth
    /episodes/<episode_id>/labels/<labelset>/<array>     object contact and point-cloud label sets

Datasets: the store's dtype (bool is h5py's bool, an HDF5 enum of int8; float16 is IEEE half), its chunk shape
(for sharded images the inner chunk: one frame, `(1, H, W[, 3])`), compression `gzip` (level 4) or `lzf`, with
HDF5's byte shuffle for multi-byte dtypes (as the store's Blosc shuffle). A dimension that is 0 (an episode
without contacts) or smaller than its chunk is made extensible (maxshape None) so the store's chunk shape stays.

Attributes. HDF5 attributes cannot hold nested dicts or lists, so every attribute of a stored group (episode,
view, label set, asset) is written under its own name as a **JSON string** (`json.dumps`, UTF-8, Python's
`NaN`/`Infinity` tokens allowed); `json.loads` of it gives back exactly the value the store holds (the store's
zarr attributes are JSON themselves: numbers, strings, booleans, null, lists, string-keyed objects; an int stays
an int, a float is written by `repr` and reads back to the same float). `decode_attrs` does this for a group.
The file root is ours, not a store group; its attributes are

    contactart_format         "contactart-data-hdf5"  (plain string)
    contactart_hdf5_version   1                       (plain integer; a file with a newer one is refused)
    episode_id                the episode's id        (plain string)
    store_attrs               JSON: the store's root attributes (format, schema_version, splits, hand_model, ...)
    source                    JSON: {"path", "ref", "snapshot_id"} of the store version exported, and versions
    manifest                  JSON: {"<path>": [dtype, shape]} of every dataset the file must hold

The intermediate groups (`sim`, `views`, `labels`) and the arrays carry no attributes in the store, and none in
the file. Exports are atomic: written to `<path>.partial`, then renamed over `path`.

`import_hdf5` rebuilds a store from such files through the store's public write API (`WriteBatch.add_asset`,
`add_episode`, `add_view`, `add_labels`), one commit per file; the root attributes are set to the files' (a
new store is created for them), so the re-imported store holds the same values, attributes and root attributes
and validates. Its chunk layout is the one this contactart_data writes (equal to the exported one for stores
written since 2026-12-15). Tags are not carried: tag the imported store yourself.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data._version import __version__
from contactart_data.errors import ContactArtError, InteropError
from contactart_data.store import Dataset, EpisodeReader, S3Location, dataset_exists, parse_location
from contactart_data.store.dataset import pack_folder
from contactart_data.store.schema import SCHEMA_VERSION, check_attrs

FORMAT = "contactart-data-hdf5"
HDF5_VERSION = 1
COMPRESSIONS = ("gzip", "lzf")
GZIP_LEVEL = 4
# Root attributes that may differ between files of one dataset: `splits` grows as assets are added (merged),
# `hand_model` is null until the first episode.
_MERGED_ROOT_KEYS = ("splits", "hand_model")


def _import_h5py():
    try:
        import h5py
    except ImportError:
        raise InteropError("HDF5 export and import need h5py: pip install h5py") from None
    return h5py


# -- attribute encoding ---------------------------------------------------------------------------------------
def encode_attr(value: Any) -> str:
    """One stored attribute as the JSON string written to HDF5."""
    return json.dumps(value, ensure_ascii=False, allow_nan=True)


def decode_attr(raw: Any) -> Any:
    """The stored value of one HDF5 attribute written by `encode_attr` (str, or bytes from other writers)."""
    if isinstance(raw, np.ndarray) and raw.shape == ():
        raw = raw[()]
    if isinstance(raw, bytes | np.bytes_):
        raw = bytes(raw).decode("utf-8")
    if not isinstance(raw, str):
        raise ValueError(f"not a JSON string but {type(raw).__name__}")
    return json.loads(raw)


def decode_attrs(node: Any) -> dict[str, Any]:
    """All attributes of an h5py group or dataset, decoded (ValueError naming the attribute when one is not JSON)."""
    out = {}
    for key in node.attrs:
        try:
            out[key] = decode_attr(node.attrs[key])
        except ValueError as exc:
            raise ValueError(f"attribute {key}: {exc}") from None
    return out


def _set_attrs(node: Any, attrs: dict[str, Any]) -> None:
    for key, value in attrs.items():
        node.attrs[key] = encode_attr(value)


# -- export -----------------------------------------------------------------------------------------------------
def export_episode_hdf5(ds: Dataset, episode_id: str, path: str | os.PathLike, compression: str = "gzip") -> int:
    """Write one episode (all its arrays, views, label sets, its asset and the store's root attributes) to the
    HDF5 file `path`, atomically; returns the file's size in bytes."""
    if compression not in COMPRESSIONS:
        raise InteropError(f"compression= must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    h5py = _import_h5py()
    path = Path(path)
    ep = ds.episode(episode_id)  # StoreError naming the episode when there is none
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    try:
        with h5py.File(partial, "w") as f:
            _write_file(f, ds, ep, compression)
        with open(partial, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return path.stat().st_size


def _write_file(f: Any, ds: Dataset, ep: EpisodeReader, compression: str) -> None:
    import zarr

    manifest: dict[str, list] = {}
    f.attrs["contactart_format"] = FORMAT
    f.attrs["contactart_hdf5_version"] = np.int64(HDF5_VERSION)
    f.attrs["episode_id"] = ep.episode_id
    f.attrs["store_attrs"] = encode_attr(ds.attrs)
    f.attrs["source"] = encode_attr({"path": str(ds.path), "ref": ds.ref, "snapshot_id": ds.snapshot_id,
                                     "contactart_data": __version__})
    asset_id = ep.attrs.get("asset_id")
    if isinstance(asset_id, str) and asset_id in ds.asset_ids():
        agroup = ds.root[f"assets/{asset_id}"]
        out = f.create_group(f"assets/{asset_id}")
        attrs = dict(agroup.attrs)
        bundle = agroup["bundle"]
        if hashlib.sha256(bundle[...].tobytes()).hexdigest() != attrs.get("sha256"):
            raise InteropError(f"asset {asset_id} in {ds.path} is corrupt (content hash mismatch); not exported")
        _set_attrs(out, attrs)
        _write_array(out, "bundle", bundle, compression)
        manifest[f"assets/{asset_id}/bundle"] = [bundle.dtype.str, list(bundle.shape)]
    base = f"episodes/{ep.episode_id}"
    egroup = ds.root[base]
    out = f.create_group(base)
    _set_attrs(out, dict(egroup.attrs))
    for name, node in sorted(egroup.members(max_depth=None), key=lambda m: m[0]):
        if isinstance(node, zarr.Group):
            _set_attrs(out.require_group(name), dict(node.attrs))
        else:
            if dict(node.attrs):
                raise InteropError(f"{base}/{name} has array attributes, which the store never writes; not exported")
            _write_array(out, name, node, compression)
            manifest[f"{base}/{name}"] = [node.dtype.str, list(node.shape)]
    f.attrs["manifest"] = encode_attr(manifest)


def _write_array(group: Any, name: str, arr: Any, compression: str) -> None:
    """One zarr array as an HDF5 dataset with the store's dtype and (inner) chunk shape, in shard-sized blocks."""
    shape, dtype = tuple(arr.shape), np.dtype(arr.dtype)
    if not shape:  # scalar: HDF5 cannot chunk it
        group.create_dataset(name, data=arr[...], dtype=dtype)
        return
    chunks = tuple(int(c) for c in arr.chunks)
    # HDF5 wants chunk <= size in every fixed dimension; an extensible one keeps the store's chunk shape.
    maxshape = tuple(None if c > s else s for s, c in zip(shape, chunks, strict=True))
    dset = group.create_dataset(
        name, shape=shape, maxshape=maxshape, dtype=dtype, chunks=chunks, compression=compression,
        compression_opts=GZIP_LEVEL if compression == "gzip" else None, shuffle=dtype.itemsize > 1,
    )
    if not int(np.prod(shape)):
        return
    shards = getattr(arr, "shards", None)
    step = int(shards[0]) if shards else shape[0]  # one shard of frames at a time bounds the memory of images
    for start in range(0, shape[0], step):
        dset[start:start + step] = arr[start:start + step]


# -- reading a file -------------------------------------------------------------------------------------------
@dataclass
class _Group:
    attrs: dict[str, Any]
    arrays: list[str] = field(default_factory=list)  # dataset paths inside the file


@dataclass
class EpisodeFile:
    """What one exported file holds (checked complete by `read_header`), without the array values."""

    path: Path
    episode_id: str
    store_attrs: dict[str, Any]
    source: dict[str, Any]
    episode: _Group
    views: dict[str, _Group]
    labels: dict[str, _Group]
    asset_id: str | None = None
    asset: _Group | None = None


def read_header(path: str | os.PathLike) -> EpisodeFile:
    """Open one exported file and check it: format, version, every array of its manifest present with its dtype
    and shape, nothing else, attributes decodable. InteropError naming the file and the first problem."""
    h5py = _import_h5py()
    path = Path(path)
    if not path.is_file():
        raise InteropError(f"HDF5 file not found: {path}")
    if not h5py.is_hdf5(path):
        raise InteropError(f"{path}: not an HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            return _read_header(f, path, h5py)
    except OSError as exc:
        raise InteropError(f"{path}: unreadable HDF5 file ({str(exc).splitlines()[0]})") from None


def _read_header(f: Any, path: Path, h5py: Any) -> EpisodeFile:
    def fail(what: str) -> InteropError:
        return InteropError(f"{path}: {what}")

    if f.attrs.get("contactart_format") != FORMAT or "contactart_hdf5_version" not in f.attrs:
        raise fail(f"not a contactart HDF5 episode file (no contactart_format {FORMAT!r} and "
                   "contactart_hdf5_version attributes)")
    version = f.attrs["contactart_hdf5_version"]
    if not isinstance(version, int | np.integer) or int(version) < 1:
        raise fail(f"attribute contactart_hdf5_version: {version!r} is not a format version")
    if int(version) > HDF5_VERSION:
        raise fail(f"contactart_hdf5_version {int(version)} is newer than this contactart_data {__version__} "
                   f"reads ({HDF5_VERSION}); upgrade contactart_data")
    root: dict[str, Any] = {}
    for key in ("store_attrs", "source", "manifest"):
        if key not in f.attrs:
            raise fail(f"attribute {key} missing")
        try:
            root[key] = decode_attr(f.attrs[key])
        except ValueError as exc:
            raise fail(f"attribute {key}: not JSON ({exc})") from None
    manifest = root["manifest"]
    if not isinstance(manifest, dict) or not isinstance(root["store_attrs"], dict):
        raise fail("attribute manifest or store_attrs: not a JSON object")
    episode_id = f.attrs.get("episode_id")
    if not isinstance(episode_id, str) or f"episodes/{episode_id}" not in f:
        raise fail(f"group episodes/{episode_id} (attribute episode_id) missing")
    if sorted(f["episodes"].keys()) != [episode_id]:
        raise fail(f"group episodes holds {sorted(f['episodes'].keys())}, expected only {episode_id}")

    datasets: dict[str, Any] = {}
    groups: dict[str, Any] = {}

    def visit(name: str, node: Any) -> None:
        (datasets if isinstance(node, h5py.Dataset) else groups)[name] = node

    f.visititems(visit)
    for name, (dtype, shape) in sorted(manifest.items()):
        if name not in datasets:
            raise fail(f"array {name} missing")
        dset = datasets[name]
        if dset.dtype != np.dtype(dtype) or list(dset.shape) != list(shape):
            raise fail(f"array {name}: {dset.dtype} {list(dset.shape)}, the manifest says {dtype} {list(shape)}")
    extra = sorted(set(datasets) - set(manifest))
    if extra:
        raise fail(f"array {extra[0]} is not in the file's manifest")

    def group_attrs(name: str) -> dict[str, Any]:
        try:
            return decode_attrs(groups[name])
        except ValueError as exc:
            raise fail(f"group {name}: {exc}") from None

    base = f"episodes/{episode_id}"
    out = EpisodeFile(path, episode_id, root["store_attrs"], root["source"], _Group(group_attrs(base)), {}, {})
    for name, dset in datasets.items():
        if len(dset.attrs):
            raise fail(f"array {name} has attributes, which the store cannot hold")
    for name in groups:
        parts = name.split("/")
        if name in ("assets", "episodes", base):
            continue
        if parts[0] == "assets":
            if len(parts) != 2 or out.asset_id is not None:
                raise fail(f"group {name}: a file holds one asset, assets/<asset_id>")
            out.asset_id, out.asset = parts[1], _Group(group_attrs(name), [f"{name}/bundle"])
            if f"{name}/bundle" not in datasets:
                raise fail(f"array {name}/bundle missing")
        elif len(parts) == 4 and parts[2] in ("views", "labels"):
            (out.views if parts[2] == "views" else out.labels)[parts[3]] = _Group(group_attrs(name))
        elif parts[0] == "episodes" and len(parts) >= 3 and not (len(parts) > 4 and parts[2] in ("views", "labels")):
            if group_attrs(name):  # sim, views, labels and the like: the store gives them no attributes
                raise fail(f"group {name} has attributes, which the store cannot hold")
        else:
            raise fail(f"group {name}: not a group of a stored episode")
    for name in sorted(datasets):
        if name.startswith("assets/"):
            if out.asset is None or name not in out.asset.arrays:
                raise fail(f"array {name}: an asset holds only its bundle")
            continue
        if not name.startswith(base + "/"):
            raise fail(f"array {name}: not an array of episode {episode_id} or its asset")
        rel = name[len(base) + 1:].split("/")
        if rel[0] == "views" and len(rel) == 3:
            out.views[rel[1]].arrays.append(name)
        elif rel[0] == "labels" and len(rel) == 3:
            out.labels[rel[1]].arrays.append(name)
        elif rel[0] in ("views", "labels"):
            raise fail(f"array {name}: not an array of a view or label set")
        else:
            out.episode.arrays.append(name)
    for key in ("format", "schema_version", "categories", "split_seed"):
        if key not in out.store_attrs:
            raise fail(f"attribute store_attrs: root attribute {key} missing")
    schema = out.store_attrs["schema_version"]
    if out.store_attrs["format"] != "contactart-data" or not isinstance(schema, int):
        raise fail("attribute store_attrs: not the root attributes of a contactart dataset (format, schema_version)")
    if schema > SCHEMA_VERSION:
        raise fail(f"attribute store_attrs: schema_version {schema} is newer than this contactart_data reads "
                   f"({SCHEMA_VERSION}); upgrade contactart_data")
    asset = out.episode.attrs.get("asset_id")
    if out.asset_id is not None and asset != out.asset_id:
        raise fail(f"group assets/{out.asset_id}: the episode's asset_id is {asset!r}")
    return out


# -- import -----------------------------------------------------------------------------------------------------
def import_hdf5(files: list[str | os.PathLike], store: str | os.PathLike, message: str | None = None) -> list[str]:
    """Import exported episode files into `store` (created from the first file's root attributes when it does not
    exist or holds no episode and no asset); returns the ids of the episodes imported.

    Every file is checked before the store is touched. Resumable: an episode the store already holds is skipped,
    so re-running an interrupted import finishes it. A store that holds another dataset (root attributes other
    than the files') is refused. One commit per file, with `message` (default: 'import <episode> from <file>')."""
    h5py = _import_h5py()
    if not files:
        raise InteropError("no HDF5 files to import")
    headers = [read_header(p) for p in files]
    store = parse_location(store)  # a folder or an S3 URL
    existing = _existing_dataset(store)
    root = _merged_root(headers, existing, store)
    if existing is None:
        src = headers[0].store_attrs
        if _empty(store):
            Dataset.create(store, categories=list(src["categories"]), split_seed=int(src["split_seed"]),
                           description=str(src.get("description", "")))
    ds = Dataset.open(store)
    imported: list[str] = []
    for header in headers:
        ds = ds.reopen()
        if ds.has_episode(header.episode_id):
            continue
        try:
            with h5py.File(header.path, "r") as f, ds.write(
                    message or f"import {header.episode_id} from {header.path.name}") as batch:
                batch.replace_root_attrs(root)  # the files' root (an unchanged value rewrites the same JSON)
                _import_episode(f, header, batch)
        except ContactArtError as exc:
            if isinstance(exc, InteropError) and str(exc).startswith(str(header.path)):
                raise
            raise InteropError(f"{header.path}: {exc}") from exc
        imported.append(header.episode_id)
    # The first batch that adds assets assigns their splits; where the source had none (its loaders use the hash
    # split), drop it, so the imported store splits as the source does. (Later batches put the root back first.)
    ds = ds.reopen()
    if "splits" not in root and "splits" in ds.attrs:
        with ds.write("import: keep the source's hash split (no splits attribute)") as batch:
            batch.replace_root_attrs(root)
    return imported


def _same(a: Any, b: Any) -> bool:
    """Equal as stored: the same JSON, so 1, 1.0 and True differ."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _empty(store: Path | S3Location) -> bool:
    """Nothing at `store` yet: no folder (or an empty one), or no repository under the S3 prefix."""
    if isinstance(store, S3Location):
        return not dataset_exists(store)
    return not store.exists() or (store.is_dir() and not any(store.iterdir()))


def _existing_dataset(store: Path | S3Location) -> Dataset | None:
    """The dataset at `store` when it holds an episode or an asset (one to resume into), else None."""
    if _empty(store):
        return None
    ds = Dataset.open(store)  # StoreError: not a dataset, or a newer schema
    return ds if ds.episode_ids() or ds.asset_ids() else None


def _merged_root(headers: list[EpisodeFile], existing: Dataset | None, store: Path | S3Location) -> dict[str, Any]:
    """The root attributes of the imported store: the first file's, with `hand_model` set by any file and the
    `splits` assignments of every file (and of a store resumed into) merged. Files (or a store) of another dataset,
    whose other root attributes differ, are refused."""
    first = headers[0]
    root = {k: v for k, v in first.store_attrs.items() if k not in _MERGED_ROOT_KEYS}
    sources: list[tuple[str, dict[str, Any]]] = [(str(h.path), h.store_attrs) for h in headers]
    if existing is not None:
        sources.insert(0, (f"store {store}", existing.attrs))
    hand, splits = None, None
    for where, attrs in sources:
        other = {k: v for k, v in attrs.items() if k not in _MERGED_ROOT_KEYS}
        if other != root:
            key = sorted(k for k in set(other) | set(root) if other.get(k, ...) != root.get(k, ...))[0]
            raise InteropError(f"{where}: root attribute {key} differs from {first.path}'s: not the same dataset "
                               "(import it into another store)")
        if attrs.get("hand_model") is not None:
            if hand is not None and hand != attrs["hand_model"]:
                raise InteropError(f"{where}: root attribute hand_model {attrs['hand_model'].get('name')} differs "
                                   f"from {hand.get('name')}: episodes of two hand models must not mix")
            hand = attrs["hand_model"]
        if attrs.get("splits") is not None:
            splits = _merge_splits(splits, attrs["splits"], where)
    if "hand_model" in first.store_attrs or hand is not None:
        root["hand_model"] = hand
    if splits is not None:
        root["splits"] = splits
    check_attrs(root, "root_attrs.schema.json", "/")
    return root


def _merge_splits(current: dict[str, Any] | None, new: dict[str, Any], where: str) -> dict[str, Any]:
    if current is None:
        return json.loads(json.dumps(new))
    for key in ("rule", "fractions", "seed"):
        if current.get(key) != new.get(key):
            raise InteropError(f"{where}: root attribute splits.{key} {new.get(key)!r} differs from "
                               f"{current.get(key)!r}: not the same dataset")
    assigned = {c: dict(ids) for c, ids in current["assigned"].items()}
    for category, ids in new.get("assigned", {}).items():
        have = assigned.setdefault(category, {})
        for asset_id, split in ids.items():
            if have.setdefault(asset_id, split) != split:
                raise InteropError(f"{where}: root attribute splits assigns {asset_id} to {split}, another file "
                                   f"to {have[asset_id]}: not the same dataset")
    merged = dict(current)
    merged["assigned"] = {c: {a: assigned[c][a] for a in sorted(assigned[c])} for c in sorted(assigned)}
    return merged


def _import_episode(f: Any, header: EpisodeFile, batch: Any) -> None:
    base = f"episodes/{header.episode_id}"
    if header.asset_id is not None:
        _import_asset(f, header, batch)
    eid = header.episode_id
    batch.add_episode(eid, header.episode.attrs, _read(f, header.episode.arrays, base))
    for view, group in sorted(header.views.items()):
        batch.add_view(eid, view, group.attrs, _read(f, group.arrays, f"{base}/views/{view}"))
    for labelset, group in sorted(header.labels.items()):
        batch.add_labels(eid, labelset, group.attrs, _read(f, group.arrays, f"{base}/labels/{labelset}"))


def _read(f: Any, names: list[str], prefix: str) -> dict[str, np.ndarray]:
    return {name[len(prefix) + 1:]: _values(f, name) for name in names}


def _values(f: Any, name: str) -> np.ndarray:
    try:
        return f[name][...]
    except OSError as exc:  # HDF5 could not read or decode a chunk: a damaged file
        raise InteropError(f"{f.filename}: array {name} is unreadable ({str(exc).splitlines()[0]})") from None


def _import_asset(f: Any, header: EpisodeFile, batch: Any) -> None:
    """Store the file's asset through WriteBatch.add_asset (which takes a folder): unpack its bundle, check that
    the folder packs back to the very same bytes, add it. An asset already stored must have the same content."""
    asset_id, attrs = header.asset_id, header.asset.attrs
    where = f"{header.path}: asset {asset_id}"
    blob = _values(f, f"assets/{asset_id}/bundle").tobytes()
    digest = hashlib.sha256(blob).hexdigest()
    if digest != attrs.get("sha256") or len(blob) != attrs.get("bytes"):
        raise InteropError(f"{where}: bundle does not match its sha256/bytes attributes (corrupt file)")
    extra = sorted(set(attrs) - {"meta", "sha256", "bytes"})
    if extra or not isinstance(attrs.get("meta"), dict):
        raise InteropError(f"{where}: attributes {extra or ['meta']} cannot be stored (the store writes meta, "
                           "sha256 and bytes)")
    if asset_id in batch.root["assets"]:
        stored = dict(batch.root[f"assets/{asset_id}"].attrs)
        if stored.get("sha256") != digest:
            raise InteropError(f"{where}: the store holds another asset {asset_id} (sha256 {stored.get('sha256')})")
        return
    with tempfile.TemporaryDirectory(prefix="contactart-hdf5-asset-") as tmp:
        folder = Path(tmp) / asset_id
        folder.mkdir()
        try:
            with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tar:
                tar.extractall(folder, filter="data")
        except (tarfile.TarError, OSError) as exc:
            raise InteropError(f"{where}: bundle is not a readable tar ({exc})") from None
        # add_asset packs the folder again (store.dataset.pack_folder): refuse to store other bytes than the file's.
        if hashlib.sha256(pack_folder(folder)).hexdigest() != digest:
            raise InteropError(f"{where}: its unpacked folder does not pack back to the same bytes (a bundle not "
                               "written by pack_folder); not imported")
        batch.add_asset(asset_id, folder, attrs["meta"])
