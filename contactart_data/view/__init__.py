"""Inspect episodes in the rerun viewer."""

from __future__ import annotations

from contactart_data.view.episode import log_episode, view_episode

__all__ = ["log_episode", "view_episode"]
