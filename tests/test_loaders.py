"""Torch loaders against a real small store (record -> render -> label): shapes, round trips, splits, versions,
determinism across worker counts and start methods, transforms and errors."""

from __future__ import annotations

import gc
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from store_fixtures import set_stored_hand_model

from contactart_data import ContactArtError, FrameDataset, PointCloudDataset, SequenceDataset
from contactart_data.conventions.nocs import box_corners, points_to_nocs
from contactart_data.label import LabelOptions, label_contacts
from contactart_data.loaders import Compose, Dropout, Jitter, RotateUp, collate
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.render.stage import RenderOptions, render_dataset
from contactart_data.store import Dataset

POINTS = 512
REPO = Path(__file__).resolve().parents[1]
OPTS = RenderOptions(views=1, width=160, height=120, stereo_width=424)


@pytest.fixture(scope="module")
def store(tmp_path_factory, renderer):
    """laptop x 2 + drawer x 2 instances tagged v1, then one more laptop instance appended (about 1 minute)."""
    path = tmp_path_factory.mktemp("loaders") / "ds"
    for category in ("laptop", "drawer"):
        record_dataset(path, category, RecordOptions(episodes_per_instance=1, fps=5.0), instances=[0, 1], progress=False)
    render_dataset(path, OPTS, progress=False)
    label_contacts(path, LabelOptions(points=POINTS, depth="both"), progress=False)
    Dataset.open(path).tag("v1")
    record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, fps=5.0), instances=[2], progress=False)
    render_dataset(path, OPTS, progress=False)
    label_contacts(path, LabelOptions(points=POINTS, depth="both"), progress=False)
    return path


def _pc(store, **kw):
    kw.setdefault("points", POINTS)
    kw.setdefault("split", "all")
    return PointCloudDataset(store, **kw)


# Documented keys (docs/loaders.md): shape with P, J, N symbolic, and dtype.
PC_KEYS = {
    "points": (("N", 3), torch.float32), "seg": (("N",), torch.int64), "nocs": (("N", 3), torch.float32),
    "contact": (("N",), torch.bool), "contact_dist": (("N",), torch.float32), "contact_exact": ((), torch.float32), "pixel": (("N",), torch.int64),
    "n_valid": ((), torch.int64),
    "part_rot": (("P", 3, 3), torch.float32), "part_rot6d": (("P", 6), torch.float32),
    "part_trans": (("P", 3), torch.float32), "part_scale": (("P",), torch.float32),
    "part_extents": (("P", 3), torch.float32), "box_center": (("P", 3), torch.float32),
    "nocs_center": (("P", 3), torch.float32), "boxes": (("P", 8, 3), torch.float32),
    "slot_valid": (("P",), torch.bool), "qpos": (("J",), torch.float32), "joint_valid": (("J",), torch.bool),
    "seg_slot": (("N",), torch.int64), "slot_visible": (("P",), torch.bool),
    "part_nocs_scale": (("P",), torch.float32), "part_nocs_trans": (("P", 3), torch.float32),
    "part_center": (("P", 3), torch.float32), "nocs_box": (("P", 8, 3), torch.float32),
    "joint_type": (("P",), torch.int64), "joint_axis": (("P", 3), torch.float32),
    "joint_pivot": (("P", 3), torch.float32), "joint_state": (("P",), torch.float32),
    "joint_limits": (("P", 2), torch.float32), "crop": ((4,), torch.int64),
    "hand_pose": ((48,), torch.float32), "hand_shape": ((10,), torch.float32), "hand_trans": ((3,), torch.float32),
    "hand_joints": ((21, 3), torch.float32), "intrinsics": ((3, 3), torch.float32),
    "extrinsics": ((4, 4), torch.float32), "up": ((3,), torch.float32), "category": ((), torch.int64),
    "frame": ((), torch.int64), "view": ((), torch.int64), "index": ((), torch.int64),
}
STR_KEYS = ("category_name", "instance_id", "episode_id")


