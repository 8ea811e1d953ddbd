"""The model's metrics and pose recovery, against analytic values and an independent volume estimate."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from contactart_data.conventions.nocs import box_corners
from contactart_data.model.geometry import (
    gated_nocs_rotation,
    matrix_to_rot6d,
    ransac_umeyama,
    robust_scale_translation,
    rot6d_to_matrix,
    scale_translation,
    umeyama,
)
from contactart_data.model.metrics import box_iou, rotation_error_deg, summarise, translation_error_cm, within


def _box(center=(0, 0, 0), extents=(1, 1, 1), rot=None):
    c = box_corners(np.asarray(center, float), np.asarray(extents, float))
    if rot is not None:
        c = (c - np.asarray(center)) @ np.asarray(rot).T + np.asarray(center)
    return c


def test_iou_identical_and_disjoint():
    a = _box(extents=(0.3, 0.02, 0.2), rot=Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix())
    assert box_iou(a, a) == pytest.approx(1.0, abs=1e-12)
    assert box_iou(a, a + np.array([1.0, 0, 0])) == 0.0
    assert box_iou(a, a + np.array([0.3, 0, 0])) == 0.0          # far enough along any axis of a: disjoint


@pytest.mark.parametrize("shift", [0.1, 0.25, 0.5, 0.9])
def test_iou_shifted_analytic(shift):
    a, b = _box(extents=(1, 2, 3)), _box(center=(shift, 0, 0), extents=(1, 2, 3))
    inter = (1 - shift) * 2 * 3
    assert box_iou(a, b) == pytest.approx(inter / (12 - inter), abs=1e-6)
    # shifted along two axes: the overlap is a box too
    c = _box(center=(shift, 0.5, 0), extents=(1, 2, 3))
    inter2 = (1 - shift) * 1.5 * 3
    assert box_iou(a, c) == pytest.approx(inter2 / (12 - inter2), abs=1e-6)


@pytest.mark.parametrize("deg", [10.0, 30.0, 45.0, 60.0, 90.0])
def test_iou_rotated_about_axis_analytic(deg):
    """Two unit cubes about the same centre, one turned by theta about z: the overlap is a prism whose base is
    the intersection of a square and the same square turned (area 1 - corner triangles), height 1."""
    th = np.radians(deg)
    a = _box()
    b = _box(rot=Rotation.from_euler("z", deg, degrees=True).as_matrix())
    # The square [-1/2, 1/2]^2 turned by th (0 < th <= 90) loses 4 corner triangles of legs x and y with
    # x + y + sqrt(x^2 + y^2) = 1 and y = x tan(th') (th' = th for th <= 45; by symmetry 90 - th beyond).
    t = min(th, np.pi / 2 - th)
    if t < 1e-12:
        area = 1.0
    else:
        x = 1.0 / (1.0 + np.tan(t) + 1.0 / np.cos(t))
        area = 1.0 - 4 * 0.5 * x * x * np.tan(t)
    assert box_iou(a, b) == pytest.approx(area / (2 - area), abs=1e-6)


def test_iou_corner_order_invariant():
    rng = np.random.default_rng(0)
    a = _box(center=(0.1, 0, 0.2), extents=(0.4, 0.3, 0.2), rot=Rotation.random(random_state=1).as_matrix())
    b = _box(center=(0.15, 0.05, 0.2), extents=(0.3, 0.3, 0.3), rot=Rotation.random(random_state=2).as_matrix())
    ref = box_iou(a, b)
    assert 0.05 < ref < 0.95
    for _ in range(5):
        assert box_iou(a[rng.permutation(8)], b[rng.permutation(8)]) == pytest.approx(ref, abs=1e-12)
        assert box_iou(b, a) == pytest.approx(ref, abs=1e-12)


def _inside(points, corners):
    """Points inside the box with these corners (corner order of docs/conventions.md)."""
    o = corners[0]
    axes = np.stack([corners[4] - o, corners[2] - o, corners[1] - o])       # x, y, z edges from corner 0
    u = (points - o) @ axes.T / (axes * axes).sum(1)
    return ((u >= 0) & (u <= 1)).all(1)


def test_iou_agrees_with_monte_carlo_on_1000_random_pairs():
    """Independent volume: sample box a uniformly (20k points), count the share inside b. The standard error
    of that share is <= sqrt(0.25 / 20000) = 0.0035 of vol(a), so each IoU must agree within 0.02 (5.7 sigma)
    and the mean absolute difference within 0.002."""
    rng = np.random.default_rng(0)
    diffs = []
    n = 20000
    for i in range(1000):
        ea, eb = rng.uniform(0.05, 1.0, 3), rng.uniform(0.05, 1.0, 3)
        ca = rng.normal(0, 0.05, 3)
        cb = ca + rng.normal(0, 0.25, 3)
        ra, rb = Rotation.random(2, random_state=i).as_matrix()
        a, b = _box(ca, ea, ra), _box(cb, eb, rb)
        u = rng.uniform(-0.5, 0.5, (n, 3)) * ea
        pts = u @ ra.T + ca
        vol_a, vol_b = ea.prod(), eb.prod()
        inter = _inside(pts, b).mean() * vol_a
        mc = inter / (vol_a + vol_b - inter)
        diffs.append(box_iou(a, b) - mc)
    diffs = np.abs(diffs)
    assert diffs.max() < 0.02, diffs.max()
    assert diffs.mean() < 0.002, diffs.mean()


def test_rotation_error_of_known_rotations():
    for deg in (0.0, 1.0, 5.0, 37.5, 90.0, 179.0):
        r = Rotation.from_rotvec(np.radians(deg) * np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1, 2, -0.5]))
        base = Rotation.random(random_state=3).as_matrix()
        assert rotation_error_deg(r.as_matrix() @ base, base) == pytest.approx(deg, abs=1e-6)
    assert translation_error_cm(np.array([0.0, 0.03, 0.04]), np.zeros(3)) == pytest.approx(5.0)


def test_5deg5cm_boundary():
    r = np.array([4.999, 5.0, 5.0, 5.001, 0.0, 0.0])
    t = np.array([5.0, 4.999, 5.0, 0.0, 5.001, 0.0])
    assert within(r, t, 5.0, 5.0).tolist() == [True, True, True, False, False, True]
    s = summarise({"R_err": r, "T_err": t, "IoU": np.ones(6), "5deg5cm": within(r, t, 5, 5),
                   "10deg10cm": within(r, t, 10, 10)})
    assert s["5deg5cm"] == pytest.approx(400 / 6) and s["10deg10cm"] == 100.0 and s["pairs"] == 6


def test_rot6d_round_trip_and_orthonormal():
    rots = torch.from_numpy(Rotation.random(50, random_state=4).as_matrix())
    assert torch.allclose(rot6d_to_matrix(matrix_to_rot6d(rots)), rots, atol=1e-12)
    noisy = matrix_to_rot6d(rots) + 0.3 * torch.randn(50, 6, generator=torch.Generator().manual_seed(0),
                                                      dtype=torch.float64)
    r = rot6d_to_matrix(noisy)
    assert torch.allclose(r.transpose(-1, -2) @ r, torch.eye(3, dtype=torch.float64).expand(50, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(50, dtype=torch.float64), atol=1e-12)


def _part(seed, n=300):
    g = torch.Generator().manual_seed(seed)
    nocs = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.9, 0.2, 0.6], dtype=torch.float64)
    rot = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    s, t = torch.tensor(0.43, dtype=torch.float64), torch.tensor([0.1, -0.05, 0.9], dtype=torch.float64)
    return nocs, rot, s, t, s * nocs @ rot.T + t


def test_umeyama_recovers_scale_and_translation_to_under_a_mm():
    nocs, rot, s, t, pts = _part(5)
    s_hat, t_hat = scale_translation(pts[None], nocs[None, None], torch.ones(1, 1, len(nocs), dtype=torch.float64),
                                     rot[None, None])
    assert abs(float(s_hat) - float(s)) < 1e-9 and float((t_hat[0, 0] - t).norm()) < 1e-9
    r2, s2, t2 = umeyama(nocs, pts)
    assert torch.allclose(r2, rot, atol=1e-9) and abs(float(s2 - s)) < 1e-9 and float((t2 - t).norm()) < 1e-9
    # 20% gross outliers: the trimmed refit and RANSAC stay within a millimetre; the plain fit does not
    bad = pts.clone()
    bad[::5] += torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    w = torch.ones(1, 1, len(nocs), dtype=torch.float64)
    _, t_plain = scale_translation(bad[None], nocs[None, None], w, rot[None, None])
    s_rob, t_rob = robust_scale_translation(bad[None], nocs[None, None], w, rot[None, None], iters=2)
    assert float((t_plain[0, 0] - t).norm()) > 0.01
    assert float((t_rob[0, 0] - t).norm()) < 1e-3 and abs(float(s_rob) - float(s)) < 1e-3
    r3, s3, t3, inl = ransac_umeyama(nocs, bad, 64, 0.01, torch.Generator().manual_seed(0))
    assert float((t3 - t).norm()) < 1e-3 and rotation_error_deg(r3.numpy(), rot.numpy()) < 0.1
    assert int(inl.sum()) == len(nocs) - len(nocs[::5])


def test_gated_nocs_rotation_takes_the_fit_within_the_gate_and_the_head_beyond():
    """pose.rotation=nocs_gated (issue 14): a part's Umeyama rotation from its NOCS replaces the head's where the two
    are within the gate, per part; beyond it, or with under 8 points' weight, the head's stays."""
    nocs, rot, s, t, pts = _part(7)
    n = len(nocs)
    off = lambda deg: rot @ torch.from_numpy(Rotation.from_rotvec([0, 0, np.radians(deg)]).as_matrix())  # noqa: E731
    heads = torch.stack([off(30.0), off(60.0), off(30.0)])[None]                 # (1, 3, 3, 3)
    w = torch.ones(1, 3, n, dtype=torch.float64)
    w[0, 2, 7:] = 0.0                                                            # 7 points' weight: too few
    out = gated_nocs_rotation(pts[None], nocs[None, None].expand(1, 3, n, 3), w, heads, 45.0)
    assert rotation_error_deg(out[0, 0].numpy(), rot.numpy()) < 1e-6            # 30 deg off: the fit, exact
    assert torch.equal(out[0, 1], heads[0, 1]) and torch.equal(out[0, 2], heads[0, 2])
    assert rotation_error_deg(out[0, 1].numpy(), rot.numpy()) == pytest.approx(60.0, abs=1e-6)
    # 20% gross outliers (flying pixels): the plain fit turns, 2 trimmed refits (pose.rotation_iters) do not
    bad = pts.clone()
    bad[::5] += torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    args = (bad[None], nocs[None, None], torch.ones(1, 1, n, dtype=torch.float64), heads[:, :1], 45.0)
    assert rotation_error_deg(gated_nocs_rotation(*args)[0, 0].numpy(), rot.numpy()) > 1.0
    assert rotation_error_deg(gated_nocs_rotation(*args, iters=2)[0, 0].numpy(), rot.numpy()) < 0.01


def _tool(name: str):
    """tools/NAME.py as a module (tools/ is not a package)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "tools" / f"{name}.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


