# train5 with the wide scripted operator (issue 16: train5's grasps vary little across episodes, so a contact
# prior learned from them has little to learn; docs/record.md "Variety" and docs/results.md give the figures).
# Everything else is train5's: same instances, views, stereo, labels and split rule; the episodes differ.
#
# A training-sized dataset for the category-level estimator on one 2-core machine: all five categories,
# 16 procedural instances each (stored split 12/2/2 train/val/test per category, conventions/splits.py),
# 2 scripted episodes per instance at 5 fps, 2 views at 320x240 with D415 stereo at half resolution, labelled
# point clouds of 1024 points from both clean and stereo depth. Its measured size and time: docs/quickstart.md.
name: train5-wide
description: train5 with the wide scripted operator; 5 categories x 16 instances x 2 episodes, 2 views at 320x240, D415 stereo, clean + stereo point clouds.
out: data/train5-wide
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
  variety: wide    # grasp point along the handle, wrist roll/pitch, finger flexion, speed
render:
  views: 2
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
