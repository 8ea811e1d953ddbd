"""Process-wide SAPIEN handles: one renderer per process (lavapipe's first frame is expensive), and the PhysX
configuration every physics scene of ours is built with."""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def shared_renderer():
    """Return this process's `sapien.render.SapienRenderer`, creating it once."""
    import sapien

    return sapien.render.SapienRenderer()


# SAPIEN 3.0.3's own PhysX defaults, with which every dataset so far was recorded. SAPIEN keeps this configuration
# process-global, and ManiSkill sets its own whenever it builds an env (contact offset 0.02, 15 solver position
# iterations, its default material): a scene of ours built after a ManiSkill env in the same process simulated
# differently (measured: the trashcan scripted test's contact share fell from >= 0.3 to 0.22 after
# tests/test_interop_maniskill.py had made an env in the same pytest process). So each scene sets them again.
PHYSX_SCENE = dict(gravity=[0.0, 0.0, -9.81], bounce_threshold=2.0, enable_pcm=True, enable_tgs=True,
                   enable_ccd=False, enable_enhanced_determinism=False, enable_friction_every_iteration=True)
PHYSX_SHAPE = dict(contact_offset=0.01, rest_offset=0.0)
PHYSX_BODY = dict(solver_position_iterations=10, solver_velocity_iterations=1, sleep_threshold=0.005)
PHYSX_MATERIAL = dict(static_friction=0.3, dynamic_friction=0.3, restitution=0.1)


def physics_scene():
    """A new `sapien.Scene` built with PHYSX_* above, whatever another library set in this process before."""
    import sapien

    px = sapien.physx
    px.set_scene_config(**PHYSX_SCENE)
    px.set_shape_config(**PHYSX_SHAPE)
    px.set_body_config(**PHYSX_BODY)
    px.set_default_material(**PHYSX_MATERIAL)
    return sapien.Scene()