def _check_shapes(s, P, J, N=POINTS, prefix=()):
    assert set(s) == set(PC_KEYS) | set(STR_KEYS), sorted(set(s) ^ (set(PC_KEYS) | set(STR_KEYS)))
    dims = {"N": N, "P": P, "J": J}
    for key, (shape, dtype) in PC_KEYS.items():
        want = (*prefix, *(dims.get(d, d) for d in shape))
        assert tuple(s[key].shape) == want, (key, tuple(s[key].shape), want)
        assert s[key].dtype == dtype, (key, s[key].dtype)


def test_import_is_cheap():
    code = "import sys, contactart_data; assert not {'torch', 'icechunk', 'sapien'} & set(sys.modules), sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_shapes_dtypes_and_padding(store):
    ds = _pc(store)
    assert set(ds.max_parts) == {"drawer", "laptop"}
    by_cat = {}
    for i in range(len(ds)):
        by_cat.setdefault(ds.index.episodes[ds.samples[i][0]].category, i)
    for cat, i in by_cat.items():
        s = ds[i]
        _check_shapes(s, ds.max_parts[cat], ds.max_joints[cat])
        assert s["category_name"] == cat and ds.categories[int(s["category"])] == cat
        assert s["episode_id"].startswith(s["instance_id"])
        assert s["slot_valid"].any()
    # A mixed batch pads P and J to the batch maximum, with slot_valid / joint_valid False in the padding.
    batch = collate([ds[i] for i in by_cat.values()])
    P, J = max(ds.max_parts.values()), max(ds.max_joints.values())
    _check_shapes(batch, P, J, prefix=(len(by_cat),))
    small = min(by_cat, key=lambda c: ds.max_parts[c])
    row = list(by_cat).index(small)
    if ds.max_parts[small] < P:
        assert not batch["slot_valid"][row, ds.max_parts[small]:].any()
        assert (batch["part_rot"][row, ds.max_parts[small]:] == 0).all()


def test_boxes_round_trip(store):
    ds = _pc(store)
    checked = 0
    for i in range(0, len(ds), 3):
        s = ds[i]
        valid = s["slot_valid"]
        canon = box_corners(s["box_center"].double(), s["part_extents"].double())  # [P, 8, 3]
        boxes = canon @ s["part_rot"].double().transpose(-1, -2) + s["part_trans"].double()[:, None]
        assert torch.allclose(boxes[valid], s["boxes"][valid].double(), atol=1e-5)
        assert torch.allclose(s["part_rot6d"], torch.cat([s["part_rot"][..., 0], s["part_rot"][..., 1]], -1))
        checked += int(valid.sum())
    assert checked > 20


def _nocs_errors(s):
    """|NOCS recomputed from the points and GT - stored NOCS| x scale, in metres, over object points."""
    errs = []
    for k in np.flatnonzero(s["slot_valid"].numpy()):
        mask = (s["seg_slot"] == 2 + int(k)).numpy()
        if not mask.any():
            continue
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = s["part_rot"][k].double().numpy(), s["part_trans"][k].double().numpy()
        scale = float(s["part_scale"][k])
        got = points_to_nocs(s["points"].numpy()[mask].astype(np.float64), s["nocs_center"][k].double().numpy(),
                             np.float64(scale), pose=pose)
        errs.append(np.linalg.norm(got - s["nocs"].numpy()[mask], axis=1) * scale)
    return np.concatenate(errs) if errs else np.zeros(0)


def test_nocs_round_trip_clean_and_stereo(store):
    clean = _pc(store, depth="clean")
    errs = np.concatenate([_nocs_errors(clean[i]) for i in range(0, len(clean), 4)])
    assert len(errs) > 1000 and errs.max() < 1e-3, errs.max()  # clean depth: 1 mm
    stereo = _pc(store, depth="stereo")
    serrs = np.concatenate([_nocs_errors(stereo[i]) for i in range(0, len(stereo), 4)])
    # Stereo points carry the sensor's depth error along the ray; labels stay those of the clean geometry.
    assert np.median(serrs) < 0.01, np.median(serrs)


