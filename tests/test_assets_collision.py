"""Collision geometry: CoACD decomposition at import (hollow, deterministic, cached), the collision-to-visual
fidelity stored in the metadata, procedural cylinders that collide as themselves, and the hand's colliders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from contactart_data.assets import (
    generate_instance,
    import_partnet,
    load_articulation,
    load_asset_meta,
    read_urdf,
)
from contactart_data.assets import partnet as partnet_mod
from contactart_data.assets.fidelity import asset_fidelity
from contactart_data.assets.urdf import Geom, urdf_text
from contactart_data.conventions.categories import CATEGORIES
from contactart_data.conventions.frames import make_pose
from contactart_data.errors import AssetError

WALL = 0.05  # PartNet units; the importer scales the 1.0 x 1.0 x 0.8 box to 0.5 m: walls of 2.5 cm


def _slab(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=make_pose(translation=(lo + hi) / 2))


def open_box_object(folder: Path) -> Path:
    """A PartNet-Mobility-like folder: the body is an open-top box (floor and four walls in one mesh, which
    SAPIEN would collide as one solid hull), the door a plate on its front on a vertical hinge."""
    (folder / "textured_objs").mkdir(parents=True)
    h = 0.8
    body = trimesh.util.concatenate([
        _slab([-0.5, -0.5, 0.0], [0.5, 0.5, WALL]),  # floor
        _slab([-0.5, -0.5, WALL], [-0.5 + WALL, 0.5, h]), _slab([0.5 - WALL, -0.5, WALL], [0.5, 0.5, h]),
        _slab([-0.5 + WALL, -0.5, WALL], [0.5 - WALL, -0.5 + WALL, h]),
        _slab([-0.5 + WALL, 0.5 - WALL, WALL], [0.5 - WALL, 0.5, h]),
    ])
    body.export(folder / "textured_objs" / "body.obj")
    _slab([0.0, 0.0, 0.0], [WALL, 1.0, h]).export(folder / "textured_objs" / "door.obj")
    mesh = '<geometry><mesh filename="textured_objs/{}.obj"/></geometry>'
    (folder / "mobility.urdf").write_text(f"""<?xml version="1.0"?>
<robot name="open_box">
  <link name="base"/>
  <link name="link_1">
    <visual><origin xyz="0 0 0"/>{mesh.format("body")}</visual>
    <collision><origin xyz="0 0 0"/>{mesh.format("body")}</collision>
  </link>
  <joint name="joint_1" type="fixed"><parent link="base"/><child link="link_1"/></joint>
  <link name="link_0">
    <visual><origin xyz="0 0 0"/>{mesh.format("door")}</visual>
    <collision><origin xyz="0 0 0"/>{mesh.format("door")}</collision>
  </link>
  <joint name="joint_0" type="revolute">
    <origin xyz="-0.55 -0.5 0"/><axis xyz="0 0 -1"/><parent link="link_1"/><child link="link_0"/>
    <limit lower="0" upper="1.57"/>
  </joint>
</robot>
""")
    (folder / "semantics.txt").write_text("link_0 hinge door\nlink_1 static body\n")
    (folder / "meta.json").write_text(json.dumps({"model_cat": "Safe"}))
    return folder


@pytest.fixture(scope="module")
def open_box(tmp_path_factory) -> Path:
    return open_box_object(tmp_path_factory.mktemp("openbox") / "9001")


@pytest.fixture(scope="module")
def open_box_imported(open_box, tmp_path_factory) -> tuple[Path, list[str]]:
    """The open box imported once with CoACD (one run: ~140 s on this VM; the session's shared cache does not
    hold it yet, and keeps it after), and the `what` of every decomposition that import ran. The hollow-collision
    test collides it, and its `collision="original"` import, which decomposes too (the volume reference), finds
    the pieces in the shared cache; the determinism test compares a second decomposition, without any cache,
    with it. Two CoACD runs of the box in all; each test decomposing on its own took four (~9 min)."""
    with pytest.MonkeyPatch.context() as mp:
        calls = _count_decompositions(mp)
        folder = import_partnet(open_box, tmp_path_factory.mktemp("openbox-coacd") / "a", collision="coacd")
    return folder, calls


def _count_decompositions(mp: pytest.MonkeyPatch) -> list[str]:
    """Wrap the importer's `decompose` so that each CoACD run appends its `what` to the returned list."""
    calls: list[str] = []
    real = partnet_mod.decompose

    def counting(*args, **kw):
        calls.append(kw.get("what"))
        return real(*args, **kw)

    mp.setattr(partnet_mod, "decompose", counting)
    return calls


def _probe_rest_height(asset: Path) -> float:
    """Drop a 2 cm sphere from 5 cm above the rim into the middle of the box; where it comes to rest (z, m)."""
    import sapien

    scene = sapien.Scene()
    scene.set_timestep(1 / 240)
    meta = load_asset_meta(asset)
    load_articulation(scene, asset / meta["urdf"])
    builder = scene.create_actor_builder()
    builder.add_sphere_collision(radius=0.02)
    probe = builder.build(name="probe")
    top = meta["bbox"]["max"][2]
    body = next(p for p in meta["parts"] if p["role"] == "base")
    cx, cy = body["box"]["center"][:2]
    probe.set_pose(sapien.Pose([cx, cy, top + 0.05]))
    for _ in range(480):
        scene.step()
    return float(probe.get_pose().p[2])


