"""HDF5 export and import (contactart_data.interop.hdf5): a store goes out one file per episode and comes back
bit-identical and valid; bad files are refused with one line naming the file; exports are atomic."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr

from contactart_data.errors import InteropError
from contactart_data.interop import hdf5
from contactart_data.interop.hdf5 import decode_attr, encode_attr, export_episode_hdf5, import_hdf5
from contactart_data.store import Dataset, problems, validate
from contactart_data.store.synthetic import synthetic_episode, synthetic_view


def _canon(attrs: dict) -> str:
    """Attributes as canonical JSON: equal only when the values are the same, types included (1, 1.0 and True
    are == in Python, not here)."""
    return json.dumps(attrs, sort_keys=True)


def _tree(ds: Dataset) -> tuple[dict[str, str], dict[str, tuple[str, tuple, bytes]]]:
    """Every group's attributes (canonical JSON) and every array's (dtype, shape, bytes) of a store version."""
    groups = {"": _canon(dict(ds.root.attrs))}
    arrays = {}
    for name, node in ds.root.members(max_depth=None):
        if isinstance(node, zarr.Group):
            groups[name] = _canon(dict(node.attrs))
        else:
            values = node[...]
            arrays[name] = (values.dtype.str, values.shape, values.tobytes())
    return groups, arrays


def _layouts(ds: Dataset) -> dict[str, tuple]:
    return {name: (tuple(node.chunks), node.shards) for name, node in ds.root.members(max_depth=None)
            if isinstance(node, zarr.Array)}


def _export_all(ds: Dataset, folder: Path, compression: str) -> list[Path]:
    files = []
    for eid in ds.episode_ids():
        path = folder / f"{eid}.h5"
        size = export_episode_hdf5(ds, eid, path, compression=compression)
        assert size == path.stat().st_size > 0
        assert not path.with_name(path.name + ".partial").exists()
        files.append(path)
    return files


@pytest.fixture(scope="module")
def exported(small_dataset, tmp_path_factory) -> list[Path]:
    """Every episode of small_dataset exported with gzip (read-only for the tests: copy a file to change it)."""
    return _export_all(Dataset.open(small_dataset), tmp_path_factory.mktemp("hdf5-gzip"), "gzip")


def _check_file(ds: Dataset, path: Path, compression: str) -> int:
    """The file holds the episode's arrays with the store's dtypes, chunk shapes and values, the chosen
    compression, and the store's attributes; returns the number of datasets checked."""
    with h5py.File(path, "r") as f:
        eid = f.attrs["episode_id"]
        assert f.attrs["contactart_format"] == "contactart-data-hdf5"
        assert int(f.attrs["contactart_hdf5_version"]) == 1
        assert _canon(decode_attr(f.attrs["store_attrs"])) == _canon(ds.attrs)
        assert decode_attr(f.attrs["source"])["snapshot_id"] == ds.snapshot_id
        ep = ds.episode(eid)
        asset_id = ep.attrs["asset_id"]
        expected = {f"episodes/{eid}/{n}": node for n, node in ds.root[f"episodes/{eid}"].members(max_depth=None)
                    if isinstance(node, zarr.Array)}
        expected[f"assets/{asset_id}/bundle"] = ds.root[f"assets/{asset_id}/bundle"]
        found = []
        f.visititems(lambda n, node: found.append(n) if isinstance(node, h5py.Dataset) else None)
        assert sorted(found) == sorted(expected)
        for name, arr in expected.items():
            dset = f[name]
            assert dset.dtype == arr.dtype, name
            assert dset.shape == arr.shape, name
            assert dset.chunks == tuple(arr.chunks), name  # the inner chunk for sharded images: one frame
            assert dset.compression == compression, name
            assert dset.shuffle == (arr.dtype.itemsize > 1), name
            if compression == "gzip":
                assert dset.compression_opts == hdf5.GZIP_LEVEL, name
            assert dset[...].tobytes() == arr[...].tobytes(), name
        assert _canon(hdf5.decode_attrs(f[f"episodes/{eid}"])) == _canon(ep.attrs)
        for view in ep.view_ids():
            assert _canon(hdf5.decode_attrs(f[f"episodes/{eid}/views/{view}"])) == _canon(ep.view_attrs(view))
            assert f[f"episodes/{eid}/views/{view}/rgb"].chunks == (1, 120, 160, 3)
        for labelset in ep.label_sets():
            assert _canon(hdf5.decode_attrs(f[f"episodes/{eid}/labels/{labelset}"])) == _canon(ep.label_attrs(labelset))
        assert _canon(hdf5.decode_attrs(f[f"assets/{asset_id}"])) == _canon(dict(ds.root[f"assets/{asset_id}"].attrs))
        return len(expected)


