"""Scale-out: the stages' per-episode work as Ray tasks writing into icechunk forks (docs/scale.md)."""

from __future__ import annotations

from contactart_data.scale.ray_pipeline import LOCAL, RayOptions, ScaleError, TaskTiming, connect, run_units

__all__ = ["LOCAL", "RayOptions", "ScaleError", "TaskTiming", "connect", "run_units"]
