"""Labelled partial point clouds from real rendered views: NOCS, stereo labels from clean geometry, GT, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from contactart_data.conventions.camera import backproject
from contactart_data.conventions.labelsets import pointcloud_set_name
from contactart_data.conventions.nocs import box_corners, nocs_to_points
from contactart_data.hand import load_hand_model
from contactart_data.label import LabelOptions, label_contacts
from contactart_data.label.stage import label_view
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.render.stage import RenderOptions, render_dataset
from contactart_data.store import Dataset, validate

POINTS, THRESHOLD = 512, 0.005


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, renderer):
    path = tmp_path_factory.mktemp("pc") / "ds"
    record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, fps=5.0), instances=[0], progress=False)
    render_dataset(path, RenderOptions(views=1, width=160, height=120, stereo_width=424), progress=False)
    summary = label_contacts(path, LabelOptions(points=POINTS, depth="both"), progress=False)
    assert summary.clouds == 2  # one view x (stereo, clean)
    return path


def _sets(path):
    ds = Dataset.open(path)
    eid = ds.episode_ids()[0]
    ep = ds.episode(eid)
    clean = _LabelSet(ep, pointcloud_set_name("0", "clean", POINTS, THRESHOLD))
    stereo = _LabelSet(ep, pointcloud_set_name("0", "stereo", POINTS, THRESHOLD))
    return ds, ep, clean, stereo


class _LabelSet:
    """One label set through the store's typed read API: set["seg"] is the zarr array, .attrs its attributes."""

    def __init__(self, ep, name: str):
        self.ep, self.name = ep, name
        self.attrs = ep.label_attrs(name)

    def __getitem__(self, key: str):
        return self.ep.array(f"labels/{self.name}/{key}")


def test_nocs_of_clean_points_round_trip(rendered):
    ds, ep, clean, _ = _sets(rendered)
    meta = ds.asset_meta(ep.attrs["asset_id"])
    parts = {p["link"]: p for p in meta["parts"]}
    links = ep.attrs["link_names"]
    seg, nocs, points = clean["seg"][...], clean["nocs"][...], clean["points"][...]
    rot, trans = clean["part_rot"][...], clean["part_trans"][...]
    checked = 0
    for t in range(len(seg)):
        for i, name in enumerate(links):
            mask = seg[t] == 2 + i
            if not mask.any():
                continue
            n = nocs[t][mask].astype(np.float64)
            assert n.min() >= -1e-4 and n.max() <= 1 + 1e-4, (t, name)
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = rot[t, i], trans[t, i]
            back = nocs_to_points(n, np.asarray(parts[name]["nocs"]["center"]), np.float64(parts[name]["nocs"]["scale"]),
                                  pose=pose)
            err = np.linalg.norm(back - points[t][mask], axis=1)
            assert err.max() < 1e-3, (t, name, err.max())
            checked += mask.sum()
    assert checked > 1000


def test_stereo_points_carry_sensor_error_and_clean_labels(rendered):
    _, ep, _, stereo = _sets(rendered)
    K = np.asarray(stereo.attrs["intrinsics"])
    seg_img, depth_img, sdepth = ep["views/0/segmentation"], ep["views/0/depth"], ep["views/0/stereo_depth"]
    pixel, seg, points = stereo["pixel"][...], stereo["seg"][...], stereo["points"][...]
    w = seg_img.shape[2]
    for t in range(len(pixel)):
        v, u = np.divmod(pixel[t], w)
        assert np.array_equal(seg[t], seg_img[t][v, u])  # labels from the clean segmentation
        clean_pts = backproject(depth_img[t], K)[v, u]
        stereo_pts = backproject(sdepth[t], K)[v, u]
        assert np.allclose(points[t], stereo_pts, atol=1e-6)
        # The offset from the clean point is along the pixel's ray, by the sensor's depth error only.
        ray = clean_pts / clean_pts[:, 2:3]
        expected = ray * (sdepth[t][v, u] - depth_img[t][v, u])[:, None]
        assert np.allclose(points[t] - clean_pts, expected, atol=1e-5)
    assert (np.abs(sdepth[...] - depth_img[...])[(sdepth[...] > 0) & (depth_img[...] > 0)] > 0).any()


