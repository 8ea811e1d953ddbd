"""Shared fixtures: one SAPIEN renderer per test session, the shared data folder, temporary stores."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CONTACTART_SHARED", REPO.parent / "shared"))
PARTNET = SHARED / "data" / "partnet_mobility"
HAND_VIDEO = SHARED / "data" / "hand_video" / "hand_clip.mp4"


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
    """The shared PartNet-Mobility objects, or a skip naming what is missing."""
    if not PARTNET.is_dir():
        pytest.skip(f"shared PartNet-Mobility data not found at {PARTNET} (needs ../shared beside the checkout)")
    return PARTNET


@pytest.fixture(scope="session")
def hand_video() -> Path:
    """The shared hand video, or a skip naming what is missing."""
    if not HAND_VIDEO.is_file():
        pytest.skip(f"shared hand video not found at {HAND_VIDEO} (needs ../shared beside the checkout)")
    return HAND_VIDEO