def test_splits_disjoint_and_stable_after_append(store):
    # The split is stored with the dataset (conventions.splits): laptop 0, 1 and drawer 0, 1 at v1 take
    # train/val each (the rule's first two), and the appended laptop 2 goes to train.
    def splits(**kw):
        return {sp: set(_pc(store, split=sp, **kw).instances) for sp in ("train", "val", "test")}

    old, latest = splits(version="v1"), splits()
    everything = set(_pc(store, version="v1").instances)
    assert old["train"] and old["val"] and not old["train"] & old["val"] and not old["test"]
    assert old["train"] | old["val"] == everything and len(set(_pc(store).instances)) == len(everything) + 1
    for sp in old:
        assert old[sp] <= latest[sp]  # appending an instance moves no old one
    stored = Dataset.open(store).attrs["splits"]["assigned"]
    assert {a: sp for sp, ids in latest.items() for a in ids} == {a: sp for c in stored.values() for a, sp in c.items()}
    # Every loader agrees: frames and sequences split the same way.
    assert set(FrameDataset(store, split="val", points=POINTS).instances) == latest["val"]
    assert set(SequenceDataset(store, split="train", points=POINTS).instances) == latest["train"]
    with pytest.raises(ContactArtError, match="stores its split"):
        _pc(store, split_fractions=(0.5, 0.0, 0.5))


def test_split_file_overrides(store, tmp_path):
    ids = sorted(_pc(store).instances)
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps({"train": ids[:1], "test": ids[1:]}))
    assert _pc(store, split="train", split_file=split_file).instances == ids[:1]
    assert _pc(store, split="test", split_file=split_file).instances == ids[1:]
    assert _pc(store, split="test", split_file=split_file).split_of[ids[0]] == "train"
    split_file.write_text(json.dumps({"train": ids[:2], "test": ids[1:]}))
    with pytest.raises(ContactArtError, match="both"):
        _pc(store, split="train", split_file=split_file)


def test_version_reads_exactly_the_tag(store):
    old, new = _pc(store, version="v1"), _pc(store)
    assert old.snapshot_id == Dataset.open(store, at="v1").snapshot_id != new.snapshot_id
    assert len(old) == sum(Dataset.open(store, at="v1").episode(e).attrs["n_frames"]
                           for e in Dataset.open(store, at="v1").episode_ids())
    assert len(new) > len(old)
    key = {(e.episode_id, v, t): (k, v, t) for k, e in enumerate(new.index.episodes) for v in e.views
           for t in range(e.n_frames)}
    pos = {tuple(r): i for i, r in enumerate(new.samples.tolist())}
    for i in range(0, len(old), 7):
        a = old[i]
        j = pos[(key[(a["episode_id"], str(int(a["view"])), int(a["frame"]))][0], int(a["view"]), int(a["frame"]))]
        b = new[j]
        for k, v in a.items():
            if k != "index":
                assert (torch.equal(v, b[k]) if isinstance(v, torch.Tensor) else v == b[k]), k


def _augmented(store, **kw):
    return _pc(store, transform=Compose([RotateUp(), Jitter(), Dropout()]), seed=3, **kw)


def _drain(loader):
    return [b for b in loader]


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]) if isinstance(x[k], torch.Tensor) else x[k] == y[k], k


