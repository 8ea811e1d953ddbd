"""The render stage on a stored episode: arrays, labels against projected meshes, re-runs, added views, CLI."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from render_fixtures import episode_meshes, rasterize, write_asset_episode
from store_fixtures import assert_stores_identical

from contactart_data.conventions.camera import backproject
from contactart_data.errors import ContactArtError
from contactart_data.render import RenderOptions, render_dataset, select_episodes
from contactart_data.render.stage import hand_vertices
from contactart_data.store import Dataset

OPTS = RenderOptions(views=2, width=320, height=240, stereo_width=424)
REPO = Path(__file__).resolve().parents[1]
EXE = str(REPO / ".venv" / "bin" / "contactart") if (REPO / ".venv/bin/contactart").exists() else "contactart"


@pytest.fixture(scope="module")
def stores(tmp_path_factory, renderer):
    """Store a rendered once (OPTS) in this process, and two unrendered copies of it: b (later tests render it)
    and unrendered (read-only: tests copy it). first_snapshot is a's snapshot after that render."""
    root = tmp_path_factory.mktemp("render")
    write_asset_episode(root / "a", root / "assets", category="drawer", seed=1, n_frames=3)
    shutil.copytree(root / "a", root / "b")
    shutil.copytree(root / "a", root / "unrendered")
    first = render_dataset(root / "a", OPTS, progress=False)
    return {"root": root, "a": root / "a", "b": root / "b", "unrendered": root / "unrendered", "first": first,
            "first_snapshot": Dataset.open(root / "a").snapshot_id}


def test_render_writes_views(stores):
    assert stores["first"].views_added == 2 and stores["first"].frames_rendered == 6
    ep = Dataset.open(stores["a"], at=stores["first_snapshot"]).episode("ep0")
    assert ep.view_ids() == ["0", "1"]
    rgb, depth, seg, sd = (ep[f"views/0/{n}"] for n in ("rgb", "depth", "segmentation", "stereo_depth"))
    assert rgb.shape == (3, 240, 320, 3) and rgb.dtype == np.uint8
    assert depth.dtype == np.float32 and seg.dtype == np.int16 and sd.shape == depth.shape
    attrs = ep.view_attrs("0")
    assert attrs["sensor"]["model"] == "d415" and attrs["sensor"]["stereo"]["baseline"] == pytest.approx(
        0.0545
    )
    labels = attrs["labels"]
    assert labels["0"]["kind"] == "background" and labels["1"]["kind"] == "hand"
    assert [labels[str(2 + i)]["link"] for i in range(len(ep.attrs["link_names"]))] == ep.attrs["link_names"]
    assert {labels[str(2 + i)]["role"] for i in range(1, 4)} == {"drawer"}
    assert set(np.unique(seg)) <= {int(k) for k in labels}
    assert (seg == 1).any() and (seg >= 2).any()  # the hand and the parts are seen
    for key in ("key_light", "fill_light", "ambient", "parts", "table", "background"):
        assert key in attrs["appearance"]
    assert attrs["camera_sampling"]["preset"] == "hemisphere"
    # Stereo depth is a sensor's: mostly valid on the object (docs/stereo.md: >= 90%), close to the clean depth.
    # Measured here (320x240, IR 424x240): 99.0% valid in view 0 and 95.9% in view 1, median error 0.78 / 0.83%.
    for view in ep.view_ids():
        depth, seg, sd = (ep[f"views/{view}/{n}"] for n in ("depth", "segmentation", "stereo_depth"))
        obj = (seg >= 2) & (depth > 0)
        valid = obj & (sd > 0)
        assert valid.sum() >= 0.90 * obj.sum(), (view, valid.sum() / obj.sum())
        assert np.median(np.abs(sd[valid] - depth[valid]) / depth[valid]) < 0.02


