"""Assets: procedural generators and PartNet-Mobility import, checked in real SAPIEN with numbers."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from contactart_data.assets import (
    drive_joints,
    generate_instance,
    import_partnet,
    link_poses,
    list_assets,
    load_articulation,
    load_asset_meta,
    read_urdf,
    sample_params,
    sapien_link_poses,
)
from contactart_data.assets.mesh import link_mesh
from contactart_data.conventions import nocs
from contactart_data.conventions.categories import CATEGORIES
from contactart_data.errors import AssetError

SEEDS = range(16)
FULL_SEEDS = (0, 1, 2)  # posed NOCS/box checks in SAPIEN; every seed gets the rest-state checks
PARTNET_IDS = ("10211", "40147", "7310")
EXPECTED_ROLES = {
    "10211": {"link_0": "base", "link_1": "lid"},
    "40147": {"link_0": "door", "link_1": "drawer", "link_2": "base"},
    "7310": {"link_0": "door", "link_1": "base"},
}


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> dict[str, list[Path]]:
    root = tmp_path_factory.mktemp("assets")
    return {c: [generate_instance(c, s, root) for s in SEEDS] for c in CATEGORIES}


@pytest.fixture(scope="module")
def imported(partnet_dir, tmp_path_factory) -> dict[str, Path]:
    """The three shared objects imported into one folder, the three imports at once (threads; CoACD runs in
    subprocesses): ~330 s on this VM one decomposition at a time, 229 s two at a time within each import,
    215 s the three imports at once too (CoACD keeps both cores busy then: it is the work, not the waiting)."""
    from concurrent.futures import ThreadPoolExecutor

    root = tmp_path_factory.mktemp("partnet")
    with ThreadPoolExecutor(len(PARTNET_IDS)) as pool:
        return dict(zip(PARTNET_IDS, pool.map(lambda i: import_partnet(partnet_dir / i, root), PARTNET_IDS),
                        strict=True))


@pytest.fixture(scope="module")
def scene():
    sapien = pytest.importorskip("sapien")
    return sapien.Scene()  # physics only: no picture is taken, so no renderer cost


def _tree_digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _random_qpos(art, rng) -> np.ndarray:
    lim = np.array(art.get_qlimits(), dtype=np.float64).reshape(-1, 2)
    lim = np.where(np.isfinite(lim), lim, [0.0, 2 * np.pi])
    return lim[:, 0] + rng.uniform(0.2, 1.0, len(lim)) * (lim[:, 1] - lim[:, 0])


def _check_part_geometry(asset: Path, scene, rng, posed: bool) -> dict[str, float]:
    """NOCS in [0,1]^3 and tight boxes at rest, and at a random pose: the box posed from the metadata and our
    kinematics, the mesh posed by SAPIEN. Returns the measured extremes."""
    meta = load_asset_meta(asset)
    robot = read_urdf(asset / meta["urdf"])
    rest = link_poses(robot)
    states = [(rest, rest)]
    if posed:
        art = load_articulation(scene, asset / meta["urdf"])
        q = _random_qpos(art, rng)
        ours = link_poses(robot, {j.name: float(v) for j, v in zip(art.get_active_joints(), q, strict=True)})
        states.append((ours, sapien_link_poses(art, q)))
    worst = {"nocs_min": 1.0, "nocs_max": 0.0, "gap_max": 0.0, "outside_max": 0.0}
    for part in meta["parts"]:
        link = part["link"]
        mesh = link_mesh(robot, link, asset)
        np.testing.assert_allclose(part["rest_pose"], rest[link], atol=1e-8)
        center, extents = np.array(part["box"]["center"]), np.array(part["box"]["extents"])
        scale = part["nocs"]["scale"]
        assert scale == pytest.approx(np.linalg.norm(extents), rel=1e-8)
        samples, _ = trimesh.sample.sample_surface(mesh, 4000, seed=0)
        for meta_poses, sim_poses in states:
            pose = nocs.part_pose(meta_poses[link], np.array(part["rest_pose"]))
            pts = nocs.transform_points(np.concatenate([samples, mesh.vertices]), sim_poses[link])
            n = nocs.points_to_nocs(pts, center, scale, pose)
            worst["nocs_min"] = min(worst["nocs_min"], float(n.min()))
            worst["nocs_max"] = max(worst["nocs_max"], float(n.max()))
            assert n.min() >= -1e-4 and n.max() <= 1 + 1e-4, (asset.name, link, n.min(), n.max())
            # Box faces as planes of the posed corners: every vertex inside, every face within 1 mm of one.
            corners = nocs.pose_box(center, extents, pose)
            verts = nocs.transform_points(np.asarray(mesh.vertices), sim_poses[link])
            for face in nocs.BOX_FACES:
                a, b, d = corners[face[0]], corners[face[1]], corners[face[3]]
                normal = np.cross(d - a, b - a)
                normal /= np.linalg.norm(normal)
                if normal @ (a - corners.mean(axis=0)) < 0:
                    normal = -normal  # outward
                signed = (verts - a) @ normal
                worst["outside_max"] = max(worst["outside_max"], float(signed.max()))
                worst["gap_max"] = max(worst["gap_max"], float(-signed.max()))
                assert signed.max() <= 1e-5, (asset.name, link, "vertex outside its box", signed.max())
                assert -signed.max() <= 1e-3, (asset.name, link, "box face not touching", -signed.max())
    return worst


# ---------------------------------------------------------------------------------------------- procedural
@pytest.mark.parametrize("category", CATEGORIES)
def test_every_instance_loads_and_every_joint_reaches_its_range(generated, category):
    worst = 1.0
    for asset in generated[category]:
        reach = drive_joints(asset / "object.urdf")
        meta = load_asset_meta(asset)
        movable = [p["joint"]["name"] for p in meta["parts"] if p["joint"] and p["joint"]["type"] != "fixed"]
        assert sorted(reach) == sorted(movable)
        for joint, r in reach.items():
            worst = min(worst, r["open"], r["close"])
            assert r["open"] >= 0.95 and r["close"] >= 0.95, (asset.name, joint, r)
    print(f"{category}: min joint reach {worst:.6f}")


def test_drive_check_detects_a_jam(generated, tmp_path):
    # A drawer whose sibling carries a block in front of it must stop short: the check can fail.
    asset = next(a for a in generated["drawer"] if len(load_asset_meta(a)["parts"]) >= 3)
    broken = tmp_path / "jammed"
    shutil.copytree(asset, broken)
    urdf = (broken / "object.urdf").read_text()
    block = (
        '<collision><origin xyz="0.12 0 -0.2" rpy="0 0 0"/>'
        '<geometry><box size="0.05 0.5 0.3"/></geometry></collision>\n  </link>'
    )
    urdf = re.sub(
        r'(<link name="drawer_1">.*?)</link>', lambda m: m.group(1) + block, urdf, count=1, flags=re.S
    )
    (broken / "object.urdf").write_text(urdf)
    reach = drive_joints(broken / "object.urdf")
    assert reach["drawer_0_slide"]["open"] < 0.95, reach


@pytest.mark.parametrize("category", CATEGORIES)
def test_nocs_and_boxes(generated, scene, category):
    rng = np.random.default_rng(1)
    worst = {}
    for seed, asset in zip(SEEDS, generated[category], strict=True):
        w = _check_part_geometry(asset, scene, rng, posed=seed in FULL_SEEDS)
        worst = {k: (min if k == "nocs_min" else max)(worst.get(k, v), v) for k, v in w.items()}
    print(f"{category}: {worst}")


@pytest.mark.parametrize("category", CATEGORIES)
def test_sapien_link_poses_match_metadata_kinematics(generated, scene, category):
    rng = np.random.default_rng(2)
    for asset in generated[category][:4]:
        art = load_articulation(scene, asset / "object.urdf")
        q = _random_qpos(art, rng)
        robot = read_urdf(asset / "object.urdf")
        ours = link_poses(robot, {j.name: float(v) for j, v in zip(art.get_active_joints(), q, strict=True)})
        theirs = sapien_link_poses(art, q)
        for name, pose in ours.items():
            np.testing.assert_allclose(theirs[name], pose, atol=2e-5)


@pytest.mark.parametrize("category", CATEGORIES)
def test_metadata_parts_meshes_and_targets(generated, category):
    for asset in generated[category]:
        meta = load_asset_meta(asset)
        assert meta["category"] == category and meta["source"]["kind"] == "procedural"
        lo, hi = np.array(meta["bbox"]["min"]), np.array(meta["bbox"]["max"])
        np.testing.assert_allclose([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]], 0.0, atol=1e-6)
        robot = read_urdf(asset / "object.urdf")
        roles = {p["role"] for p in meta["parts"]}
        assert "base" in roles and roles - {"base"}
        for part in meta["parts"]:
            mesh = trimesh.load(asset / part["meshes"][0], force="mesh", skip_materials=True)
            mesh.merge_vertices()  # trimesh's OBJ reader splits vertices at material changes
            assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, (
                asset.name,
                part["link"],
            )
            assert len(robot.link(part["link"]).collisions) >= 1
            movable = part["joint"] is not None and part["joint"]["type"] != "fixed"
            assert (part["interaction_target"] is not None) == movable, (asset.name, part["link"])
            if movable:
                t = part["interaction_target"]
                # The grasp region lies on the part (inside its box) and the approach is a unit vector.
                c, e = np.array(part["box"]["center"]), np.array(part["box"]["extents"])
                assert np.all(np.abs(np.array(t["center"]) - c) <= e / 2 + 1e-6)
                assert np.linalg.norm(t["approach"]) == pytest.approx(1.0)
                assert part["joint"]["limits"][0] == 0.0 and part["joint"]["limits"][1] > 0.0


@pytest.mark.parametrize("category", CATEGORIES)
def test_seed_determinism_and_diversity(generated, tmp_path, category):
    again = generate_instance(category, 3, tmp_path)
    assert _tree_digest(again) == _tree_digest(generated[category][3])
    digests = {json.dumps(_tree_digest(a), sort_keys=True) for a in generated[category]}
    assert len(digests) == len(SEEDS)  # 16 distinct instances
    params = [sample_params(category, s) for s in SEEDS]
    shape_keys = [k for k in params[0] if "colour" not in k]
    assert len(shape_keys) >= 8, shape_keys
    assert len({json.dumps(p, sort_keys=True) for p in params}) == len(SEEDS)


def test_drawer_counts_span_one_to_four(generated):
    counts = {sample_params("drawer", s)["num_drawers"] for s in range(64)}
    assert counts == {1, 2, 3, 4}
    for asset in generated["drawer"]:
        meta = load_asset_meta(asset)
        assert len(meta["parts"]) - 1 == meta["source"]["params"]["num_drawers"]


def test_unknown_category_is_an_asset_error(tmp_path):
    with pytest.raises(AssetError, match="unknown category 'chair'"):
        generate_instance("chair", 0, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------- partnet
@pytest.mark.parametrize("pid", PARTNET_IDS)
def test_partnet_import_agrees_with_sapien(imported, partnet_dir, scene, pid):
    meta = load_asset_meta(imported[pid])
    assert meta["source"]["kind"] == "partnet" and meta["source"]["partnet_id"] == pid
    scale = meta["source"]["scale"]
    original = load_articulation(scene, partnet_dir / pid / "mobility.urdf")
    ours = load_articulation(scene, imported[pid] / meta["urdf"])
    joints = {
        p["joint"]["name"]: p["joint"] for p in meta["parts"] if p["joint"] and p["joint"]["type"] != "fixed"
    }
    assert [j.name for j in original.get_active_joints()] == [j.name for j in ours.get_active_joints()]
    assert sorted(joints) == sorted(j.name for j in original.get_active_joints())
    for j_orig, j_ours, lim_orig, lim_ours in zip(
        original.get_active_joints(),
        ours.get_active_joints(),
        original.get_qlimits(),
        ours.get_qlimits(),
        strict=True,
    ):
        factor = scale if j_orig.type == "prismatic" else 1.0
        assert j_orig.type == j_ours.type
        np.testing.assert_allclose(np.asarray(lim_ours), np.asarray(lim_orig) * factor, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(
            joints[j_orig.name]["limits"], np.asarray(lim_orig) * factor, rtol=1e-5, atol=1e-6
        )
    # Same motion: the imported object is the original, scaled and placed, at any joint values.
    transform = np.array(meta["source"]["transform"])
    rng = np.random.default_rng(3)
    q = _random_qpos(original, rng)
    q_ours = np.array(
        [
            v * (scale if j.type == "prismatic" else 1.0)
            for j, v in zip(original.get_active_joints(), q, strict=True)
        ]
    )
    a, b = sapien_link_poses(original, q), sapien_link_poses(ours, q_ours)
    for name in a:
        if name == original.get_root().name:
            continue  # the root link frame stays the identity; its (empty) geometry was moved instead
        want = a[name].copy()
        want[:3, 3] *= scale
        np.testing.assert_allclose(b[name], transform @ want, atol=1e-4)
    assert {p["link"]: p["role"] for p in meta["parts"]} == EXPECTED_ROLES[pid]
    reach = drive_joints(imported[pid] / meta["urdf"])
    assert min(min(r.values()) for r in reach.values()) >= 0.95, reach


def test_partnet_roles_come_from_semantics(imported, partnet_dir):
    for pid, asset in imported.items():
        labels = dict(
            line.split()[0::2]
            for line in (partnet_dir / pid / "semantics.txt").read_text().splitlines()
            if line.strip()
        )
        for part in load_asset_meta(asset)["parts"]:
            assert part["semantic"] == labels[part["link"]]


def test_partnet_canonical_frame(imported):
    micro = {p["role"]: p for p in load_asset_meta(imported["7310"])["parts"]}
    assert (
        micro["door"]["box"]["center"][0] > micro["base"]["box"]["center"][0]
    )  # the door is at the front (+x)
    assert abs(micro["door"]["joint"]["axis"][2]) == pytest.approx(1.0)  # side hinge: vertical axis
    cabinet = {p["role"]: p for p in load_asset_meta(imported["40147"])["parts"]}
    np.testing.assert_allclose(
        cabinet["drawer"]["joint"]["axis"], [1, 0, 0], atol=1e-6
    )  # drawers pull toward +x
    laptop = {p["role"]: p for p in load_asset_meta(imported["10211"])["parts"]}
    assert laptop["lid"]["joint"]["origin"][0] < 0  # hinge at the back
    assert laptop["lid"]["box"]["center"][2] > laptop["base"]["box"]["center"][2]  # closed: lid on top
    assert laptop["lid"]["box"]["extents"][2] < 0.03  # and flat
    for asset in imported.values():
        meta = load_asset_meta(asset)
        lo, hi = np.array(meta["bbox"]["min"]), np.array(meta["bbox"]["max"])
        np.testing.assert_allclose([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]], 0.0, atol=1e-6)
        for part in meta["parts"]:
            if part["joint"] and part["joint"]["type"] != "fixed":
                assert part["interaction_target"] is not None


@pytest.mark.parametrize("pid", PARTNET_IDS)
def test_partnet_nocs_and_boxes(imported, scene, pid):
    w = _check_part_geometry(imported[pid], scene, np.random.default_rng(4), posed=True)
    print(f"partnet {pid}: {w}")


def test_partnet_category_override(partnet_dir, tmp_path):
    out = import_partnet(partnet_dir / "7310", tmp_path, category="safe")
    assert out.name == "safe-pm7310" and load_asset_meta(out)["category"] == "safe"


def _broken_copy(partnet_dir: Path, tmp_path: Path, pid: str) -> Path:
    folder = tmp_path / "broken" / pid
    shutil.copytree(
        partnet_dir / pid, folder, ignore=shutil.ignore_patterns("images", "parts_render*", "point_sample")
    )
    return folder


def _no_movable(folder: Path) -> str:
    urdf = folder / "mobility.urdf"
    urdf.write_text(re.sub(r'type="(revolute|prismatic|continuous)"', 'type="fixed"', urdf.read_text()))
    return "no movable joint"


def _missing_mesh(folder: Path) -> str:
    (folder / "textured_objs" / "original-18.obj").unlink()
    return r"missing mesh .*original-18\.obj \(link link_0 visual\)"


def _unknown_category(folder: Path) -> str:
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "model_cat": "Chair"}))
    return r"unknown category 'Chair' in .*meta\.json; pass --category"


@pytest.mark.parametrize("breaker", [_missing_mesh, _no_movable, _unknown_category])
def test_broken_partnet_folder_errors_and_writes_nothing(partnet_dir, tmp_path, breaker):
    folder = _broken_copy(partnet_dir, tmp_path, "7310")
    message = breaker(folder)
    out = tmp_path / "out"
    with pytest.raises(AssetError, match=message) as info:
        import_partnet(folder, out)
    assert "\n" not in str(info.value)
    assert not out.exists()
    # Through the CLI: one 'error:' line, exit code 2, still nothing written.
    from contactart_data.cli import main

    result = CliRunner().invoke(main, ["assets", "import", str(folder), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert re.search(message, result.output) and "error: " in result.output
    assert not out.exists()


def test_cli_generate_import_list(partnet_dir, tmp_path):
    from contactart_data.cli import main

    runner = CliRunner()
    out = tmp_path / "assets"
    result = runner.invoke(
        main, ["assets", "generate", "--category", "safe", "--count", "2", "--seed", "7", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(main, ["assets", "import", str(partnet_dir / "10211"), "--out", str(out), "--jobs", "0"])
    assert result.exit_code == 2 and "--jobs" in result.output, result.output
    result = runner.invoke(main, ["assets", "import", str(partnet_dir / "10211"), "--out", str(out), "--jobs", "2"])
    assert result.exit_code == 0, result.output
    assert [m["id"] for m in list_assets(out)] == ["laptop-pm10211", "safe-0007", "safe-0008"]
    result = runner.invoke(main, ["assets", "list", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "safe-0008" in result.output and "door_hinge" in result.output
    # An 80-column terminal: every category and id whole on its row (the other cells fold, none ends in '…').
    result = runner.invoke(main, ["assets", "list", str(out)], env={"COLUMNS": "80"})
    lines = result.output.splitlines()
    assert result.exit_code == 0 and max(map(len, lines)) <= 80 and "…" not in result.output, result.output
    for meta in list_assets(out):
        assert any(f" {meta['category']} " in ln and f" {meta['id']} " in ln for ln in lines), (meta["id"], result.output)
    for verb in ("generate", "import", "list"):
        help_text = runner.invoke(main, ["assets", verb, "--help"]).output
        assert "Examples:" in help_text and "contactart assets " + verb in help_text


def test_failed_write_leaves_nothing_and_keeps_the_old_folder(tmp_path, monkeypatch):
    import contactart_data.assets.procedural as procedural

    def broken(*args, **kwargs):
        raise AssetError("simulated failure while describing")

    out = tmp_path / "new"
    monkeypatch.setattr(procedural, "describe", broken)
    with pytest.raises(AssetError, match="simulated"):
        generate_instance("safe", 1, out)
    assert not out.exists()
    monkeypatch.undo()
    first = generate_instance("safe", 1, tmp_path / "old")
    before = _tree_digest(first)
    monkeypatch.setattr(procedural, "describe", broken)
    with pytest.raises(AssetError):
        generate_instance("safe", 1, tmp_path / "old")
    assert _tree_digest(first) == before
    assert sorted(p.name for p in (tmp_path / "old").iterdir()) == ["safe-0001"]
    with pytest.raises(AssetError, match="seed must be >= 0"):
        generate_instance("safe", -1, tmp_path / "old")


def test_same_bytes_in_a_fresh_process(generated, tmp_path):
    # Hash seeds and import order differ between processes; the files must not.
    import subprocess
    import sys

    code = f"from contactart_data.assets import generate_instance; generate_instance('drawer', 2, {str(tmp_path)!r})"
    subprocess.run([sys.executable, "-c", code], check=True, env={"PYTHONHASHSEED": "123", "PATH": ""})
    assert _tree_digest(tmp_path / "drawer-0002") == _tree_digest(generated["drawer"][2])


def test_schema_rejects_bad_metadata(generated, tmp_path):
    from contactart_data.assets import validate_meta

    meta = load_asset_meta(generated["safe"][0])
    bad = json.loads(json.dumps(meta))
    bad["parts"][1]["role"] = "wheel"
    with pytest.raises(AssetError, match="parts/1/role"):
        validate_meta(bad)
    bad = json.loads(json.dumps(meta))
    del bad["parts"][0]["nocs"]
    with pytest.raises(AssetError, match="nocs"):
        validate_meta(bad)
    (tmp_path / "meta.json").write_text(json.dumps(bad))
    with pytest.raises(AssetError, match="asset metadata invalid"):
        load_asset_meta(tmp_path)
    (tmp_path / "empty").mkdir()
    assert list_assets(tmp_path / "empty") == []  # a folder without assets is not an error


def test_partnet_continuous_joint(partnet_dir, tmp_path, scene):
    folder = _broken_copy(partnet_dir, tmp_path, "7310")
    urdf = folder / "mobility.urdf"
    text = urdf.read_text().replace('type="revolute"', 'type="continuous"')
    urdf.write_text(re.sub(r"<limit [^>]*/>", "", text))
    meta = load_asset_meta(import_partnet(folder, tmp_path / "out"))
    door = next(p for p in meta["parts"] if p["role"] == "door")
    assert (
        door["joint"]["type"] == "continuous"
        and door["joint"]["limits"] is None
        and door["joint"]["rest"] == 0.0
    )
    art = load_articulation(scene, tmp_path / "out" / meta["id"] / meta["urdf"])
    assert not np.isfinite(np.asarray(art.get_qlimits())).any()


# -- part slots (conventions.slots) ------------------------------------------------------------------------


@pytest.mark.parametrize("category", CATEGORIES)
def test_every_generated_instance_maps_to_slots(generated, category):
    from contactart_data.conventions.slots import part_slots, slot_names

    names = slot_names(category)
    role_of = {"base": "base", "body": "base", "lid": "lid", "door": "door", "pedal": "pedal"}
    for folder in generated[category]:
        meta = load_asset_meta(folder)
        slots = part_slots(meta)
        assert sorted(slots) == sorted(p["link"] for p in meta["parts"])  # every part has a slot ...
        assert len(set(slots.values())) == len(slots)  # ... of its own
        parts = {p["link"]: p for p in meta["parts"]}
        for link, slot in slots.items():
            want = "drawer" if names[slot].startswith("drawer_") else role_of[names[slot]]
            assert parts[link]["role"] == want, (meta["id"], link, names[slot])
        # drawers: drawer_0 is the lowest, heights strictly increase with the slot index
        drawers = sorted((slot, parts[link]["box"]["center"][2]) for link, slot in slots.items()
                         if names[slot].startswith("drawer_"))
        if category == "drawer":
            assert [s for s, _ in drawers] == list(range(1, 1 + len(drawers)))
            heights = [z for _, z in drawers]
            assert heights == sorted(heights) and len(set(heights)) == len(heights), (meta["id"], heights)
    if category in ("drawer", "trashcan"):  # the optional parts occur among the 16
        used = {names[s] for f in generated[category] for s in part_slots(load_asset_meta(f)).values()}
        assert {"drawer_3" if category == "drawer" else "pedal"} <= used


def test_partnet_objects_map_to_slots(imported):
    from contactart_data.conventions.slots import part_slots, slot_names

    got = {}
    for pid, folder in imported.items():
        meta = load_asset_meta(folder)
        got[pid] = {link: slot_names(meta["category"])[s] for link, s in part_slots(meta).items()}
    assert got == {"10211": {"link_0": "base", "link_1": "lid"},
                   "40147": {"link_0": "door", "link_1": "drawer_0", "link_2": "body"},
                   "7310": {"link_0": "door", "link_1": "body"}}


def test_partnet_part_without_a_slot_fails_at_import(partnet_dir, tmp_path):
    # A microwave imported as a laptop: its door has no laptop slot. One line naming the part; nothing written.
    with pytest.raises(AssetError) as err:
        import_partnet(partnet_dir / "7310", tmp_path, category="laptop")
    message = str(err.value)
    assert "\n" not in message and "part 'link_0' has role 'door', which no laptop slot takes" in message
    assert list(tmp_path.iterdir()) == []
    from contactart_data.cli import main

    result = CliRunner().invoke(main, ["assets", "import", str(partnet_dir / "7310"), "--out", str(tmp_path),
                                       "--category", "laptop"])
    assert result.exit_code == 2 and "which no laptop slot takes" in result.output


def test_slot_rules_name_the_offending_part():
    from contactart_data.conventions.slots import part_slots

    def meta(category, parts):
        return {"id": "x-1", "category": category,
                "parts": [{"link": n, "role": r, "box": {"center": [0, 0, z]}} for n, r, z in parts]}

    with pytest.raises(AssetError, match="parts 'a' and 'b' both map to slot 'door'"):
        part_slots(meta("safe", [("base", "base", 0), ("a", "door", 0), ("b", "door", 0)]))
    with pytest.raises(AssetError, match="part 'd4' is drawer 5 from the bottom"):
        part_slots(meta("drawer", [("base", "base", 0)] + [(f"d{i}", "drawer", i) for i in range(5)]))
    with pytest.raises(AssetError, match="part 'h' has role 'handle'"):
        part_slots(meta("laptop", [("base", "base", 0), ("h", "handle", 0)]))
    # drawers are ordered by height, not by link name
    assert part_slots(meta("drawer", [("base", "base", 0), ("top", "drawer", 0.5), ("low", "drawer", 0.1)])) == {
        "base": 0, "low": 1, "top": 2}