def test_mean_rotation_baseline_of_tools():
    """tools/mean_rotation.py (docs/results.md, issue 14's no-network rotation baseline): the chordal mean of
    rotations spread symmetrically about R0 is R0, and always a proper rotation."""
    from scipy.spatial.transform import Rotation

    tool = _tool("mean_rotation")
    r0 = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    turns = Rotation.from_rotvec(np.array([[0, 0, 0.7], [0, 0, -0.7], [0.4, 0, 0], [-0.4, 0, 0]])).as_matrix()
    got = tool.mean_rotation(torch.from_numpy(r0 @ turns))
    assert np.allclose(got, r0, atol=1e-9)
    spread = torch.from_numpy(Rotation.random(50, random_state=1).as_matrix())
    m = tool.mean_rotation(spread)
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-9) and np.linalg.det(m) == pytest.approx(1.0)


def test_rotation_error_axes_and_camera_azimuth_of_tools():
    """tools/rotation_errors.py (docs/results.md, where issue 14's rotation errors lie): a prediction turned by
    a known angle about the part's own z has that R_err and the axis (0, 0, +-1) whatever the part's pose; a
    camera straight in front of the part (+x) is at azimuth 0, one behind it at 180, one at its side at 90."""
    from scipy.spatial.transform import Rotation

    tool = _tool("rotation_errors")
    true = Rotation.random(6, random_state=3).as_matrix()
    turn = Rotation.from_rotvec(np.array([[0, 0, np.radians(d)] for d in (0, 5, 30, 90, 150, -170)])).as_matrix()
    ang, axis = tool.error_angles_axes(true @ turn, true)
    assert np.allclose(ang, [0, 5, 30, 90, 150, 170], atol=1e-6)
    assert np.allclose(np.abs(axis[1:]), [0, 0, 1], atol=1e-9) and np.allclose(axis[0], [1, 0, 0])
    # A part whose front (+x) points at the camera: the camera lies along its +x, 1 m from its centre.
    rot = true[:3]
    center = np.stack([-rot[i] @ v for i, v in enumerate(([1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]))])
    assert np.allclose(tool.camera_azimuth(rot, center), [0, 180, 90], atol=1e-6)