def test_determinism_across_workers_and_start_methods(store, tmp_path):
    ds = _augmented(store)
    kw = {"batch_size": 8, "shuffle": True}

    def run(**more):
        return _drain(ds.dataloader(generator=torch.Generator().manual_seed(0), **kw, **more))

    ref = run(num_workers=0)
    assert ds.dataloader(num_workers=2).multiprocessing_context.get_start_method() == "forkserver"  # this process ran icechunk
    _same(ref, run(num_workers=1, multiprocessing_context="spawn"))
    _same(ref, run(num_workers=2))  # the dataset's default: forkserver here
    # fork: from a process that has not used icechunk (the dataset reads its index in a spawn subprocess).
    out = tmp_path / "fork.pt"
    code = textwrap.dedent(f"""
        import torch
        from contactart_data.loaders import Compose, Dropout, Jitter, PointCloudDataset, RotateUp
        ds = PointCloudDataset({str(store)!r}, split="all", points={POINTS}, seed=3,
                               transform=Compose([RotateUp(), Jitter(), Dropout()]))
        loader = ds.dataloader(num_workers=2, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0))
        assert loader.multiprocessing_context.get_start_method() == "fork"
        torch.save([b for b in loader], {str(out)!r})
    """)
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, cwd=REPO)
    _same(ref, torch.load(out, weights_only=False))


def test_fork_after_icechunk_fails_clearly_instead_of_hanging(store, monkeypatch):
    import contactart_data.loaders.datasets as datasets

    monkeypatch.setattr(datasets, "OPEN_TIMEOUT_S", 3.0)
    ds = _pc(store)
    ds[0]  # this process now runs icechunk
    ds._cache.clear()  # decoded sets (plain numpy) are inherited by a fork: drop them so the worker opens the store
    loader = torch.utils.data.DataLoader(ds, num_workers=1, multiprocessing_context="fork", timeout=60)
    with pytest.raises(Exception, match="forked DataLoader worker"):
        next(iter(loader))


def test_transforms_seeded_and_consistent(store):
    plain, rot = _pc(store, depth="clean"), _pc(store, depth="clean", transform=RotateUp(), seed=1)
    i = len(plain) // 2
    a, b = plain[i], rot[i]
    assert not torch.allclose(a["points"], b["points"])
    _same([b], [rot[i]])  # seeded by (seed, epoch, index)
    # Points and GT move together: the NOCS round trip and the box round trip still hold.
    assert _nocs_errors(b).max() < 1e-3
    valid = b["slot_valid"]
    canon = box_corners(b["box_center"].double(), b["part_extents"].double())
    boxes = canon @ b["part_rot"].double().transpose(-1, -2) + b["part_trans"].double()[:, None]
    assert torch.allclose(boxes[valid], b["boxes"][valid].double(), atol=1e-5)
    # The hand: MANO on the rotated parameters lands where the rotated keypoints are.
    from contactart_data.hand import HandLayer

    layer = HandLayer(dtype=torch.float64)
    def err(s):
        out = layer(s["hand_pose"][None].double(), s["hand_shape"][None].double(), s["hand_trans"][None].double())
        return float((out.keypoints[0] - s["hand_joints"].double()).norm(dim=-1).max())
    print(f"MANO in the camera frame vs hand_joints: {err(a):.3g} m plain, {err(b):.3g} m rotated")
    # Measured 2026-12-15: 7e-8 m plain, 1.0e-7 m rotated (float32 rounding of the stored values); allowed ~3x.
    assert err(a) < 2.5e-7 and err(b) < 3e-7, (err(a), err(b))
    # Jitter and dropout keep shapes; dropout repeats kept points with their labels.
    d = _pc(store, transform=Compose([Jitter(), Dropout(0.5)]), seed=2)[i]
    _check_shapes(d, *_shape_pj(plain, i))


def test_rotate_up_refuses_another_hand_model(store, tmp_path, monkeypatch):
    """RotateUp poses the hand's rest wrist with the dataset's own hand model: a MANO dataset on a machine without
    the MANO files, or a foreign model, is a one-line error naming the hashes (not stand-in wrists)."""
    from contactart_data.errors import HandModelError
    from contactart_data.hand import MANO_DIR_ENV, hand_model_identity, standin_hand_model

    monkeypatch.delenv(MANO_DIR_ENV, raising=False)
    have = hand_model_identity(standin_hand_model())["sha256"]
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    for identity, expected in [({"name": "mano", "side": "right", "sha256": "a" * 64}, ["no MANO folder", "a" * 64]),
                               ({"name": "standin", "side": "right", "sha256": "b" * 64}, ["b" * 64, have])]:
        set_stored_hand_model(copy, identity)
        assert _pc(copy, depth="clean")[0]["points"].shape == (POINTS, 3)  # no hand posing: still readable
        with pytest.raises(HandModelError) as err:
            _pc(copy, depth="clean", transform=RotateUp())[0]
        assert "\n" not in str(err.value) and all(t in str(err.value) for t in expected), str(err.value)


