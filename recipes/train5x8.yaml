# train5 (recipes/train5.yaml) with 8 camera views an episode instead of 2: the same instances, episodes and split,
# and the same first 2 cameras (each view is drawn from its own seeded stream; checked on laptop: 32 episodes, equal
# extrinsics), so train5's views are a subset. 4x the distinct camera poses per category: on laptop the
# estimator's test R_err fell from 39 to 24 deg at 4500 steps (docs/results.md, issue 14). ~17 min a category
# here (render 12 of them, beside a training), ~1.1 GB a category.
name: train5x8
description: train5 with 8 views an episode instead of 2 (4x the camera poses), 320x240, D415 stereo, clean + stereo point clouds.
out: data/train5x8
seed: 0
assets:
  categories: [laptop, drawer, safe, microwave, trashcan]
  instances: 16
record:
  operator: scripted
  episodes_per_instance: 2
  fps: 5            # 5 frames per second: ~23 frames an episode, as in quickstart
  sim_hz: 240
  workers: 2
render:
  views: 8         # 8 cameras an episode-view set (4x train5): the estimator's view diversity (docs/results.md)
  width: 320
  height: 240
  stereo: d415
  stereo_width: 424 # half-resolution IR pair: 4x cheaper than 848
  cameras: hemisphere
label:
  threshold: 0.005
  points: 1024
  depth: both
  surface_samples: auto
split:
  seed: 0
tag: v1
