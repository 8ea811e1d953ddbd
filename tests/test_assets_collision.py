"""Collision geometry: CoACD decomposition at import (hollow, deterministic, cached), the collision-to-visual
fidelity stored in the metadata, procedural cylinders that collide as themselves, and the hand's colliders."""

from __future__ import annotations

import json
import threading
import time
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


def _open_box_mesh(lo=(-0.5, -0.5, 0.0), hi=(0.5, 0.5, 0.8), wall: float = WALL) -> trimesh.Trimesh:
    """An open-top box as one watertight surface: outer bottom and walls, the rim, inner walls and floor. Manifold,
    so CoACD skips its remeshing: 14 pieces in ~9 s (the same box as five overlapping slabs took ~140 s: the
    shared PartNet objects and the side-by-side test below exercise the remeshing path)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi

    def ring(a0, b0, a1, b1, z):
        return [(a0, b0, z), (a1, b0, z), (a1, b1, z), (a0, b1, z)]

    vertices = np.array(ring(x0, y0, x1, y1, z0) + ring(x0, y0, x1, y1, z1)
                        + ring(x0 + wall, y0 + wall, x1 - wall, y1 - wall, z1)
                        + ring(x0 + wall, y0 + wall, x1 - wall, y1 - wall, z0 + wall))
    outer_bottom, outer_top, inner_top, inner_bottom = 0, 4, 8, 12
    quads = [(0, 3, 2, 1), (12, 13, 14, 15)]  # outer bottom, inner floor
    for i in range(4):
        j = (i + 1) % 4
        quads += [(outer_bottom + i, outer_bottom + j, outer_top + j, outer_top + i),  # outer wall
                  (outer_top + i, outer_top + j, inner_top + j, inner_top + i),  # rim
                  (inner_top + i, inner_top + j, inner_bottom + j, inner_bottom + i)]  # inner wall
    mesh = trimesh.Trimesh(vertices, [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))])
    mesh.fix_normals()
    return mesh


def _write_safe(folder: Path, name: str, body_visuals: list[str], body_collision: str, hinge_y: float) -> Path:
    """mobility.urdf, semantics.txt and meta.json of a PartNet-like safe in `folder`, whose textured_objs/ holds
    the body's meshes and door.obj: the body (link_1, fixed) with these visual meshes and one collision mesh, the
    door (link_0) on a vertical hinge at (-0.55, hinge_y, 0)."""
    mesh = '<geometry><mesh filename="textured_objs/{}.obj"/></geometry>'
    visuals = "\n".join(f'    <visual><origin xyz="0 0 0"/>{mesh.format(v)}</visual>' for v in body_visuals)
    (folder / "mobility.urdf").write_text(f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="base"/>
  <link name="link_1">
{visuals}
    <collision><origin xyz="0 0 0"/>{mesh.format(body_collision)}</collision>
  </link>
  <joint name="joint_1" type="fixed"><parent link="base"/><child link="link_1"/></joint>
  <link name="link_0">
    <visual><origin xyz="0 0 0"/>{mesh.format("door")}</visual>
    <collision><origin xyz="0 0 0"/>{mesh.format("door")}</collision>
  </link>
  <joint name="joint_0" type="revolute">
    <origin xyz="-0.55 {hinge_y:g} 0"/><axis xyz="0 0 -1"/><parent link="link_1"/><child link="link_0"/>
    <limit lower="0" upper="1.57"/>
  </joint>
</robot>
""")
    (folder / "semantics.txt").write_text("link_0 hinge door\nlink_1 static body\n")
    (folder / "meta.json").write_text(json.dumps({"model_cat": "Safe"}))
    return folder


def open_box_object(folder: Path) -> Path:
    """A PartNet-Mobility-like folder: the body is an open-top box (floor and four walls in one mesh, which
    SAPIEN would collide as one solid hull), the door a plate on its front on a vertical hinge."""
    (folder / "textured_objs").mkdir(parents=True)
    h = 0.8
    _open_box_mesh(hi=(0.5, 0.5, h)).export(folder / "textured_objs" / "body.obj")
    _slab([0.0, 0.0, 0.0], [WALL, 1.0, h]).export(folder / "textured_objs" / "door.obj")
    return _write_safe(folder, "open_box", ["body"], "body", -0.5)