def _shape_pj(ds, i):
    cat = ds.index.episodes[ds.samples[i][0]].category
    return ds.max_parts[cat], ds.max_joints[cat]


def test_frame_and_sequence_datasets(store):
    fr = FrameDataset(store, split="all", points=POINTS)
    s = fr[0]
    h, w = OPTS.height, OPTS.width
    assert s["rgb"].shape == (h, w, 3) and s["rgb"].dtype == torch.uint8
    assert s["depth"].shape == (h, w) and s["depth"].dtype == torch.float32
    assert s["stereo_depth"].shape == (h, w) and s["segmentation"].dtype == torch.int64
    assert s["part_rot"].shape[0] == fr.max_parts[s["category_name"]] and "points" not in s
    seq = SequenceDataset(store, split="all", points=POINTS, window=(-2, 0, 2))
    assert len(seq) == len(fr)
    first = seq[0]  # frame 0: the -2 step is clamped and masked
    assert first["window_valid"].tolist() == [False, True, True]
    assert first["window_frames"].tolist() == [0, 0, 2]
    assert first["points"].shape == (3, POINTS, 3)
    one = _pc(store)
    assert torch.equal(first["points"][2], one[2]["points"]) and torch.equal(first["points"][0], one[0]["points"])
    batch = collate([seq[0], seq[len(seq) - 1]])
    assert batch["slot_valid"].shape[:2] == (2, 3)
    imgs = SequenceDataset(store, split="all", points=POINTS, window=(0, 1), keys=("rgb", "qpos"))
    assert set(imgs[0]) >= {"rgb", "qpos", "window_valid"} and imgs[0]["rgb"].shape == (2, h, w, 3)


def test_errors(store):
    with pytest.raises(ContactArtError, match=r"contactart label-contacts .* --points 1024 --depth stereo"):
        PointCloudDataset(store)
    with pytest.raises(ContactArtError, match="unknown category 'chair'"):
        _pc(store, categories=["chair"])
    with pytest.raises(ContactArtError, match="no episodes of category 'safe'"):
        _pc(store, categories=["safe"])
    with pytest.raises(ContactArtError, match="unknown version 'v9'"):
        _pc(store, version="v9")
    with pytest.raises(ContactArtError, match="unknown split"):
        _pc(store, split="dev")


def test_errors_from_the_index_subprocess(store):
    # A clean process reads the index in a subprocess; its errors still arrive as one-line ContactArtErrors.
    code = textwrap.dedent(f"""
        from contactart_data import ContactArtError, PointCloudDataset
        from contactart_data.loaders.index import icechunk_runtime_live
        for kw in ({{}}, {{"points": {POINTS}, "version": "nope"}}):
            try:
                PointCloudDataset({str(store)!r}, **kw)
            except ContactArtError as exc:
                print(exc)
        assert not icechunk_runtime_live()
    """)
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, timeout=120).stdout
    lines = out.strip().splitlines()
    assert len(lines) == 2 and "contactart label-contacts" in lines[0] and "unknown version 'nope'" in lines[1], out


