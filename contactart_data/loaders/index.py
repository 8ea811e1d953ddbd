"""The sample index of a store at one snapshot, and the split by instance; built without touching icechunk in
the calling process (a spawn subprocess does the reading), so that forked DataLoader workers stay safe."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data.conventions.labelsets import (
    parse_set_name,
    pointcloud_set_name,
    stored_cloud_exact_within,
)
from contactart_data.conventions.slots import link_slot_table
from contactart_data.conventions.splits import (
    HASH_FRACTIONS,
    assign_by_category,
    check_fractions,
    hash_split,
    read_splits_attr,
)
from contactart_data.errors import ContactArtError

DEFAULT_FRACTIONS = HASH_FRACTIONS  # the hash split of stores written before splits were stored
# train, val or test for one instance of such a store; depends only on (seed, asset id) (conventions.splits).
split_of = hash_split


def icechunk_runtime_live() -> bool:
    """Whether this process has started icechunk's (tokio) runtime: forking it then hangs the child's icechunk."""
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:  # not Linux: assume the worst
        return "icechunk" in __import__("sys").modules
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/comm") as fh:
                if fh.read().startswith("tokio"):
                    return True
        except OSError:
            continue
    return False


def read_split_file(path: str | os.PathLike) -> dict[str, list[str]]:
    """An explicit split file: JSON {"train": [asset ids], "val": [...], "test": [...]}."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ContactArtError(f"cannot read split file {path}: {exc}") from None
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise ContactArtError(f"split file {path} must be a JSON object of lists of asset ids")
    seen: dict[str, str] = {}
    for name, ids in data.items():
        for a in ids:
            if a in seen:
                raise ContactArtError(f"split file {path}: asset {a!r} is in both {seen[a]!r} and {name!r}")
            seen[a] = name
    return {k: [str(a) for a in v] for k, v in data.items()}


JOINT_NONE, JOINT_REVOLUTE, JOINT_PRISMATIC = 0, 1, 2  # `joint_type` codes (continuous counts as revolute)


@dataclass
class LinkJoints:
    """Per link (`link_names` order): the joint that moves it, from the asset metadata, in the object's rest
    frame. Limits and state are relative to the joint's rest value, so state 0 is the rest (NOCS) pose."""

    kind: np.ndarray  # [L] int64: JOINT_NONE (fixed, or no part), JOINT_REVOLUTE, JOINT_PRISMATIC
    axis: np.ndarray  # [L, 3] unit axis, rest frame (zeros for JOINT_NONE)
    origin: np.ndarray  # [L, 3] a point on the axis, rest frame (m)
    limits: np.ndarray  # [L, 2] (lower, upper) - rest (rad or m); zeros when unlimited or JOINT_NONE
    rest: np.ndarray  # [L] the joint value at rest
    qpos_index: np.ndarray  # [L] int64: column of the joint in sim/qpos (`joint_names`), -1 for none
    parent: np.ndarray  # [L] int64: link index of the parent link, -1 for the object root (the world)


def link_joints(meta: dict, links: list[str], joint_names: list[str]) -> LinkJoints:
    """The `LinkJoints` of an episode's links from its asset metadata."""
    L = len(links)
    out = LinkJoints(np.zeros(L, np.int64), np.zeros((L, 3)), np.zeros((L, 3)), np.zeros((L, 2)), np.zeros(L),
                     np.full(L, -1, np.int64), np.full(L, -1, np.int64))
    parts = {p["link"]: p for p in meta["parts"]}
    for i, name in enumerate(links):
        joint = (parts.get(name) or {}).get("joint")
        if not joint:
            continue
        out.parent[i] = links.index(joint["parent"]) if joint.get("parent") in links else -1
        if joint["type"] not in ("revolute", "continuous", "prismatic"):
            continue
        out.kind[i] = JOINT_PRISMATIC if joint["type"] == "prismatic" else JOINT_REVOLUTE
        axis = np.asarray(joint["axis"], dtype=np.float64)
        out.axis[i] = axis / np.linalg.norm(axis)
        out.origin[i] = joint["origin"]
        out.rest[i] = float(joint.get("rest") or 0.0)
        if joint.get("limits"):
            out.limits[i] = np.asarray(joint["limits"], dtype=np.float64) - out.rest[i]
        out.qpos_index[i] = joint_names.index(joint["name"]) if joint["name"] in joint_names else -1
    return out