@pytest.fixture(scope="module")
def open_box(tmp_path_factory) -> Path:
    return open_box_object(tmp_path_factory.mktemp("openbox") / "9001")


@pytest.fixture(scope="module")
def open_box_imported(open_box, tmp_path_factory) -> tuple[Path, list[str], Path, list[str]]:
    """The open box imported twice with CoACD, side by side in two threads, each import's decomposition started
    only once both have reached theirs (a barrier), so each computed its pieces with no cache to find (the
    session's shared cache does not hold the box yet, and keeps it after); returns (folder, `what` of each
    decomposition) of both. The hollow-collision test collides the first, and its `collision="original"`
    import, which decomposes too (the volume reference), finds the pieces in the shared cache; the determinism
    test compares the two. Two CoACD runs of the box in all, at once (~9 s each, the box being one manifold
    surface)."""
    from concurrent.futures import ThreadPoolExecutor

    barrier = threading.Barrier(2, timeout=900)
    calls: dict[str, list[str]] = {"first": [], "second": []}
    importing = threading.local()  # which import the thread running a decomposition works for
    real_decomposed, real_decompose = partnet_mod._decomposed, partnet_mod.decompose

    def decomposed(mesh, tmp, previous, what):
        importing.name = next(name for name in calls if f"openbox-{name}" in str(tmp))
        return real_decomposed(mesh, tmp, previous, what)

    def side_by_side(*args, **kw):
        calls[importing.name].append(kw.get("what"))
        barrier.wait()  # both imports found no cache: the two runs are independent
        return real_decompose(*args, **kw)

    def run(name: str) -> tuple[Path, list[str]]:
        folder = import_partnet(open_box, tmp_path_factory.mktemp(f"openbox-{name}") / "a", collision="coacd")
        return folder, calls[name]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(partnet_mod, "_decomposed", decomposed)
        mp.setattr(partnet_mod, "decompose", side_by_side)
        with ThreadPoolExecutor(2) as pool:
            first, second = pool.map(run, ["first", "second"])
    return (*first, *second)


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
    coacd = open_box_imported[0]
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
    first, first_calls, fresh, fresh_calls = open_box_imported
    body = "visual 0 of link link_1 (textured_objs/body.obj)"
    # the body, in each import; the door plate is convex, collided as it is
    assert first_calls == [body] and fresh_calls == [body], (first_calls, fresh_calls)
    calls = _count_decompositions(monkeypatch)
    pieces = {p.relative_to(first): p.read_bytes() for p in sorted((first / "collision").rglob("*.obj"))}
    assert pieces
    again = import_partnet(open_box, first.parent)  # the same folder: its cache
    assert calls == [], "a second import ran CoACD again"
    assert {p.relative_to(again): p.read_bytes() for p in sorted((again / "collision").rglob("*.obj"))} == pieces
    # The other import ran CoACD at the same time with no cache (the fixture's barrier): the same pieces (seeded).
    assert {p.relative_to(fresh): p.read_bytes() for p in sorted((fresh / "collision").rglob("*.obj"))} == pieces
    urdf = (fresh / "object.urdf").read_text()
    assert "textured_objs/body.obj" not in urdf.split("<collision>")[1] and "collision/" in urdf
    with pytest.raises(AssetError, match="unknown collision method 'vhacd'"):
        import_partnet(open_box, tmp_path / "c", collision="vhacd")