def test_index_subprocess_skips_the_interpreters_finalisation(store):
    # The index child used to die now and then after writing its whole result: SIGABRT (at times SIGBUS or
    # SIGSEGV) from icechunk's tokio threads while Py_Finalize tore the interpreter down (2-5% of children on a
    # small store, 2026-12-25; one `make test` failure, in loader_bench). Too rare to catch by repetition in
    # seconds, so this checks the cure: the child leaves by os._exit once its result is flushed, so nothing of
    # the finalisation runs (an atexit hook of its own never fires) and the result is still whole.
    import pickle
    from functools import partial

    from contactart_data.loaders.index import set_name

    args = (str(store), None, partial(set_name, "stereo", POINTS, 0.005), True)
    code = ("import atexit, sys; atexit.register(lambda: sys.stderr.write('finalised')); "
            "from contactart_data.loaders.index import _child_main; _child_main()")
    proc = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(args), capture_output=True, timeout=120)
    assert proc.returncode == 0 and b"finalised" not in proc.stderr, (proc.returncode, proc.stderr[-500:])
    index = pickle.loads(proc.stdout)
    assert len(index.episodes) == len(PointCloudDataset(store, split="all", points=POINTS).index.episodes) > 0


def test_sequence_dataset_applies_its_transform_to_the_whole_window(store):
    window = (-2, 0, 2)
    plain = SequenceDataset(store, split="all", points=POINTS, window=window)
    turned = SequenceDataset(store, split="all", points=POINTS, window=window, transform=RotateUp(), seed=1)
    i = len(plain) // 2
    a, b = plain[i], turned[i]
    assert not torch.allclose(a["points"], b["points"])
    # One rigid motion for every step: the same rotation, about the anchor frame's centroid.
    R = b["part_rot"][1, 0].double() @ a["part_rot"][1, 0].double().T
    c = a["points"][1].double().mean(0)
    for step in range(len(window)):
        assert torch.allclose(b["part_rot"][step, 0].double(), R @ a["part_rot"][step, 0].double(), atol=1e-5)
        moved = (a["points"][step].double() - c) @ R.T + c
        assert (moved - b["points"][step].double()).norm(dim=-1).max() < 1e-5
        assert torch.allclose(b["part_rot6d"][step], torch.cat([b["part_rot"][step][..., 0],
                                                                 b["part_rot"][step][..., 1]], -1))


def test_crop_box_is_returned(store):
    ds = _pc(store)
    k, v, t = (int(x) for x in ds.samples[3])
    ep = Dataset.open(store).episode(ds.index.episodes[k].episode_id)
    stored = ep[f"labels/{ds.index.label_sets[(k, str(v))]}/crop"][t]
    s = ds[3]
    assert s["crop"].tolist() == stored.tolist()
    x0, y0, x1, y1 = s["crop"].tolist()
    assert 0 <= x0 < x1 <= OPTS.width and 0 <= y0 < y1 <= OPTS.height
    # every point's pixel lies inside the crop
    u, w = s["pixel"][: int(s["n_valid"])] % OPTS.width, s["pixel"][: int(s["n_valid"])] // OPTS.width
    assert ((u >= x0) & (u < x1) & (w >= y0) & (w < y1)).all()


def _batches(ds, order, size=7):
    return [collate(ds.__getitems__(order[i:i + size])) for i in range(0, len(order), size)]


def test_batched_assembly_equals_per_sample(store):
    """`__getitems__` (what the DataLoader calls) builds a batch from its sets' rows: the same keys, dtypes and
    values as collating sample by sample, also for batches that mix laptops (P 2, J 1) and drawers (more
    slots and joints), through a custom collate_fn, and through 2 workers."""
    ds = _pc(store, depth="stereo")
    order = np.random.default_rng(0).permutation(len(ds)).tolist()
    mixed = 0
    for i in range(0, len(order), 7):
        ids = order[i:i + 7]
        fast, slow = collate(ds.__getitems__(ids)), collate([ds[j] for j in ids])
        assert list(fast) == list(slow)
        _same([fast], [slow])
        for k, v in fast.items():
            if isinstance(v, torch.Tensor):
                assert v.dtype == slow[k].dtype and v.is_contiguous(), k
        mixed += len(set(fast["category_name"])) > 1
    assert mixed >= 3, "the shuffled batches should mix categories"
    custom = torch.utils.data.default_collate(ds.__getitems__(order[:5]))  # still reads as a list of samples
    assert torch.equal(custom["part_rot"], collate([ds[j] for j in order[:5]])["part_rot"])
    zero = _drain(ds.dataloader(batch_size=7, sampler=order, num_workers=0))  # a list is a sampler
    two = _drain(ds.dataloader(batch_size=7, sampler=order, num_workers=2))
    _same(zero, two)
    assert all(isinstance(b, dict) for b in two)