@dataclass
class EpisodeIndex:
    """What a loader needs of one episode, read once: ids, sizes, per-part statics, per-view camera."""

    episode_id: str
    category: str
    asset_id: str
    n_frames: int
    views: list[str]
    n_links: int
    n_joints: int
    box_center: np.ndarray  # [L, 3] rest frame
    box_extents: np.ndarray  # [L, 3]
    nocs_center: np.ndarray  # [L, 3]
    hand_shape: np.ndarray  # [10]
    link_slots: np.ndarray  # [L] int64: slot of each link (conventions.slots), -1 for a link that is no part
    joints: LinkJoints  # the joint that moves each link, in the rest frame
    intrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # view -> [3, 3]
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # view -> [4, 4]
    image_keys: dict[str, list[str]] = field(default_factory=dict)  # view -> arrays present
    # view -> the range (m) within which its label set's contact_dist is exact (conventions.labelsets)
    contact_exact: dict[str, float] = field(default_factory=dict)


@dataclass
class StoreIndex:
    """The episodes of a store at one snapshot that carry the requested label set."""

    path: str
    snapshot_id: str
    ref: str
    split_seed: int
    categories: list[str]
    episodes: list[EpisodeIndex]
    label_sets: dict[tuple[int, str], str]  # (episode index, view) -> label set name
    hand_model: dict | None = None  # identity of the store's hand model (`Dataset.hand_model`)
    # The stored split (root attribute `splits`) of every instance of `episodes`, None for a store without one.
    splits: dict[str, str] | None = None
    split_rule: tuple[str, tuple[float, float, float]] | None = None  # (rule, fractions) of `splits`


def set_name(depth: str, points: int, threshold: float, view: str) -> str:
    """The point-cloud label set of `view` (argument order for `functools.partial` over a dataset's settings)."""
    return pointcloud_set_name(view, depth, points, threshold)


def build_index(path: str, version: str | None, set_name_of: Any, need_labels: bool = True) -> StoreIndex:
    """Read the index in this process (opens icechunk here). `set_name_of(view)` names the label set to use."""
    from contactart_data.store import Dataset

    ds = Dataset.open(path, at=version)
    episodes: list[EpisodeIndex] = []
    sets: dict[tuple[int, str], str] = {}
    for eid in ds.episode_ids():
        ep = ds.episode(eid)
        a = ep.attrs
        views = ep.view_ids()
        present = set(ep.label_sets())
        if not views:
            raise ContactArtError(f"episode {eid} of {path} has no rendered views: run `contactart render {path}`")
        meta = ds.asset_meta(a["asset_id"])
        parts = {p["link"]: p for p in meta["parts"]}
        links = list(a["link_names"])
        L = len(links)
        bc, be, nc = np.zeros((L, 3)), np.zeros((L, 3)), np.zeros((L, 3))
        for i, name in enumerate(links):
            if name in parts:
                bc[i] = parts[name]["box"]["center"]
                be[i] = parts[name]["box"]["extents"]
                nc[i] = parts[name]["nocs"]["center"]
        shape = np.asarray(ep["sim/hand_shape"], dtype=np.float32)
        try:
            slots = link_slot_table(links, meta)
        except ContactArtError as exc:
            raise ContactArtError(f"episode {eid} of {path}: {exc}") from None
        e = EpisodeIndex(eid, a["category"], a["asset_id"], int(a["n_frames"]), views, L, len(a["joint_names"]),
                         bc, be, nc, shape, slots, link_joints(meta, links, list(a["joint_names"])))
        k = len(episodes)
        for v in views:
            va = ep.view_attrs(v)
            e.intrinsics[v] = np.asarray(va["intrinsics"], dtype=np.float64)
            e.extrinsics[v] = np.asarray(va["extrinsics"], dtype=np.float64)
            e.image_keys[v] = ep.view_arrays(v)
            name = set_name_of(v)
            if need_labels and name not in present:
                raise _missing_labels(path, eid, name)
            if name in present:
                e.contact_exact[v] = stored_cloud_exact_within(ep.label_attrs(name))
            sets[(k, v)] = name
        episodes.append(e)
    splits, rule = _stored_splits(ds.attrs.get("splits"), episodes)
    return StoreIndex(str(path), ds.snapshot_id, ds.ref, int(ds.attrs.get("split_seed", 0)), ds.categories,
                      episodes, sets, dict(ds.hand_model) if ds.hand_model else None, splits, rule)


