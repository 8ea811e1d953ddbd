"""What a test needs from outside the checkout (../shared, the MediaPipe hand model): missing, a skip on a
developer's machine and a failure in CI (CI=true, as .ci/run is run), with the same message, so CI never goes
green with the tests that need them skipped."""

from __future__ import annotations

import os
from typing import NoReturn

import pytest


def in_ci() -> bool:
    """Whether the environment says this is a CI run (CI=true; also 1 or yes)."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def missing(reason: str) -> NoReturn:
    """Skip the test with `reason`, or under CI fail it with the same message."""
    if in_ci():
        pytest.fail(reason, pytrace=False)
    pytest.skip(reason)