def test_read_arrays_equals_zarr(store):
    """The store's one-request read of many arrays: equal values, dtypes and shapes to reading each through
    zarr, writable, for single-chunk label arrays and (through zarr) sharded images; one-line errors."""
    from contactart_data.errors import MissingArrayError

    ds = Dataset.open(store)
    ep = ds.episode(ds.episode_ids()[0])
    names = [f"labels/{s}/{a}" for s in ep.label_sets() for a in ep.label_arrays(s)]
    names += [f"views/0/{a}" for a in ep.view_arrays("0")] + ["sim/qpos"]
    got = ep.read_arrays(names)
    assert list(got) == names
    for n in names:
        want = ep[n]
        assert got[n].dtype == want.dtype and got[n].shape == want.shape and np.array_equal(got[n], want), n
        assert got[n].flags.writeable, n
    with pytest.raises(MissingArrayError, match="no array labels/nope"):
        ep.read_arrays([names[0], "labels/nope/points"])


def test_set_cache_serves_the_same_samples(store, tmp_path, monkeypatch):
    """`cache_dir`: the first pass writes one file per label set (its sample rows); a new dataset then reads
    every sample from those files without opening the store, with identical values; a damaged or truncated
    file is a miss (re-read from the store and rewritten), never wrong values; a change to the code that builds
    the rows is a miss too (new files), never old rows."""
    from contactart_data.loaders import datasets, setcache

    cache = tmp_path / "cache"
    plain = _pc(store, depth="stereo")
    order = list(range(len(plain)))
    ref = _batches(plain, order)
    _same(ref, _batches(_pc(store, depth="stereo", cache_dir=cache), order))
    files = sorted(cache.rglob("*.caset"))
    sets = {(int(k), int(v)) for k, v, _ in plain.samples}
    assert len(files) == len(sets) and all(f.parent.parent.name == plain.snapshot_id for f in files)
    again = _pc(store, depth="stereo", cache_dir=cache)
    _same(ref, _batches(again, order))
    assert again._ds is None  # every set came from the cache
    monkeypatch.setattr(datasets, "_rows_code_hash", lambda: "changed")
    other = _pc(store, depth="stereo", cache_dir=cache)
    _same(ref, _batches(other, order))
    assert other._ds is not None and len(list(cache.rglob("*.caset"))) == 2 * len(sets)
    monkeypatch.undo()
    assert not again._cache[next(iter(again._cache))].flags.writeable  # rows view the file's mapping
    del again, other  # (never edit a file in place under a live mapping: docs/loaders.md)
    flipped, cut = files[0], files[1]
    data = bytearray(flipped.read_bytes())
    data[-100] ^= 0xFF
    flipped.write_bytes(bytes(data))
    cut.write_bytes(cut.read_bytes()[:-8])
    names = ("rows",)
    assert setcache.read_set(flipped, names) is None and setcache.read_set(cut, names) is None
    (cache / "empty.caset").touch()
    assert setcache.read_set(cache / "empty.caset", names) is None
    third = _pc(store, depth="stereo", cache_dir=cache)
    _same(ref, _batches(third, order))
    assert third._ds is not None  # the two damaged sets were read from the store ...
    assert setcache.read_set(flipped, names) is not None and setcache.read_set(cut, names) is not None  # ... and rewritten