def _l_prism(x0: float, z0: float, arm: float = 0.3, bar: float = 0.05, height: float = 0.4,
             depth: float = 0.6) -> trimesh.Trimesh:
    """A watertight L-shaped bracket (an L in the xz-plane extruded along y): concave, and manifold, so CoACD
    skips its remeshing and splits it in ~2 s."""
    poly = np.array([(0, 0), (arm, 0), (arm, bar), (bar, bar), (bar, height), (0, height)]) + (x0, z0)
    n = len(poly)
    vertices = np.array([(x, y, z) for y in (-depth / 2, depth / 2) for x, z in poly])
    faces = [(0, i, i + 1) for i in range(1, n - 1)] + [(n, n + i + 1, n + i) for i in range(1, n - 1)]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, n + j), (i, n + j, n + i)]
    mesh = trimesh.Trimesh(vertices, faces)
    mesh.fix_normals()
    return mesh


def _two_concave_object(folder: Path) -> Path:
    """A PartNet-like safe whose body has two concave visual meshes (L-shaped brackets) and a convex door plate."""
    (folder / "textured_objs").mkdir(parents=True)
    # Left: two overlapping slabs, not manifold, so CoACD remeshes it first (~20 s), as it does PartNet's meshes;
    # right: a watertight L (~2 s). Both paths must give the same pieces in any order.
    trimesh.util.concatenate([_slab([-0.5, -0.3, 0.0], [-0.2, 0.3, 0.05]),
                              _slab([-0.5, -0.3, 0.0], [-0.45, 0.3, 0.4])]).export(folder / "textured_objs" / "left.obj")
    _l_prism(0.2, 0.3).export(folder / "textured_objs" / "right.obj")
    _slab([0.0, 0.0, 0.0], [WALL, 0.6, 0.7]).export(folder / "textured_objs" / "door.obj")
    return _write_safe(folder, "brackets", ["left", "right"], "left", -0.3)


def test_decompositions_side_by_side_give_the_same_asset(tmp_path, monkeypatch):
    """`jobs=2` runs an import's CoACD runs at once (both brackets here), `jobs=1` one after the other; the two
    assets are byte for byte the same, and progress is reported once per decomposed mesh. The two imports run at
    the same time (threads), each computing its own pieces."""
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.delenv(partnet_mod.SHARED_CACHE_ENV, raising=False)  # each import computes its own pieces
    source = _two_concave_object(tmp_path / "src" / "9002")
    runs: dict[int, list[tuple[float, float]]] = {1: [], 2: []}  # per import: (start, end) of each CoACD run
    importing = threading.local()
    real_decomposed, real_decompose = partnet_mod._decomposed, partnet_mod.decompose

    def decomposed(mesh, tmp, previous, what):
        importing.jobs = 1 if "jobs1" in str(tmp) else 2
        return real_decomposed(mesh, tmp, previous, what)

    def timed(*args, **kw):
        start = time.monotonic()
        try:
            return real_decompose(*args, **kw)
        finally:
            runs[importing.jobs].append((start, time.monotonic()))

    monkeypatch.setattr(partnet_mod, "_decomposed", decomposed)
    monkeypatch.setattr(partnet_mod, "decompose", timed)
    progress: dict[int, list] = {1: [], 2: []}

    def run(jobs: int) -> Path:
        return import_partnet(source, tmp_path / f"jobs{jobs}", jobs=jobs,
                              on_link=lambda done, total, link: progress[jobs].append((done, total, link)))

    with ThreadPoolExecutor(2) as pool:
        assets = dict(zip((1, 2), pool.map(run, (1, 2)), strict=True))
    (a1, b1), (a2, b2) = (sorted(runs[jobs]) for jobs in (1, 2))
    assert b1[0] >= a1[1], runs[1]  # jobs=1: the second run started after the first ended
    assert b2[0] < a2[1], runs[2]  # jobs=2: both ran at once
    assert progress[1] == progress[2] == [(1, 2, "link_1"), (2, 2, "link_1")]

    def files(folder: Path) -> dict[str, bytes]:
        return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}

    one, two = files(assets[1]), files(assets[2])
    assert len([f for f in one if f.startswith("collision/") and f.endswith(".obj")]) >= 4  # 2+ pieces each
    assert one == two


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
