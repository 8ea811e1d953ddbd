"""Shared fixtures: one SAPIEN renderer per test session, the shared data folder, temporary stores."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from prerequisites import missing

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CONTACTART_SHARED", REPO.parent / "shared"))
PARTNET = SHARED / "data" / "partnet_mobility"
HAND_VIDEO = SHARED / "data" / "hand_video" / "hand_clip.mp4"


# `make test` runs two pytest-xdist workers with --dist loadgroup; each test is put in a group here. A module's
# tests stay together (its module fixtures, a Ray head or an S3 server, start once), and every test that uses
# the shared PartNet objects runs in one worker, after the same CoACD cache: each of their meshes is then
# decomposed once (~4 min with both cores) and not twice at once in two workers.
PARTNET_GROUP = "partnet"


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group"):
            continue
        group = PARTNET_GROUP if "partnet_dir" in getattr(item, "fixturenames", ()) else item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session", autouse=True)
def coacd_cache(tmp_path_factory):
    """One CoACD cache for the session (assets.partnet.SHARED_CACHE_ENV): each shared PartNet mesh is
    decomposed once, however many tests import it into fresh folders. A cache folder already named by the
    environment is used instead (a developer's, kept between runs)."""
    from contactart_data.assets.partnet import SHARED_CACHE_ENV

    old = os.environ.get(SHARED_CACHE_ENV)
    if old:
        yield Path(old)
        return
    if os.environ.get("PYTEST_XDIST_WORKER"):  # one cache for all workers: their common temp folder
        folder = tmp_path_factory.getbasetemp().parent / "coacd-cache"
        folder.mkdir(exist_ok=True)
        os.environ[SHARED_CACHE_ENV] = str(folder)
    else:
        os.environ[SHARED_CACHE_ENV] = str(tmp_path_factory.mktemp("coacd-cache"))
    yield Path(os.environ[SHARED_CACHE_ENV])
    if old is None:
        os.environ.pop(SHARED_CACHE_ENV, None)
    else:
        os.environ[SHARED_CACHE_ENV] = old


@pytest.fixture(scope="session")
def renderer():
    """One SapienRenderer for the whole session: lavapipe's first frame costs 6-25 s, later scenes ~0.1 s."""
    from contactart_data.sim import shared_renderer

    return shared_renderer()


@pytest.fixture(scope="session")
def partnet_dir() -> Path:
    """The shared PartNet-Mobility objects, or a skip naming what is missing (a failure under CI=true)."""
    if not PARTNET.is_dir():
        missing(f"shared PartNet-Mobility data not found at {PARTNET} (needs ../shared beside the checkout)")
    return PARTNET


@pytest.fixture(scope="session")
def hand_video() -> Path:
    """The shared hand video, or a skip naming what is missing (a failure under CI=true)."""
    if not HAND_VIDEO.is_file():
        missing(f"shared hand video not found at {HAND_VIDEO} (needs ../shared beside the checkout)")
    return HAND_VIDEO


# The store `small_dataset` builds: what `contactart run` makes of this recipe (recipe/run.py), kept small.
SMALL_RECIPE = {
    "name": "small",
    "description": "test fixture: 2 categories x 1 instance x 1 scripted episode, 2 views at 160x120 with D415 stereo",
    "seed": 0,
    "assets": {"categories": ["laptop", "microwave"], "instances": 1},
    "record": {"operator": "scripted", "episodes_per_instance": 1, "fps": 5},
    # stereo_width 212: the quickstart's half-resolution IR pair (424 for 320 wide), halved again for 160.
    "render": {"views": 2, "width": 160, "height": 120, "stereo": "d415", "stereo_width": 212,
               "cameras": "hemisphere"},
    "label": {"threshold": 0.005, "points": 256, "depth": "stereo", "surface_samples": 4096},
    "split": {"seed": 0},
    "tag": "v1",
}


def _tree_state(path: Path) -> list[tuple[str, int, int]]:
    return sorted((str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in path.rglob("*") if p.is_file())


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Iterator[Path]:
    """A small but complete store, built once per session by the library calls of `contactart run`
    (load_recipe + run_recipe of SMALL_RECIPE): laptop and microwave, 1 instance and 1 scripted episode each
    (fps 5: 20-23 frames), assets bundled, sim arrays with contacts and hand_qpos, 2 views at 160x120 (rgb,
    depth, segmentation, stereo_depth), an object contact set and one stereo point-cloud set (256 points) per
    view, tagged v1. About 20 s on 2 idle cores.

    Read-only: a test that writes copies it first (shutil.copytree). The session ends with an error if any of
    its files changed."""
    import yaml

    from contactart_data.recipe import load_recipe, run_recipe

    folder = tmp_path_factory.mktemp("small-dataset")
    recipe = folder / "small.yaml"
    recipe.write_text(yaml.safe_dump(SMALL_RECIPE))
    store = folder / "store"
    run_recipe(load_recipe(recipe), out=str(store), progress=False)
    before = _tree_state(store)
    yield store
    assert _tree_state(store) == before, f"a test modified the shared small_dataset at {store} (copy it first)"