def test_worker_batches_reuse_shared_memory_slots(store):
    """With workers, a batch crosses as a shared-memory slot that the main process hands back: the batches
    equal those of 0 workers, a pass of many batches uses a few slots per worker (reused, not one per batch),
    nothing is left in /dev/shm afterwards, and a batch dropped unread still frees its slot."""
    from contactart_data.loaders import shm

    if not shm.available():
        pytest.skip("no writable /dev/shm on this machine")
    ds = _pc(store, depth="stereo")
    order = np.random.default_rng(1).permutation(len(ds)).tolist()
    zero = _drain(ds.dataloader(batch_size=4, sampler=order, num_workers=0))
    before = set(shm._attached)
    loader = ds.dataloader(batch_size=4, sampler=order, num_workers=2, persistent_workers=True)
    two = _drain(loader)
    _same(zero, two)
    used = set(shm._attached) - before
    # In flight at once, per worker: its prefetch_factor (2) batches and the one being copied out.
    assert len(zero) >= 20 and 2 <= len(used) <= 2 * 3, (len(zero), len(used))
    assert all(s.header[0] == shm.FREE for n, s in shm._attached.items() if n in used)  # all handed back
    it = iter(loader)  # a second pass on the same workers
    _same(zero[:1], [next(it)])
    del it  # the loader's next pass drops the batches in flight unread ...
    _same(zero, _drain(loader))  # ... and their slots came back
    used = set(shm._attached) - before
    assert len(used) <= 2 * 3 and all(shm._attached[n].header[0] == shm.FREE for n in used)
    del loader
    pids = {shm._attached[n].pid for n in used}
    assert not [f for f in os.listdir(shm.SHM_DIR) if any(f.startswith(f"contactart-shm-{p}-") for p in pids)]


def test_shared_memory_slot_protocol(monkeypatch):
    """The slot protocol of loaders/shm.py in one process: a taken slot is attached by its ref and unlinked
    then; released, it is taken again (the same segment, the next generation); a stale ref is refused; a full
    pool, or a full /dev/shm, returns None (the caller sends a fresh buffer)."""
    from contactart_data.loaders import shm

    if not shm.available():
        pytest.skip("no writable /dev/shm on this machine")
    monkeypatch.setattr(shm, "_own", [])
    ref, view = shm.take(1000)
    view[:] = np.arange(1000) % 251
    got = shm.attach(ref)
    assert np.array_equal(got, np.arange(1000) % 251) and not os.path.exists(os.path.join(shm.SHM_DIR, ref.name))
    shm.release(ref)
    ref2, _ = shm.take(900)
    assert ref2.name == ref.name and ref2.generation == ref.generation + 1
    with pytest.raises(RuntimeError, match="reused before its batch was read"):
        shm.attach(ref)
    shm.attach(ref2)
    refs = [shm.take(10)[0] for _ in range(shm.MAX_SLOTS - 1)]  # ref2 is still taken: the pool is now full
    assert len({r.name for r in refs} | {ref2.name}) == shm.MAX_SLOTS and shm.take(10) is None
    for r in refs:
        shm.attach(r)
        shm.release(r)
    shm.release(ref2)
    assert shm.take(10) is not None
    # a lease: the slot stays taken while any view of the leased payload (or a tensor on it) lives
    ref3, view = shm.take(64)
    view[:] = 7
    leased = shm.lease(ref3)
    seg = shm._attached[ref3.name]
    tensor = torch.from_numpy(leased[8:40].view(np.float32).reshape(2, 4))
    del leased, view
    gc.collect()
    assert seg.header[0] == shm.TAKEN and float(tensor[0, 0]) == np.frombuffer(bytes([7] * 4), np.float32)[0]
    del tensor
    gc.collect()
    assert seg.header[0] == shm.FREE
    for s in shm._own:
        shm._attached.pop(s.name, None)
    # a full tmpfs: the slot's pages cannot be reserved, so no slot (never a SIGBUS on a later write)
    monkeypatch.setattr(shm, "_own", [])

    def full(fd, offset, size):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    assert shm.take(10) is None and not [f for f in os.listdir(shm.SHM_DIR) if f.startswith(f"contactart-shm-{os.getpid()}-")]