def test_segmentation_and_depth_match_projected_meshes(stores):
    ds = Dataset.open(stores["a"])
    ep = ds.episode("ep0")
    asset_dir = ds.export_asset(ep.attrs["asset_id"], stores["root"] / "export")
    meta = ds.asset_meta(ep.attrs["asset_id"])
    verts, faces, _ = hand_vertices(ds, ep)
    ious, depth_err, land = [], [], []
    for view in ep.view_ids():
        attrs = ep.view_attrs(view)
        k, extr = np.asarray(attrs["intrinsics"]), np.asarray(attrs["extrinsics"])
        for t in (0, 2):
            zbuf, want = rasterize(episode_meshes(asset_dir, meta, ep, t, verts, faces), k, extr, (320, 240))
            got = ep.array(f"views/{view}/segmentation")[t]
            depth = ep.array(f"views/{view}/depth")[t]
            for label in np.unique(np.concatenate([np.unique(want), np.unique(got)])):
                if label == 0:
                    continue
                a, b = want == label, got == label
                if a.sum() + b.sum() < 200:
                    continue  # a sliver: a pixel either way swings its IoU
                ious.append((view, t, int(label), (a & b).sum() / (a | b).sum()))
            both = (want >= 1) & (got == want) & (depth > 0)
            depth_err.append(np.abs(depth[both] - zbuf[both]))
            # back-projected with the stored intrinsics/extrinsics, pixels land on the posed meshes
            points = backproject(depth, k, extr)[both]
            ray = backproject(zbuf, k, extr)[both]
            land.append(np.linalg.norm(points - ray, axis=1))
    worst = min(ious, key=lambda r: r[3])
    assert worst[3] >= 0.98, f"IoU {worst[3]:.4f} for label {worst[2]} (view {worst[0]}, frame {worst[1]})"
    assert any(r[2] == 1 for r in ious)  # the hand was checked too
    assert np.median(np.concatenate(depth_err)) < 1e-3
    assert np.median(np.concatenate(land)) < 2e-3


def test_pipelined_frames_equal_frame_by_frame(stores):
    # render_frames submits frame t+1 before converting frame t; the pictures must still be frame t's own.
    from contactart_data.conventions.camera import extrinsics_from_sapien_pose, intrinsics_matrix, look_at
    from contactart_data.render.cameras import Camera
    from contactart_data.render.scene import EpisodeScene

    ds = Dataset.open(stores["a"])
    ep = ds.episode("ep0")
    meta = ds.asset_meta(ep.attrs["asset_id"])
    verts, faces, _ = hand_vertices(ds, ep)
    scene = EpisodeScene(
        ds.export_asset(ep.attrs["asset_id"], stores["root"] / "pipelined"),
        meta,
        ep.attrs["link_names"],
        ep["sim/link_pose"],
        verts,
        faces,
    )
    # A low camera that sees past the table, so the background colour path is exercised.
    lo, hi = np.asarray(meta["bbox"]["min"]), np.asarray(meta["bbox"]["max"])
    centre = (lo + hi) / 2
    pose = look_at(centre + [1.2, 0.3, 0.05], centre)
    cam = Camera(160, 120, intrinsics_matrix(150.0, 150.0, 80.0, 60.0), extrinsics_from_sapien_pose(pose))
    scene.set_camera(cam)
    appearance = scene.default_appearance()
    appearance["background"] = [0.2, 0.4, 0.6]
    scene.apply_appearance(appearance)
    n = scene.n_frames
    rgb = np.zeros((n, 120, 160, 3), np.uint8)
    depth = np.zeros((n, 120, 160), np.float32)
    seg = np.zeros((n, 120, 160), np.int16)
    assert scene.render_frames(rgb, depth, seg) == []
    for t in range(n):
        frame = scene.render_frame(t)
        assert np.array_equal(frame.rgb, rgb[t]) and np.array_equal(frame.depth, depth[t])
        assert np.array_equal(frame.segmentation, seg[t])
    # The frames differ (drawer and hand move), so a frame shifted by one would have been caught.
    assert all(not np.array_equal(depth[t], depth[t + 1]) for t in range(n - 1))
    miss = depth[0] == 0
    assert 100 < miss.sum() < miss.size - 100, "the camera should see both the scene and past the table"
    assert (rgb[0][miss] == [51, 102, 153]).all() and (seg[0][miss] == 0).all()
    assert not (rgb[0][~miss] == [51, 102, 153]).all(axis=-1).all()