def test_articulation_errors_of_tools_split_the_turn_about_the_joint_from_the_swing():
    """tools/rotation_errors.py's joint split (docs/results.md, issue 15's why on microwave): a child turned
    about the parent's joint axis by a wrong angle and tilted off it by a known swing gives back both angles,
    and the joint axis is found from the true relative rotations whatever its sign."""
    from scipy.spatial.transform import Rotation

    tool = _tool("rotation_errors")
    axis = np.array([0.0, 0.6, -0.8])
    perp = np.array([1.0, 0.0, 0.0])
    theta = np.radians([20.0, 45.0, 80.0, -30.0, 120.0])
    rel_true = Rotation.from_rotvec(theta[:, None] * axis).as_matrix()
    found = tool.joint_axis(rel_true)
    assert np.allclose(np.abs(found @ axis), 1.0, atol=1e-9)
    err = np.array([0.0, 10.0, -25.0, 170.0, 5.0])                # degrees about the axis
    swing = np.array([0.0, 3.0, 15.0, 40.0, 90.0])               # degrees off it
    rel_pred = (Rotation.from_rotvec(np.radians(swing)[:, None] * perp)
                * Rotation.from_rotvec((theta + np.radians(err))[:, None] * axis)).as_matrix()
    about, off = tool.articulation_errors(rel_pred, rel_true, found)
    assert np.allclose(about, np.abs(err), atol=1e-6) and np.allclose(off, swing, atol=1e-6)
    assert tool.joint_axis(np.repeat(np.eye(3)[None], 4, 0)) is None     # a prismatic joint: no axis