def test_roundtrip_gzip_is_bit_identical_and_valid(small_dataset, exported, tmp_path):
    src = Dataset.open(small_dataset)
    assert len(exported) == 2
    checked = sum(_check_file(src, path, "gzip") for path in exported)
    # 2 episodes x (15 sim + 2 views x 4 + 5 object labels + 2 point-cloud sets x 17) + 2 bundles
    assert checked == 2 * (15 + 8 + 5 + 34) + 2

    out = tmp_path / "imported"
    assert import_hdf5(exported, out) == src.episode_ids()
    validate(out)
    assert problems(out) == []
    dst = Dataset.open(out)
    src_groups, src_arrays = _tree(src)
    dst_groups, dst_arrays = _tree(dst)
    assert len(src_arrays) == checked
    assert sorted(dst_arrays) == sorted(src_arrays)
    for name, (dtype, shape, data) in src_arrays.items():
        assert dst_arrays[name][:2] == (dtype, shape), name
        assert dst_arrays[name][2] == data, f"{name} differs"
    assert sorted(dst_groups) == sorted(src_groups)
    for name, attrs in src_groups.items():
        assert dst_groups[name] == attrs, f"attributes of /{name} differ"
    assert _layouts(dst) == _layouts(src)  # the same chunks and shards as the store writes them
    for eid in src.episode_ids():  # the arrays the issue names are really there
        ep = dst.episode(eid)
        assert ep["sim/contact_position"].shape[0] == ep["sim/contact_offsets"][-1] > 0
        assert ep["sim/hand_qpos"].shape[1] > 0
        assert ep.view_arrays("1") == ["depth", "rgb", "segmentation", "stereo_depth"]
        kinds = sorted(ep.label_attrs(s)["kind"] for s in ep.label_sets())
        assert kinds == ["object_contact", "pointcloud", "pointcloud"]
    for asset_id in src.asset_ids():
        assert dst.asset_meta(asset_id) == src.asset_meta(asset_id)
        assert (dst.export_asset(asset_id, tmp_path / "assets") / "object.urdf").is_file()
    assert dst.attrs["splits"] == src.attrs["splits"] and dst.attrs["hand_model"] == src.attrs["hand_model"]


def test_lzf_export_and_resumed_import(small_dataset, exported, tmp_path):
    src = Dataset.open(small_dataset)
    eid = src.episode_ids()[1]
    path = tmp_path / "one.h5"
    size = export_episode_hdf5(src, eid, path, compression="lzf")
    assert size == path.stat().st_size
    assert _check_file(src, path, "lzf") == 15 + 8 + 5 + 34 + 1
    out = tmp_path / "imported"
    assert import_hdf5([path], out, message="first part") == [eid]
    assert [v.message for v in Dataset.open(out).log()][:2] == ["first part", "create dataset"]
    # resume: the episode already there is skipped, the other one is added; then nothing is left to do
    assert import_hdf5(exported, out) == [e for e in src.episode_ids() if e != eid]
    assert import_hdf5(exported, out) == []
    validate(out)
    assert _tree(Dataset.open(out)) == _tree(src)


def test_import_refuses_another_dataset(exported, tmp_path):
    other = tmp_path / "other"
    ds = Dataset.create(other, categories=["laptop"], description="someone else's")
    attrs, arrays = synthetic_episode(0)
    with ds.write("one episode") as batch:
        batch.add_episode("synthetic-e000", attrs, arrays)
    with pytest.raises(InteropError) as err:
        import_hdf5(exported, other)
    msg = str(err.value)
    assert "\n" not in msg
    assert f"store {other}" in msg and "root attribute categories differs" in msg
    assert Dataset.open(other).episode_ids() == ["synthetic-e000"]