def test_ground_truth_boxes_and_determinism(rendered):
    ds, ep, clean, _ = _sets(rendered)
    meta = ds.asset_meta(ep.attrs["asset_id"])
    parts = {p["link"]: p for p in meta["parts"]}
    boxes, rot, trans, valid = clean["boxes"][...], clean["part_rot"][...], clean["part_trans"][...], clean["part_valid"][...]
    for i, name in enumerate(ep.attrs["link_names"]):
        if not valid[i]:
            continue
        corners = box_corners(np.asarray(parts[name]["box"]["center"]), np.asarray(parts[name]["box"]["extents"]))
        posed = np.einsum("tij,kj->tki", rot[:, i], corners) + trans[:, i, None, :]
        assert np.abs(posed - boxes[:, i]).max() < 1e-5
    attrs, arrays = label_view(ds, ep.episode_id, "0", "clean", POINTS, THRESHOLD, load_hand_model())
    for name, value in arrays.items():
        assert np.array_equal(clean[name][...], value), name
    assert (clean["seg"][...] >= 2).any() and (clean["seg"][...] == 1).any()  # object and hand in the cloud
    validate(rendered)


def test_one_episode_hand_shared_by_views_changes_nothing(rendered):
    """label-contacts labels every view and depth kind of an episode through one EpisodeHand (issue 20): the
    sets must be bit for bit those each view gives on its own, whatever the order they are labelled in."""
    from contactart_data.label.stage import EpisodeHand

    ds = Dataset.open(rendered)
    ep = ds.episode(ds.episode_ids()[0])
    model = load_hand_model()
    hand = EpisodeHand(ep, model)
    for kind in ("stereo", "clean", "stereo"):
        _, shared = label_view(ds, ep.episode_id, "0", kind, POINTS, THRESHOLD, model, hand)
        _, alone = label_view(ds, ep.episode_id, "0", kind, POINTS, THRESHOLD, model)
        assert shared.keys() == alone.keys()
        for name in alone:
            assert shared[name].dtype == alone[name].dtype and shared[name].tobytes() == alone[name].tobytes(), name
    assert len(hand._meshes) == int(ep.attrs["n_frames"])  # every frame's index built once, then reused


def test_contact_distances_are_exact_up_to_the_sets_exact_range(rendered):
    """Every object point's stored `contact_dist` below the set's `exact_within` (3 cm) is its exact distance to
    the posed hand mesh (float16), and the loaders pass the range on as `contact_exact`: beyond it the stored
    value is a lower bound, which made points several cm from the hand look within 2 cm before 2026-12-24."""
    from contactart_data.contact.distance import point_mesh_distance
    from contactart_data.contact.samples import hand_vertices
    from contactart_data.conventions.labelsets import CLOUD_EXACT_WITHIN
    from contactart_data.loaders import PointCloudDataset

    ds, ep, clean, _ = _sets(rendered)
    assert clean.attrs["exact_within"] == CLOUD_EXACT_WITHIN == 0.03
    model = load_hand_model()
    verts = hand_vertices(model, ep["sim/hand_pose"], ep["sim/hand_shape"], ep["sim/hand_trans"])
    world_from_cam = np.linalg.inv(np.asarray(ep.view_attrs("0")["extrinsics"], dtype=np.float64))
    seg, dist, points = clean["seg"][...], clean["contact_dist"][...].astype(np.float64), clean["points"][...]
    checked = 0
    for t in range(len(seg)):
        sel = (seg[t] >= 2) & (dist[t] < 0.03)
        if not sel.any():
            continue
        world = points[t][sel].astype(np.float64) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        exact, _ = point_mesh_distance(world, verts[t], np.asarray(model.f), exact_within=0.2)
        np.testing.assert_allclose(dist[t][sel], exact, rtol=2e-3, atol=2e-5)   # float16, float32 points
        checked += int(sel.sum())
    assert checked >= 20, checked
    sample = PointCloudDataset(rendered, split="all", points=POINTS, depth="clean")[0]
    assert float(sample["contact_exact"]) == pytest.approx(0.03)
