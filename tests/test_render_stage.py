"""The render stage on a stored episode: arrays, labels against projected meshes, re-runs, added views, CLI."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from render_fixtures import episode_meshes, rasterize, write_asset_episode

from contactart_data.conventions.camera import backproject
from contactart_data.errors import ContactArtError
from contactart_data.render import RenderOptions, render_dataset, select_episodes
from contactart_data.render.stage import hand_vertices
from contactart_data.store import Dataset

OPTS = RenderOptions(views=2, width=320, height=240, stereo_width=424)


@pytest.fixture(scope="module")
def stores(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("render")
    write_asset_episode(root / "a", root / "assets", category="drawer", seed=1, n_frames=3)
    shutil.copytree(root / "a", root / "b")
    first = render_dataset(root / "a", OPTS, progress=False)
    return {"root": root, "a": root / "a", "b": root / "b", "first": first}


def test_render_writes_views(stores):
    assert stores["first"].views_added == 2 and stores["first"].frames_rendered == 6
    ep = Dataset.open(stores["a"]).episode("ep0")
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
    # stereo depth is a sensor's: mostly valid on the object, close to the clean depth
    obj = (seg >= 2) & (depth > 0)
    valid = obj & (sd > 0)
    assert valid.sum() > 0.7 * obj.sum()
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
    from contactart_data.render.cli import render

    runner = CliRunner()
    result = runner.invoke(render, ["--help"])
    assert result.exit_code == 0 and "Examples" in result.output and "--views" in result.output
    result = runner.invoke(
        render,
        [
            str(stores["a"]),
            "--views",
            "3",
            "--width",
            "320",
            "--height",
            "240",
            "--stereo-width",
            "424",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "rendered 0 views" in result.output
    result = runner.invoke(render, [str(stores["a"]), "--shader", "fancy"])
    assert isinstance(result.exception, ContactArtError)
