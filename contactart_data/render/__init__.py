"""The render stage: multi-view RGB, clean depth, part segmentation and simulated D415 active-stereo depth.

`render_dataset(path, RenderOptions(...))` renders the missing views of stored episodes into the same store;
`ActiveStereoSensor` / `d415()` simulate the stereo camera; `sample_cameras` places seeded cameras.
"""

from __future__ import annotations

from contactart_data.render.cameras import PRESETS, Camera, load_camera_file, sample_camera, sample_cameras
from contactart_data.render.scene import EpisodeScene, label_map, linear_depth
from contactart_data.render.stage import (
    RenderOptions,
    RenderSummary,
    render_dataset,
    render_episode,
    select_episodes,
)
from contactart_data.render.stereo import (
    MATCHERS,
    ActiveStereoSensor,
    MatcherConfig,
    StereoConfig,
    d415,
    match_disparity,
    register_depth,
)

__all__ = [
    "MATCHERS",
    "PRESETS",
    "ActiveStereoSensor",
    "Camera",
    "EpisodeScene",
    "MatcherConfig",
    "RenderOptions",
    "RenderSummary",
    "StereoConfig",
    "d415",
    "label_map",
    "linear_depth",
    "load_camera_file",
    "match_disparity",
    "register_depth",
    "render_dataset",
    "render_episode",
    "sample_camera",
    "sample_cameras",
    "select_episodes",
]
