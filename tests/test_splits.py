"""The split by instance stored with the dataset: the rule (conventions.splits), its root attribute written in
the commit that adds an asset, concurrent writers, reading it at a version, and the fallbacks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import icechunk
import pytest
import yaml
import zarr
from click.testing import CliRunner

from contactart_data.assets import instance_id
from contactart_data.conventions.categories import CATEGORIES
from contactart_data.conventions.seeds import stable_seed, stable_unit
from contactart_data.conventions.splits import (
    FRACTIONS,
    RULE,
    SPLITS,
    assign_splits,
    hash_split,
    next_split,
    split_counts,
    split_key,
)
from contactart_data.errors import ContactArtError, StoreError
from contactart_data.loaders.index import build_index, resolve_splits, split_of
from contactart_data.store import Dataset, validate
from contactart_data.store.cli import info_cmd
from contactart_data.store.synthetic import synthetic_episode, synthetic_view

REPO = Path(__file__).resolve().parents[1]


def _procedural_ids(category: str, seed: int, instances) -> list[str]:
    """The asset ids `record_dataset` gives procedural instances (record/stage.py `_prepare_assets`)."""
    return [instance_id(category, stable_seed(seed, category, "instance", i) % 100_000) for i in instances]


def _recipe_ids(path: Path) -> tuple[dict[str, list[str]], int]:
    """({category: asset ids}, split seed) of a recipe, as `run_recipe` derives them, without recording."""
    recipe = yaml.safe_load(path.read_text())
    n = recipe["assets"].get("instances", 1)
    indices = list(range(n)) if isinstance(n, int) else list(n)
    seed = int(recipe.get("seed", 0))
    ids = {c: _procedural_ids(c, seed, indices) for c in recipe["assets"]["categories"]}
    return ids, int((recipe.get("split") or {}).get("seed", 0))


# -- the rule ------------------------------------------------------------------------------------------------
def test_counts_by_number_of_instances():
    def counts(n: int) -> tuple[int, ...]:
        c = split_counts(assign_splits({}, [f"x-{i}" for i in range(n)], 0))
        return tuple(c[s] for s in SPLITS)

    # The counts the fractions were chosen for (conventions/splits.py), and the small ones docs/loaders.md lists.
    assert [counts(n) for n in (1, 2, 4, 8, 12, 16)] == [
        (1, 0, 0), (1, 1, 0), (2, 1, 1), (6, 1, 1), (8, 2, 2), (12, 2, 2)]
    assert next_split({"train": 6, "val": 1, "test": 1}) == "train"
    assert next_split({}, (0.1, 0.1, 0.8)) == "train"  # all deficits 0: the first split takes the tie
    with pytest.raises(ContactArtError, match="non-negative"):
        assign_splits({}, ["a"], 0, (0.5, -0.5, 1.0))
    with pytest.raises(ContactArtError, match="has split 'dev'"):
        assign_splits({"a": "dev"}, ["b"], 0)


@pytest.mark.parametrize("recipe", ["contactart5.yaml", "train5.yaml"])
def test_recipe_instances_fill_every_split(recipe):
    path = REPO / "recipes" / recipe
    if not path.is_file():
        pytest.skip(f"{path} not found")
    ids, split_seed = _recipe_ids(path)
    for category, asset_ids in ids.items():
        assert len(set(asset_ids)) == len(asset_ids), category  # no two instances share an id
        c = split_counts(assign_splits({}, asset_ids, split_seed))
        assert c["test"] >= 2 and c["val"] >= 1, (recipe, category, c)
        # `record` adds them one per commit, in instance order: the same counts.
        recorded: dict[str, str] = {}
        for a in asset_ids:
            recorded = assign_splits(recorded, [a], split_seed)
        assert split_counts(recorded) == c


def test_sixteen_instances_seed_0_all_categories():
    old = {}
    for category in CATEGORIES:
        ids = _procedural_ids(category, 0, range(16))
        assert split_counts(assign_splits({}, ids, 0)) == {"train": 12, "val": 2, "test": 2}, category
        h = split_counts({a: hash_split(0, a) for a in ids})
        old[category] = (h["train"], h["val"], h["test"])
    # What the hash split gave the same instances (the reason for the rule).
    assert old["laptop"] == (14, 2, 0) and old["safe"] == (9, 1, 6)


def test_appending_moves_no_instance():
    ids = _procedural_ids("drawer", 0, range(16))
    first = assign_splits({}, ids[:8], 0)
    both = assign_splits(first, ids[8:], 0)
    assert {a: both[a] for a in first} == first  # no old instance moved
    one_go = assign_splits({}, ids, 0)
    # Guaranteed: the counts, which depend on the number of instances only (ties never look at ids).
    assert split_counts(both) == split_counts(one_go) == {"train": 12, "val": 2, "test": 2}
    # Guaranteed: the same assignment where every appended id sorts after every old one by `split_key`.
    ordered = sorted(ids, key=lambda a: split_key(0, a))
    assert assign_splits(assign_splits({}, ordered[:8], 0), ordered[8:], 0) == one_go
    # Not guaranteed otherwise: which instances hold val and test follows the order they arrived in. One asset
    # per commit (how `record` adds them) gives the same counts, whatever the order.
    one_by_one: dict[str, str] = {}
    for a in reversed(ids):
        one_by_one = assign_splits(one_by_one, [a], 0)
    assert split_counts(one_by_one) == split_counts(one_go)


def test_hash_split_is_the_loaders_split_of():
    ids = [f"laptop-{i:04d}" for i in range(500)]
    for fractions in ((0.8, 0.1, 0.1), (0.5, 0.0, 0.5), (1, 2, 3)):
        assert [hash_split(7, a, fractions) for a in ids] == [split_of(7, a, fractions) for a in ids]
    assert split_key(3, "a") == (stable_unit(3, "a"), "a")


# -- through a store -----------------------------------------------------------------------------------------
def _asset_folder(tmp: Path) -> Path:
    folder = tmp / "asset"
    if not folder.is_dir():
        folder.mkdir()
        (folder / "object.urdf").write_text("<robot name='x'/>")
    return folder


def _add_assets(ds: Dataset, ids: dict[str, list[str]], tmp: Path, episodes: bool = True) -> str | None:
    """One commit: each asset (a tiny folder; parts: none), and an episode with one view on it."""
    folder = _asset_folder(tmp)
    with ds.write("assets") as batch:
        for category, asset_ids in ids.items():
            for a in asset_ids:
                assert batch.add_asset(a, folder, {"id": a, "category": category, "parts": []})
                if episodes:
                    attrs, arrays = synthetic_episode(int(stable_seed(a) % 1000), category, n_frames=2)
                    assert batch.add_episode(f"{a}-e000", {**attrs, "asset_id": a}, arrays)
                    vattrs, varrays = synthetic_view(0, n_frames=2, width=16, height=12)
                    assert batch.add_view(f"{a}-e000", "0", vattrs, varrays)
    return batch.snapshot_id


def _index(path: Path, version: str | None = None):
    return build_index(str(path), version, lambda view: "none", need_labels=False)


def _flat(attr: dict) -> dict[str, str]:
    return {a: s for ids in attr["assigned"].values() for a, s in ids.items()}


def test_split_is_stored_and_read_at_a_version(tmp_path):
    path = tmp_path / "ds"
    ds = Dataset.create(path, categories=["laptop", "safe"], split_seed=3)
    assert "splits" not in ds.attrs  # written with the first asset, not at creation
    laptops, safes = _procedural_ids("laptop", 0, range(16)), _procedural_ids("safe", 0, range(16))
    _add_assets(ds, {"laptop": laptops[:8], "safe": safes[:8]}, tmp_path)
    before = Dataset.open(path).attrs["splits"]
    assert before["rule"] == RULE and before["fractions"] == list(FRACTIONS) and before["seed"] == 3
    assert before["assigned"] == {"laptop": assign_splits({}, laptops[:8], 3), "safe": assign_splits({}, safes[:8], 3)}
    ds.tag("v1")
    v1_index = _index(path, "v1")
    _add_assets(ds, {"laptop": laptops[8:], "safe": safes[8:]}, tmp_path)
    _add_assets(ds, {"safe": ["safe-extra"]}, tmp_path, episodes=False)  # an asset without episodes
    validate(path)

    assert Dataset.open(path, at="v1").attrs["splits"] == before
    assert resolve_splits(_index(path, "v1")) == resolve_splits(v1_index) == _flat(before)
    latest = Dataset.open(path).attrs["splits"]
    assert {a: _flat(latest)[a] for a in _flat(before)} == _flat(before)  # nothing moved
    counts = {c: split_counts(ids) for c, ids in latest["assigned"].items()}
    assert counts["laptop"] == {"train": 12, "val": 2, "test": 2}
    assert sum(counts["safe"].values()) == 17
    index = _index(path)
    assert index.splits is not None and set(resolve_splits(index)) == set(laptops + safes)  # episodes' instances
    assert resolve_splits(index, fractions=FRACTIONS) == resolve_splits(index)
    with pytest.raises(ContactArtError, match="stores its split"):
        resolve_splits(index, fractions=(0.8, 0.1, 0.1))

    info = Dataset.open(path).info()
    assert info["split_rule"] == RULE and info["splits_per_category"] == counts
    res = CliRunner().invoke(info_cmd, [str(path), "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["splits_per_category"] == counts
    res = CliRunner().invoke(info_cmd, [str(path), "--at", "v1"])
    assert res.exit_code == 0 and "laptop: 6/1/1" in res.output, res.output


def test_split_file_overrides_the_stored_split(tmp_path):
    path = tmp_path / "ds"
    ids = _procedural_ids("laptop", 0, range(3))
    _add_assets(Dataset.create(path, categories=["laptop"]), {"laptop": ids}, tmp_path)
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps({"train": ids[:1], "test": ids[1:2]}))
    index = _index(path)
    assert resolve_splits(index, split_file=split_file) == {ids[0]: "train", ids[1]: "test", ids[2]: "-"}
    assert resolve_splits(index, split_file=split_file, fractions=(0.8, 0.1, 0.1))[ids[0]] == "train"
    assert resolve_splits(index) == assign_splits({}, ids, 0)


def _strip_splits(path: Path) -> None:
    """Make the store look written before splits were stored: no `splits` root attribute."""
    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(path)))
    session = repo.writable_session("main")
    root = zarr.open_group(session.store, mode="r+")
    attrs = root.attrs.asdict()
    del attrs["splits"]
    root.attrs.clear()
    root.attrs.update(attrs)
    session.commit("test: an old store")


def test_old_store_keeps_the_hash_split(tmp_path):
    path = tmp_path / "ds"
    ids = _procedural_ids("laptop", 0, range(6))
    ds = Dataset.create(path, categories=["laptop"], split_seed=5)
    _add_assets(ds, {"laptop": ids[:4]}, tmp_path)
    _strip_splits(path)
    # Appending to an old store keeps it unstored: assigning its instances now would move them.
    _add_assets(ds, {"laptop": ids[4:]}, tmp_path)
    assert "splits" not in Dataset.open(path).attrs
    validate(path)
    index = _index(path)
    assert index.splits is None
    assert resolve_splits(index) == {a: split_of(5, a) for a in ids}
    assert resolve_splits(index, fractions=(0.5, 0.0, 0.5)) == {a: split_of(5, a, (0.5, 0.0, 0.5)) for a in ids}
    info = Dataset.open(path).info()
    assert info["split_rule"] == "hash"
    assert info["splits_per_category"] == {"laptop": split_counts({a: split_of(5, a) for a in ids})}


def test_asset_without_category_is_refused(tmp_path):
    ds = Dataset.create(tmp_path / "ds", categories=["laptop"])
    with pytest.raises(StoreError, match="names no category"), ds.write("bad") as batch:
        batch.add_asset("laptop-0001", _asset_folder(tmp_path), {"id": "laptop-0001"})
    assert Dataset.open(tmp_path / "ds").asset_ids() == []


def test_two_processes_add_assets_concurrently(tmp_path):
    path = tmp_path / "ds"
    Dataset.create(path, categories=["laptop", "safe"])
    folder = _asset_folder(tmp_path)
    go = tmp_path / "go"
    # Each writer adds its own assets (and an episode of one) on the same parent snapshot; both rewrite the root
    # attribute `splits`, so a lost update would drop the other writer's assignments.
    script = textwrap.dedent(
        """
        import os, sys, time
        from contactart_data.store import Dataset
        from contactart_data.store.synthetic import synthetic_episode
        path, folder, go, *ids = sys.argv[1:]
        ds = Dataset.open(path)
        with ds.write(f"writer {ids[0]}") as batch:
            for a in ids:
                batch.add_asset(a, folder, {"id": a, "category": a.split("-")[0], "parts": []})
            attrs, arrays = synthetic_episode(0, ids[0].split("-")[0], n_frames=4)
            batch.add_episode(ids[0] + "-e000", {**attrs, "asset_id": ids[0]}, arrays)
            while not os.path.exists(go):  # both sessions are open on the same parent snapshot
                time.sleep(0.01)
        print(batch.snapshot_id)
        """
    )
    laptops, safes = _procedural_ids("laptop", 0, range(16)), _procedural_ids("safe", 0, range(4))
    groups = [laptops[:8] + safes[:2], laptops[8:] + safes[2:]]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-c", script, str(path), str(folder), str(go), *g],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for g in groups]
    time.sleep(3)
    go.touch()
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    ds = Dataset.open(path)
    assert ds.asset_ids() == sorted(laptops + safes)
    assigned = ds.attrs["splits"]["assigned"]
    assert set(assigned["laptop"]) == set(laptops) and set(assigned["safe"]) == set(safes)
    assert split_counts(assigned["laptop"]) == {"train": 12, "val": 2, "test": 2}
    # Whichever writer landed first keeps the assignment it made alone; the other's is appended to it.
    order = [v.message for v in reversed(ds.log()) if v.message.startswith("writer ")]
    first, second = sorted(groups, key=lambda g: order.index(f"writer {g[0]}"))
    expected = assign_splits(assign_splits({}, first[:8], 0), second[:8], 0)
    assert assigned["laptop"] == expected
    validate(path)
