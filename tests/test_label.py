"""Object-level contact labels: exact distances, determinism, agreement with PhysX contacts, the stage."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from contactart_data.conventions.labelsets import object_set_name
from contactart_data.errors import ContactArtError
from contactart_data.hand import HandLayer, load_hand_model
from contactart_data.label import LabelOptions, label_contacts, point_mesh_distance
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.store import Dataset, validate

THRESHOLD = 0.005


@pytest.fixture(scope="module")
def hand():
    model = load_hand_model()
    with torch.no_grad():
        pose = torch.zeros(1, 48)
        pose[0, 3:] = 0.3 * torch.rand(45, generator=torch.Generator().manual_seed(0))
        verts = HandLayer(model)(pose, torch.zeros(1, 10)).vertices[0].double().numpy()
    return verts, np.asarray(model.f)


def test_distances_match_trimesh(hand):
    verts, faces = hand
    rng = np.random.default_rng(0)
    centre = verts.mean(axis=0)
    points = centre + rng.normal(scale=0.03, size=(400, 3))
    ours, exact = point_mesh_distance(points, verts, faces, exact_within=0.03)
    _, ref, _ = trimesh.proximity.closest_point(trimesh.Trimesh(verts, faces, process=False), points)
    assert exact.mean() > 0.5 and (ref[~exact] > 0.03).all()
    assert np.abs(ours[exact] - ref[exact]).max() < 1e-5
    # Beyond the exact range the value is a lower bound that still rules out contact.
    assert (ours[~exact] <= ref[~exact] + 1e-9).all() and (ours[~exact] >= 0.03).all()


def test_pruned_candidates_give_the_exhaustive_minimum_bit_for_bit(hand):
    """The exact pass drops faces that cannot hold the minimum (issue 20): every exact distance must be, to the
    bit, the minimum over all faces of the same point-to-triangle computation."""
    from contactart_data.contact.distance import _min_over_faces

    verts, faces = hand
    rng = np.random.default_rng(1)
    points = verts[rng.integers(len(verts), size=300)] + rng.normal(scale=0.006, size=(300, 3))
    ours, exact = point_mesh_distance(points, verts, faces, exact_within=0.01)
    assert exact.sum() > 250
    everything = np.tile(np.arange(len(faces)), (int(exact.sum()), 1))
    full = _min_over_faces(points[exact], verts, np.asarray(faces, dtype=np.int64), everything)
    assert ours[exact].tobytes() == full.tobytes()


def test_backproject_pixels_is_backproject_at_those_pixels():
    from contactart_data.conventions.camera import backproject, backproject_pixels, intrinsics_matrix

    rng = np.random.default_rng(2)
    depth = rng.uniform(0.3, 2.0, size=(48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    K = intrinsics_matrix(71.3, 70.9, 31.7, 24.2)
    v, u = rng.integers(48, size=500), rng.integers(64, size=500)
    ours = backproject_pixels(depth, v, u, K)
    assert ours.dtype == np.float64 and ours.tobytes() == backproject(depth, K)[v, u].tobytes()


@pytest.mark.parametrize("offset, expected", [(THRESHOLD - 2e-4, True), (THRESHOLD + 2e-4, False)])
def test_flat_part_at_known_offset(hand, offset, expected):
    verts, faces = hand
    lowest = verts[np.argmin(verts[:, 2])]
    # A flat part: a grid of samples in a plane `offset` below the hand's lowest vertex.
    xs, ys = np.meshgrid(np.linspace(-0.02, 0.02, 41), np.linspace(-0.02, 0.02, 41))
    plane = np.stack([lowest[0] + xs.ravel(), lowest[1] + ys.ravel(), np.full(xs.size, lowest[2] - offset)], 1)
    dist, _ = point_mesh_distance(plane, verts, faces)
    below = plane[np.argmin(dist)]
    assert dist.min() == pytest.approx(offset, abs=1e-9)  # the sample right under the lowest vertex
    assert np.allclose(below[:2], lowest[:2])
    assert (dist < THRESHOLD).any() == expected


# Every procedural instance the suite's fixtures record (tests/test_loaders*.py, test_model_train.py, ...), and
# a few more of the categories that the fixtures only use instance 0 of.
INSTANCES = {"laptop": [0, 1, 2, 3], "drawer": [0, 1, 5], "safe": [0, 1, 2], "microwave": [0, 1, 2],
             "trashcan": [0, 1, 2]}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("label") / "ds"
    for category, instances in INSTANCES.items():
        record_dataset(path, category, RecordOptions(episodes_per_instance=1), instances=instances, progress=False)
    return path


def test_labels_agree_with_physics(recorded):
    """On every episode that passed QA: >= 95% of PhysX contact points have a labelled contact sample within
    1 cm, the record-time gate computed exactly what the label stage stores, and the precision side is there."""
    summary = label_contacts(recorded, LabelOptions(threshold=THRESHOLD), progress=False)
    print("agreement by category:", summary.agreement)
    assert set(summary.agreement) == set(INSTANCES)
    ds = Dataset.open(recorded)
    assert len({ds.episode(e).attrs["asset_id"] for e in ds.episode_ids()}) >= 14  # few instances failed QA 3x
    without = []
    for eid in ds.episode_ids():
        ep = ds.episode(eid)
        assert ep.attrs["qa"]["passed"], eid
        agreement = ep.label_attrs(summary.labelset)["agreement"]
        assert agreement["physics_matched"] >= 0.95, (eid, agreement)
        assert ep.attrs["qa"]["physics_agreement"] == pytest.approx(agreement["physics_matched"], abs=1e-4), eid
        assert agreement["labelled_samples"] > 0, agreement
        without.append(agreement["labelled_without_physics"])
    for eid in ds.episode_ids():
        ep = ds.episode(eid)
        labels = f"labels/{summary.labelset}"
        distance, contact = ep[f"{labels}/distance"], ep[f"{labels}/contact"]
        attrs = ep.label_attrs(summary.labelset)
        assert distance.dtype == np.float16 and contact.dtype == bool
        assert contact.shape == (ep.attrs["n_frames"], attrs["surface_samples"])
        assert attrs["surface_samples"] >= 4096
        assert np.array_equal(contact, distance.astype(np.float32) < THRESHOLD) or (
            np.abs(distance[contact != (distance < THRESHOLD)].astype(np.float32) - THRESHOLD) < 1e-5
        ).all()
        assert contact.any(), eid  # scripted episodes touch their object
        assert np.bincount(ep[f"{labels}/sample_links"]).min() > 0  # every part got samples
    validate(recorded)
    # The precision side (docs/labels.md): the share of labelled samples with no PhysX contact point within 1 cm.
    # Never near 0 (a fingertip pad labels a patch around one or two PhysX points) but bounded. Measured here
    # (2026-12-15): median 0.249, max 0.496 (docs/labels.md's 80 procedural episodes: max 0.56). Over-inclusive
    # labels (a hand surface 5 mm too far out) keep every check above and fail this one.
    print(f"labelled_without_physics: median {np.median(without):.3f}, max {np.max(without):.3f}, all "
          f"{sorted(round(w, 3) for w in without)}")
    assert np.median(without) <= 0.40 and np.max(without) <= 0.65, sorted(without)


def test_relabel_is_deterministic_and_resumes(recorded, tmp_path):
    ds = Dataset.open(recorded)
    eid = ds.episode_ids()[0]
    label_contacts(recorded, LabelOptions(threshold=THRESHOLD), episodes=eid, progress=False)  # present or made now
    first = label_contacts(recorded, LabelOptions(threshold=0.01), episodes=eid, progress=False)
    assert first.labelled == 1
    again = label_contacts(recorded, LabelOptions(threshold=0.01), episodes=eid, progress=False)
    assert (again.labelled, again.skipped) == (0, 1)
    # Another threshold is a new set beside the old one, and recomputing gives identical arrays.
    from contactart_data.hand import load_hand_model
    from contactart_data.label.stage import label_episode

    ds = Dataset.open(recorded)
    attrs, arrays = label_episode(ds, eid, 0.01, "auto", tmp_path, load_hand_model())
    ep = ds.episode(eid)
    for name, value in arrays.items():
        assert np.array_equal(ep[f"labels/{object_set_name(0.01, 'auto')}/{name}"], value), name
    assert object_set_name(0.01, "auto") in ep.label_sets()
    assert object_set_name(THRESHOLD, "auto") in ep.label_sets()


def test_bad_label_input(recorded, tmp_path):
    with pytest.raises(ContactArtError, match="threshold= must be > 0"):
        label_contacts(recorded, LabelOptions(threshold=0.0))
    with pytest.raises(ContactArtError, match="surface_samples= must be 'auto' or a count"):
        label_contacts(recorded, LabelOptions(surface_samples="many"))
    with pytest.raises(ContactArtError, match="'nope-\\*' matches no episode"):
        label_contacts(recorded, episodes="nope-*")
    empty = tmp_path / "empty"
    Dataset.create(empty)
    with pytest.raises(ContactArtError, match="has no episodes: run `contactart record"):
        label_contacts(empty)


def test_planted_physics_label_mismatch_is_caught(tmp_path):
    """Object colliders inflated by 2 cm: the hand stops on surfaces nobody sees, the episode fails QA with
    physics_label_mismatch (and is stored flagged with keep_failed); the same asset uninflated passes."""
    from contactart_data.assets import generate_instance, read_urdf
    from contactart_data.assets.urdf import urdf_text

    clean, inflated = tmp_path / "clean", tmp_path / "inflated"
    generate_instance("laptop", 0, clean)
    folder = generate_instance("laptop", 0, inflated)
    robot = read_urdf(folder / "object.urdf")
    for link in robot.links:
        for geom in link.collisions:
            assert geom.kind == "box"
            geom.size = geom.size + 0.04
    (folder / "object.urdf").write_text(urdf_text(robot))
    opts = RecordOptions(episodes_per_instance=1, keep_failed=True, max_attempts=1)
    for name, assets in (("good", clean), ("bad", inflated)):
        record_dataset(tmp_path / name, "laptop", opts, assets_dir=str(assets), progress=False)
    good = Dataset.open(tmp_path / "good")
    bad = Dataset.open(tmp_path / "bad")
    qa_good = good.episode(good.episode_ids()[0]).attrs["qa"]
    qa_bad = bad.episode(bad.episode_ids()[0]).attrs["qa"]
    print("gate:", qa_good["physics_agreement"], qa_bad["physics_agreement"])
    assert "physics_label_mismatch" not in qa_good["reasons"] and qa_good["physics_agreement"] >= 0.95
    assert "physics_label_mismatch" in qa_bad["reasons"] and qa_bad["physics_agreement"] < 0.9
    assert not qa_bad["passed"]


def test_points_within_is_point_mesh_distance_below_threshold(hand):
    """points_within (brute force, record's gate) decides `dist < threshold` exactly as point_mesh_distance's
    exact distances do: 3000 points around the hand (more than one block), points on its surface, and points
    placed at the threshold's float neighbours."""
    from contactart_data.contact.distance import points_within

    verts, faces = hand
    rng = np.random.default_rng(3)
    on = verts[faces[:200]].mean(axis=1)  # face centroids: on the surface
    points = np.concatenate([verts.mean(axis=0) + rng.normal(scale=0.03, size=(3000, 3)), on])
    for threshold in (0.002, 0.005, 0.01):
        dist, exact = point_mesh_distance(points, verts, faces, exact_within=threshold)
        ref = dist < threshold
        assert exact[ref].all() and 100 < ref.sum() < len(points)
        assert np.array_equal(points_within(points, verts, faces, threshold), ref), threshold
        # At the boundary: thresholds a float step either side of some points' exact distances.
        picked = np.flatnonzero(exact & (dist > 0.001))[:20]
        for d in dist[picked]:
            for t in (np.nextafter(d, 0), d, np.nextafter(d, 1)):
                got = points_within(points[picked], verts, faces, float(t))
                want = point_mesh_distance(points[picked], verts, faces, exact_within=float(t))[0] < t
                assert np.array_equal(got, want), t


def test_record_gate_agreement_is_the_label_stage_definition(tmp_path):
    """record's physics/label agreement gate (`episode_agreement`: only samples near a PhysX contact, exact
    distances only up to the threshold, samples and trees cached per instance) gives exactly what labelling every
    surface sample gives (`contact_distances` + `physics_agreement`), at thresholds below and above EXACT_WITHIN,
    on a cold and a warm cache; a rewritten URDF is not served from the cache."""
    from contactart_data.assets import generate_instance, load_asset_meta
    from contactart_data.contact import samples as cs
    from contactart_data.conventions.seeds import stable_seed
    from contactart_data.record.episode import record_episode
    from contactart_data.record.scene import RecordScene

    model = load_hand_model()
    folder = generate_instance("laptop", 0, tmp_path / "a")
    meta = load_asset_meta(folder)
    a = record_episode(folder, meta, model, 1000).arrays
    assert len(a["sim/contact_position"]) > 0
    names = RecordScene(folder, meta, model, a["sim/hand_shape"], 240.0).link_names
    seed = stable_seed("surface_samples", meta["id"])
    points, _, links = cs.surface_samples(folder, meta, names, cs.auto_sample_count(folder, meta, names), seed)
    world = cs.posed_samples(a["sim/link_pose"], points, links)
    verts = cs.hand_vertices(model, a["sim/hand_pose"], a["sim/hand_shape"], a["sim/hand_trans"])
    dist = cs.contact_distances(world, verts, np.asarray(model.f))
    args = (folder, meta, names, a["sim/link_pose"], a["sim/contact_position"], a["sim/contact_offsets"], model,
            a["sim/hand_pose"], a["sim/hand_shape"], a["sim/hand_trans"])
    seen = []
    for threshold in (0.002, 0.005, 0.008):  # within EXACT_WITHIN, where the full labelling is exact
        full = cs.physics_agreement(a["sim/contact_position"], a["sim/contact_offsets"], world,
                                    dist < threshold)["physics_matched"]
        cs._AGREEMENT_CACHE.clear()
        cold = cs.episode_agreement(*args, threshold, seed=seed)
        warm = cs.episode_agreement(*args, threshold, seed=seed)
        assert cold == warm == full, (threshold, cold, warm, full)
        seen.append(full)
    print("agreement at 2, 5, 8 mm:", seen)
    assert seen[0] < seen[-1] <= 1.0  # the thresholds do move it: the check is not on a constant
    # Beyond EXACT_WITHIN both keep EXACT_WITHIN's lower bounds (the label stage's own behaviour).
    full = cs.physics_agreement(a["sim/contact_position"], a["sim/contact_offsets"], world, dist < 0.02)
    assert cs.episode_agreement(*args, 0.02, seed=seed) == full["physics_matched"]
    # A different instance written over the same folder is read again, not served from the cache.
    other = generate_instance("laptop", 1, tmp_path / "b")
    for f in other.rglob("*"):
        if f.is_file():
            target = folder / f.relative_to(other)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(f.read_bytes())
    after = cs.episode_agreement(*args, 0.005, seed=seed)
    newest = list(cs._AGREEMENT_CACHE.values())[-1][0]
    assert newest.shape != points.shape or not np.array_equal(newest, points)
    cs._AGREEMENT_CACHE.clear()
    assert after == cs.episode_agreement(*args, 0.005, seed=seed)