def test_open_box_collides_hollow_after_decomposition(open_box, open_box_imported, tmp_path):
    coacd, _ = open_box_imported
    original = import_partnet(open_box, tmp_path / "original", collision="original")
    floor = WALL * 0.5 / 1.0  # the floor's top in metres (scale 0.5 m per PartNet unit)
    rim = load_asset_meta(coacd)["bbox"]["max"][2]
    inside, on_hull = _probe_rest_height(coacd), _probe_rest_height(original)
    print(f"probe rests at {inside:.4f} m (coacd) and {on_hull:.4f} m (original); floor {floor}, rim {rim}")
    assert inside == pytest.approx(floor + 0.02, abs=0.006)  # on the inner floor
    assert on_hull == pytest.approx(rim + 0.02, abs=0.006)  # the hull closes the opening
    # The metadata says which geometry physics uses, and how far it is from what the labels see.
    meta_c, meta_o = load_asset_meta(coacd), load_asset_meta(original)
    assert meta_c["collision"]["method"] == "coacd" and meta_o["collision"]["method"] == "original"
    body_c, body_o = meta_c["collision"]["fidelity"]["link_1"], meta_o["collision"]["fidelity"]["link_1"]
    assert body_c["pieces"] >= 5 and body_c["p95"] <= 0.006 and 0.8 <= body_c["volume_ratio"] <= 1.3, body_c
    assert body_o["pieces"] == 1 and body_o["max"] >= 0.1 and body_o["volume_ratio"] >= 3.0, body_o


def test_decomposition_is_cached_and_deterministic(open_box, open_box_imported, tmp_path, monkeypatch):
    monkeypatch.delenv(partnet_mod.SHARED_CACHE_ENV, raising=False)
    first, first_calls = open_box_imported
    assert len(first_calls) == 1, first_calls  # the body; the door plate is convex, collided as it is
    calls = _count_decompositions(monkeypatch)
    pieces = {p.relative_to(first): p.read_bytes() for p in sorted((first / "collision").rglob("*.obj"))}
    assert pieces
    again = import_partnet(open_box, first.parent)  # the same folder: its cache
    assert calls == [], "a second import ran CoACD again"
    assert {p.relative_to(again): p.read_bytes() for p in sorted((again / "collision").rglob("*.obj"))} == pieces
    fresh = import_partnet(open_box, tmp_path / "b")  # no cache: CoACD again, the same pieces (seeded)
    assert len(calls) == 1
    assert {p.relative_to(fresh): p.read_bytes() for p in sorted((fresh / "collision").rglob("*.obj"))} == pieces
    urdf = (fresh / "object.urdf").read_text()
    assert "textured_objs/body.obj" not in urdf.split("<collision>")[1] and "collision/" in urdf
    with pytest.raises(AssetError, match="unknown collision method 'vhacd'"):
        import_partnet(open_box, tmp_path / "c", collision="vhacd")


def test_shared_partnet_objects_meet_the_fidelity_goal(partnet_dir, tmp_path):
    """Collision-to-visual p95 <= 5 mm on every link of the three shared objects; the microwave's bowed
    handle (its door) no longer collides as one hull (PartNet's own collision meshes: p95 11 mm there)."""
    for pid in ("10211", "40147", "7310"):
        col = load_asset_meta(import_partnet(partnet_dir / pid, tmp_path))["collision"]
        assert col["method"] == "coacd"
        for link, f in col["fidelity"].items():
            original = col["params"]["original_fidelity"][link]
            print(pid, link, f["p95"], f["max"], "original", original["p95"], original["max"])
            assert f["p95"] is not None and f["p95"] <= 0.005, (pid, link, f)
    door = col["fidelity"]["link_0"]
    assert col["params"]["original_fidelity"]["link_0"]["p95"] > 0.008 and door["p95"] <= 0.005


@pytest.mark.parametrize("category", CATEGORIES)
def test_procedural_collisions_follow_the_visual_surface(category, tmp_path):
    """Boxes collide as the box prims, cylinders as their own mesh: the collision surface lies on the visual
    one (max <= 1 um) with the same volume. A cylinder's bounding box (generator version 1) does not."""
    for seed in (0, 1, 2, 5):
        folder = generate_instance(category, seed, tmp_path)
        for link, f in load_asset_meta(folder)["collision"]["fidelity"].items():
            assert f["max"] <= 1e-6 and f["volume_ratio"] == pytest.approx(1.0, abs=1e-3), (seed, link, f)
    robot = read_urdf(folder / "object.urdf")
    cylinders = [(link, g) for link in robot.links for g in link.collisions if g.kind == "mesh"]
    if not cylinders:
        return
    link, geom = cylinders[0]
    mesh = trimesh.load(folder / geom.filename, force="mesh")
    lo, hi = mesh.bounds
    link.collisions[link.collisions.index(geom)] = Geom("box", make_pose(translation=(lo + hi) / 2), hi - lo)
    (folder / "object.urdf").write_text(urdf_text(robot))
    boxed = asset_fidelity(read_urdf(folder / "object.urdf"), folder)[link.name]
    radius = float(min(hi - lo)) / 2
    assert boxed["max"] > 0.3 * (np.sqrt(2) - 1) * radius, boxed


def test_hand_colliders_follow_the_hand_mesh():
    from contactart_data.hand.sim_hand import collider_fidelity

    fid = collider_fidelity()
    print({k: round(1000 * v["p95"], 1) for k, v in fid.items()})
    assert len(fid) == 16
    assert fid["wrist"]["p95"] <= 0.005 and fid["wrist"]["max"] <= 0.015, fid["wrist"]  # the palm hull
    assert all(v["p95"] <= 0.007 for v in fid.values()), fid