def test_rerun_renders_nothing(stores):
    before = len(Dataset.open(stores["a"]).log())
    again = render_dataset(stores["a"], OPTS, progress=False)
    assert again.views_added == 0 and again.views_kept == 2
    assert len(Dataset.open(stores["a"]).log()) == before


def test_more_views_keep_the_old_ones_and_rendering_is_deterministic(stores):
    a = Dataset.open(stores["a"]).episode("ep0")
    old = {
        v: {n: a[f"views/{v}/{n}"] for n in ("rgb", "depth", "segmentation", "stereo_depth")}
        for v in ("0", "1")
    }
    more = render_dataset(stores["a"], RenderOptions(**{**OPTS.__dict__, "views": 3}), progress=False)
    assert more.per_episode == {"ep0": ["2"]}
    # b renders all three views at once, in a fresh process state of the scene: the same bytes.
    render_dataset(stores["b"], RenderOptions(**{**OPTS.__dict__, "views": 3}), progress=False)
    a = Dataset.open(stores["a"]).episode("ep0")
    b = Dataset.open(stores["b"]).episode("ep0")
    for v in ("0", "1", "2"):
        for n in ("rgb", "depth", "segmentation", "stereo_depth"):
            assert np.array_equal(a[f"views/{v}/{n}"], b[f"views/{v}/{n}"]), f"view {v} {n} differs"
            if v in old:
                assert np.array_equal(a[f"views/{v}/{n}"], old[v][n])
        assert a.view_attrs(v) == b.view_attrs(v)
    assert not np.array_equal(a["views/0/rgb"], a["views/2/rgb"])


def test_no_stereo_ir_and_other_presets(stores, tmp_path):
    path = tmp_path / "c"
    shutil.copytree(stores["b"], path)
    opts = RenderOptions(
        views=5,
        width=96,
        height=72,
        stereo="d415",
        stereo_width=212,
        save_ir=True,
        cameras="egocentric",
        seed=7,
    )
    render_dataset(path, opts, progress=False)
    ep = Dataset.open(path).episode("ep0")
    new = ep.view_ids()[3:]
    assert new == ["3", "4"]
    assert ep["views/3/ir_left"].shape == (3, 120, 212) and ep["views/3/ir_right"].dtype == np.uint8
    assert ep.view_attrs("3")["camera_sampling"]["preset"] == "egocentric"
    with pytest.raises(ContactArtError, match="stereo"):
        RenderOptions(stereo="d435").check()
    with pytest.raises(ContactArtError, match="preset"):
        RenderOptions(cameras="nowhere.json").check()


def test_select_episodes(stores):
    ds = Dataset.open(stores["a"])
    assert select_episodes(ds, None) == ["ep0"]
    assert select_episodes(ds, "ep*") == ["ep0"]
    assert select_episodes(ds, "category:drawer") == ["ep0"]
    with pytest.raises(ContactArtError, match="matches no episode"):
        select_episodes(ds, "laptop-*")


def test_cli(stores, tmp_path):
    # On its own copy of the unrendered store, so it passes alone and in any order (the tests above add views to a).
    from contactart_data.render.cli import render

    path = tmp_path / "cli"
    shutil.copytree(stores["unrendered"], path)
    runner = CliRunner()
    result = runner.invoke(render, ["--help"])
    assert result.exit_code == 0 and "Examples" in result.output and "--views" in result.output
    args = [str(path), "--views", "1", "--width", "64", "--height", "48", "--stereo", "none", "--quiet"]
    result = runner.invoke(render, args)
    assert result.exit_code == 0, result.output
    assert "rendered 1 views (3 frame-views)" in result.output
    assert Dataset.open(path).episode("ep0").view_ids() == ["0"]
    result = runner.invoke(render, args)  # the view is there: nothing to do
    assert result.exit_code == 0, result.output
    assert "rendered 0 views" in result.output
    result = runner.invoke(render, [str(path), "--shader", "fancy"])
    assert isinstance(result.exception, ContactArtError)