def test_results_table_of_tools_merges_one_file_per_category(tmp_path, capsys, monkeypatch):
    """tools/results_table.py NAME=A,B (docs/results.md, issue 14's per-category evaluations): one column holding
    both files' categories, its Average their unweighted mean; a category in two files is a one-line error."""
    import json

    tool = _tool("results_table")
    row = lambda v: {"5deg5cm": v, "10deg10cm": v, "mIoU": v, "R_err": v, "T_err": v, "pairs": 10}  # noqa: E731
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"categories": {"laptop": row(10.0)}, "Average": row(10.0)}))
    b.write_text(json.dumps({"categories": {"drawer": row(2.0)}, "Average": row(2.0)}))
    monkeypatch.setattr("sys.argv", ["results_table.py", f"Ours={a},{b}", f"One={a}"])
    tool.main()
    lines = capsys.readouterr().out.splitlines()
    assert "| Average | 5°5cm ↑ | 6.00 | 10.00 |" in lines
    assert "| drawer | 5°5cm ↑ | 2.00 | - |" in lines
    monkeypatch.setattr("sys.argv", ["results_table.py", f"Ours={a},{a}"])
    with pytest.raises(SystemExit) as exc:
        tool.main()
    assert exc.value.code == 2 and "category laptop is in more than one of its files" in capsys.readouterr().err


def test_results_table_of_tools_gives_mean_and_std_over_seeds(tmp_path, capsys, monkeypatch):
    """tools/results_table.py with a NAME repeated (docs/results.md, issue 14's seeds at the budget): per category
    the mean ± sample std over the seeds holding it; the Average the mean of the category means, with a std (over
    the per-seed Averages) only when every seed holds every category."""
    import json

    tool = _tool("results_table")
    row = lambda v: {"5deg5cm": v, "10deg10cm": v, "mIoU": v, "R_err": v, "T_err": v, "pairs": 10}  # noqa: E731
    files = {}
    for name, cats in {"l0": {"laptop": 10.0}, "l1": {"laptop": 14.0}, "l2": {"laptop": 18.0},
                       "d0": {"drawer": 2.0}, "b0": {"laptop": 1.0, "drawer": 3.0},
                       "b1": {"laptop": 5.0, "drawer": 7.0}}.items():
        files[name] = tmp_path / f"{name}.json"
        files[name].write_text(json.dumps({"categories": {c: row(v) for c, v in cats.items()}}))
    monkeypatch.setattr("sys.argv", ["results_table.py", f"Ours={files['l0']},{files['d0']}", f"Ours={files['l1']}",
                                     f"Ours={files['l2']}", f"B={files['b0']}", f"B={files['b1']}"])
    tool.main()
    lines = capsys.readouterr().out.splitlines()
    assert "| laptop | 5°5cm ↑ | 14.00 ± 4.00 | 3.00 ± 2.83 |" in lines      # stdev(10, 14, 18) = 4; (1, 5) 2.83
    assert "| drawer | 5°5cm ↑ | 2.00 | 5.00 ± 2.83 |" in lines
    # Ours: laptop has 3 seeds, drawer 1, so no std: (14 + 2) / 2; B: per-seed Averages 2 and 6
    assert "| Average | 5°5cm ↑ | 8.00 | 4.00 ± 2.83 |" in lines
