"""Process-wide SAPIEN handles: one renderer per process, since lavapipe's first frame is expensive."""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def shared_renderer():
    """Return this process's `sapien.render.SapienRenderer`, creating it once."""
    import sapien

    return sapien.render.SapienRenderer()