def test_rendering_is_identical_in_a_fresh_process(stores, tmp_path):
    """`contactart render` in a new process, on a copy of the store before the fixture rendered it, with the same
    options: the store equals the fixture's in-process render (at its snapshot) node for node, every array
    (rgb, depth, segmentation, stereo_depth of both views) and every attribute (sensor, labels, appearance,
    cameras, render.software), by tools/compare_stores.py. Nothing is excluded: the view attributes hold no
    timings, and the package versions are the same in both processes."""
    path = tmp_path / "fresh"
    shutil.copytree(stores["unrendered"], path)
    res = subprocess.run([EXE, "render", str(path), "--views", "2", "--width", "320", "--height", "240",
                          "--stereo-width", "424", "--quiet"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = assert_stores_identical(stores["a"], path, at=stores["first_snapshot"], at_b="main")
    print("render across processes:", summary)
    assert int(summary.split()[0]) >= 2 * 4, summary


@pytest.mark.parametrize("where", ["writer", "renderer"])
def test_a_failing_episode_leaves_the_committed_ones(tmp_path, monkeypatch, where):
    # Episodes commit on the writer thread while the next one renders: a failure in either place must leave
    # the episodes before it committed, nothing of the failing one, and a store that a re-run completes.
    from contactart_data.errors import StoreError
    from contactart_data.render.scene import EpisodeScene
    from contactart_data.store import WriteBatch, problems

    write_asset_episode(tmp_path / "ds", tmp_path / "assets", category="drawer", seed=1, n_frames=2, copies=3)
    opts = RenderOptions(views=2, width=64, height=48, stereo="none")
    shutil.copytree(tmp_path / "ds", tmp_path / "clean")
    if where == "writer":
        add_view = WriteBatch.add_view

        def failing_add_view(self, episode_id, view, attrs, arrays):
            if episode_id == "ep0_1" and view == "1":
                raise StoreError("disk full (planted)")
            return add_view(self, episode_id, view, attrs, arrays)

        monkeypatch.setattr(WriteBatch, "add_view", failing_add_view)
    else:
        render_frames = EpisodeScene.render_frames
        calls = []

        def failing_render_frames(self, *args, **kwargs):
            calls.append(1)
            if len(calls) == 4:  # the second view of the second episode
                raise StoreError("renderer lost (planted)")
            return render_frames(self, *args, **kwargs)

        monkeypatch.setattr(EpisodeScene, "render_frames", failing_render_frames)
    with pytest.raises(StoreError, match="planted"):
        render_dataset(tmp_path / "ds", opts, progress=False)
    ds = Dataset.open(tmp_path / "ds")
    assert [ds.episode(e).view_ids() for e in ("ep0", "ep0_1", "ep0_2")] == [["0", "1"], [], []]
    assert problems(tmp_path / "ds") == []
    monkeypatch.undo()
    again = render_dataset(tmp_path / "ds", opts, progress=False)
    assert again.per_episode == {"ep0_1": ["0", "1"], "ep0_2": ["0", "1"]} and again.views_kept == 2
    # The resumed store holds the same views, bit for bit, as an uninterrupted run.
    render_dataset(tmp_path / "clean", opts, progress=False)
    resumed, clean = Dataset.open(tmp_path / "ds"), Dataset.open(tmp_path / "clean")
    for e in ("ep0", "ep0_1", "ep0_2"):
        for v in ("0", "1"):
            for n in ("rgb", "depth", "segmentation"):
                assert np.array_equal(resumed.episode(e)[f"views/{v}/{n}"], clean.episode(e)[f"views/{v}/{n}"])