def test_empty_arrays_and_a_store_without_assets_or_splits(tmp_path):
    """An episode without contacts (C = 0) keeps its shape and chunk shape; no asset, no `splits` is made."""
    src = Dataset.create(tmp_path / "src", categories=["laptop"])
    attrs, arrays = synthetic_episode(3, n_frames=4)
    arrays["sim/contact_offsets"] = np.zeros(5, np.int64)
    for name in ("contact_position", "contact_normal", "contact_impulse"):
        arrays[f"sim/{name}"] = np.zeros((0, 3), np.float32)
    arrays["sim/contact_separation"] = np.zeros(0, np.float32)
    arrays["sim/contact_links"] = np.zeros((0, 2), np.int16)
    vattrs, varrays = synthetic_view(1, n_frames=4)
    with src.write("synthetic") as batch:
        batch.add_episode("ep-0", attrs, arrays)
        batch.add_view("ep-0", "0", vattrs, varrays)
    src = src.reopen()
    path = tmp_path / "ep-0.h5"
    export_episode_hdf5(src, "ep-0", path)
    with h5py.File(path, "r") as f:
        dset = f["episodes/ep-0/sim/contact_position"]
        assert dset.shape == (0, 3) and dset.chunks == (1, 3) == src.episode("ep-0").array("sim/contact_position").chunks
        assert "assets" not in f
    assert import_hdf5([path], tmp_path / "dst") == ["ep-0"]
    dst = Dataset.open(tmp_path / "dst")
    validate(dst.path)
    assert "splits" not in dst.attrs
    assert _tree(dst) == _tree(src)


def test_source_without_splits_keeps_the_hash_split(small_dataset, tmp_path):
    """A store written before `splits` existed (loaders use the hash split) does not gain one on import."""
    import icechunk

    copy = tmp_path / "old"
    shutil.copytree(small_dataset, copy)
    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(copy)))
    session = repo.writable_session("main")
    root = zarr.open_group(session.store, mode="r+")
    attrs = root.attrs.asdict()
    del attrs["splits"]
    root.attrs.put(attrs)
    session.commit("test: a store from before the splits attribute")
    src = Dataset.open(copy)
    files = _export_all(src, tmp_path / "files", "lzf")  # two files, two assets: two batches that add assets
    assert import_hdf5(files, tmp_path / "dst") == src.episode_ids()
    dst = Dataset.open(tmp_path / "dst")
    assert "splits" not in dst.attrs
    assert _tree(dst) == _tree(src)
    validate(dst.path)


def _copy(path: Path, tmp_path: Path) -> Path:
    out = tmp_path / path.name
    shutil.copyfile(path, out)
    return out


def _refused(files: list[Path], store: Path) -> str:
    with pytest.raises(InteropError) as err:
        import_hdf5(files, store)
    msg = str(err.value)
    assert "\n" not in msg, msg
    assert not store.exists(), "a refused import touched the store"
    return msg


def test_missing_file(exported, tmp_path):
    missing = tmp_path / "nope.h5"
    msg = _refused([exported[0], missing], tmp_path / "store")
    assert msg == f"HDF5 file not found: {missing}"