def _stored_splits(
    attr: dict | None, episodes: list[EpisodeIndex]
) -> tuple[dict[str, str] | None, tuple[str, tuple[float, float, float]] | None]:
    """The stored assignment of the episodes' instances, flat. An instance it lacks (an asset added by an older
    contactart_data) gets the split the next asset-adding commit would store for it alone, by the same rule."""
    if attr is None:
        return None, None
    assigned, seed, fractions = read_splits_attr(attr)
    known = {a for ids in assigned.values() for a in ids}
    missing: dict[str, set[str]] = {}
    for e in episodes:
        if e.asset_id not in known:
            missing.setdefault(e.category, set()).add(e.asset_id)
    assigned = assign_by_category(assigned, missing, seed, fractions)
    return {a: s for ids in assigned.values() for a, s in ids.items()}, (str(attr["rule"]), fractions)


def resolve_splits(
    index: StoreIndex, split_file: str | os.PathLike | None = None,
    fractions: tuple[float, float, float] | None = None,
) -> dict[str, str]:
    """The split of every instance (asset id) of `index.episodes`, from the first that applies:

    - `split_file` (`read_split_file`): its split names; "-" for an instance it does not list;
    - the split stored with the dataset (root attribute `splits`, conventions.splits), read at the index's
      snapshot; `fractions`, if given, must be the stored ones (another split would move instances as the
      dataset grows: pass a split file instead);
    - a store without a stored split: today's hash `split_of(split_seed, id, fractions or DEFAULT_FRACTIONS)`."""
    ids = sorted({e.asset_id for e in index.episodes})
    if split_file is not None:
        named = {a: name for name, listed in read_split_file(split_file).items() for a in listed}
        return {a: named.get(a, "-") for a in ids}
    if index.splits is None or index.split_rule is None:
        f = DEFAULT_FRACTIONS if fractions is None else tuple(fractions)
        return {a: split_of(index.split_seed, a, f) for a in ids}  # type: ignore[arg-type]
    rule, stored = index.split_rule
    if fractions is not None and check_fractions(fractions) != stored:
        raise ContactArtError(
            f"{index.path} stores its split ({rule}, fractions {'/'.join(f'{f:g}' for f in stored)}); "
            f"split_fractions {tuple(fractions)} applies only to stores without one: pass a split file instead"
        )
    return {a: index.splits[a] for a in ids}


def _missing_labels(path: str, eid: str, name: str) -> ContactArtError:
    wanted = parse_set_name(name)
    return ContactArtError(
        f"episode {eid} of {path} has no point-cloud label set {name}: run `contactart label-contacts {path} "
        f"--points {wanted.points} --depth {wanted.depth} --threshold {wanted.threshold:g}`"
    )


def _child_main() -> None:
    """Entry of the index subprocess: pickled args on stdin, a pickled StoreIndex or ContactArtError on stdout."""
    import pickle
    import sys

    args = pickle.loads(sys.stdin.buffer.read())
    try:
        out: Any = build_index(*args)
    except ContactArtError as exc:  # errors travel back as values: one line for the user
        out = ContactArtError(str(exc))
    sys.stdout.buffer.write(pickle.dumps(out))
    sys.stdout.buffer.flush()
    # Leave without the interpreter's finalisation: icechunk's shared tokio runtime keeps worker threads alive,
    # and one that wakes while Py_Finalize tears the interpreter down aborts the process (SIGABRT, now and then
    # SIGBUS or SIGSEGV, with a complete result already written). Measured 2026-12-25 on the small test store:
    # 10 of ~200 children died so after returning (a `make test` failure, loader_bench's index); with this exit,
    # 0 of 200. Nothing is left to clean up here: the child only read, and its one output is flushed above.
    os._exit(0)


def build_index_safely(path: str, version: str | None, set_name_of: Any, need_labels: bool = True) -> StoreIndex:
    """`build_index` in a fresh Python subprocess unless this process already runs icechunk, so that forked
    workers stay safe. A plain subprocess, not multiprocessing's spawn, so scripts need no __main__ guard."""
    import pickle
    import subprocess
    import sys

    args = (str(path), version, set_name_of, need_labels)
    if icechunk_runtime_live() or os.environ.get("CONTACTART_INDEX_INPROCESS") == "1":
        return build_index(*args)
    proc = subprocess.run([sys.executable, "-c", "from contactart_data.loaders.index import _child_main; _child_main()"],
                          input=pickle.dumps(args), capture_output=True, check=False)
    if proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip().splitlines()
        if proc.returncode < 0:
            import signal

            why = f"its process died of {signal.Signals(-proc.returncode).name}"
        else:
            why = f"exit code {proc.returncode}"
        raise ContactArtError(f"reading the index of {path} failed: {tail[-1] if tail else why}")
    out = pickle.loads(proc.stdout)
    if isinstance(out, ContactArtError):
        raise out
    return out