def test_not_our_format(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data"] = np.arange(4)
    msg = _refused([foreign], tmp_path / "store")
    assert msg.startswith(f"{foreign}: not a contactart HDF5 episode file")
    text = tmp_path / "text.h5"
    text.write_text("not hdf5")
    assert _refused([text], tmp_path / "store") == f"{text}: not an HDF5 file"


def test_newer_version(exported, tmp_path):
    path = _copy(exported[0], tmp_path)
    with h5py.File(path, "r+") as f:
        f.attrs["contactart_hdf5_version"] = np.int64(2)
    msg = _refused([path], tmp_path / "store")
    assert msg.startswith(f"{path}: contactart_hdf5_version 2 is newer than")
    assert "reads (1)" in msg


def test_missing_array(exported, tmp_path):
    path = _copy(exported[1], tmp_path)
    with h5py.File(path, "r+") as f:
        name = f"episodes/{f.attrs['episode_id']}/views/1/stereo_depth"
        del f[name]
    # the good file first: nothing is imported when any file is bad
    msg = _refused([exported[0], path], tmp_path / "store")
    assert msg == f"{path}: array {name} missing"


def test_bad_attribute_and_bad_compression(small_dataset, exported, tmp_path):
    path = _copy(exported[0], tmp_path)
    with h5py.File(path, "r+") as f:
        eid = f.attrs["episode_id"]
        f[f"episodes/{eid}/views/0"].attrs["intrinsics"] = "[[1, 2"
    msg = _refused([path], tmp_path / "store")
    assert msg.startswith(f"{path}: group episodes/{eid}/views/0: attribute intrinsics:")
    with pytest.raises(InteropError, match=r"^compression= must be one of gzip, lzf, got 'zstd'$"):
        export_episode_hdf5(Dataset.open(small_dataset), eid, tmp_path / "z.h5", compression="zstd")
    assert not (tmp_path / "z.h5").exists() and not (tmp_path / "z.h5.partial").exists()


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_interrupted_export_leaves_nothing(small_dataset, tmp_path, monkeypatch, error):
    src = Dataset.open(small_dataset)
    eid = src.episode_ids()[0]
    path = tmp_path / "ep.h5"
    partial = tmp_path / "ep.h5.partial"
    real, calls = hdf5._write_array, []

    def failing(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 10:
            raise error("interrupted")
        return real(*args, **kwargs)

    monkeypatch.setattr(hdf5, "_write_array", failing)
    with pytest.raises(error):
        export_episode_hdf5(src, eid, path)
    assert len(calls) == 10
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    # an earlier complete export at `path` survives an interrupted re-export unchanged
    monkeypatch.setattr(hdf5, "_write_array", real)
    export_episode_hdf5(src, eid, path)
    before = path.read_bytes()
    monkeypatch.setattr(hdf5, "_write_array", failing)
    calls.clear()
    with pytest.raises(error):
        export_episode_hdf5(src, eid, path)
    assert path.read_bytes() == before and not partial.exists()


def test_attribute_encoding_round_trips_exactly():
    values = [
        {"a": [1, 2.0, -0.0, 1e-300, 0.1 + 0.2], "b": {"c": None, "d": True, "e": "é ✓"}},
        [[1.0, 0.0], [0.0, 1.0]], 3, 3.0, "", None, False, 2**62 + 1,
    ]
    for value in values:
        back = decode_attr(encode_attr(value))
        assert back == value and type(back) is type(value)
        assert encode_attr(back) == encode_attr(value)
    assert math.copysign(1.0, decode_attr(encode_attr(-0.0))) == -1.0
    assert type(decode_attr(encode_attr({"x": 3}))["x"]) is int
    assert math.isnan(decode_attr(encode_attr(float("nan"))))
    assert decode_attr(np.bytes_(b'{"k": [1]}')) == {"k": [1]}


def test_cli_export_then_import_then_validate(small_dataset, tmp_path):
    """The CLI path a user takes: `export --to hdf5`, `import-hdf5 FOLDER --into`, `validate` (exit 0), and the
    re-imported store holds every array of the original bit for bit."""
    import subprocess
    import sys

    cli = [sys.executable, "-m", "contactart_data.cli"]
    out, copy = tmp_path / "h5", tmp_path / "copy"
    steps = [
        cli + ["export", str(small_dataset), "--to", "hdf5", "--out", str(out), "--compression", "lzf"],
        cli + ["import-hdf5", str(out), "--into", str(copy)],
        cli + ["validate", str(copy)],
    ]
    for argv in steps:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (argv[3], proc.stderr[-1500:])
    assert sorted(p.name for p in out.glob("*.h5")) == [f"{e}.h5" for e in Dataset.open(small_dataset).episode_ids()]
    assert _tree(Dataset.open(copy))[1] == _tree(Dataset.open(small_dataset))[1]
    again = subprocess.run(cli + ["import-hdf5", str(out), "--into", str(copy)], capture_output=True, text=True)
    assert again.returncode == 0 and "imported 0 episode(s)" in again.stdout
