# The paper-scale layout: 5 categories x 16 instances (80, like the reference dataset), 8 views at 640x480,
# simulated D415 stereo. See docs/quickstart.md for its estimated size and time on one machine.
name: contactart5
description: ContactArt-scale dataset, 5 categories x 16 procedural instances, 8 views, D415 stereo.
out: data/contactart5
seed: 0
assets:
  categories: [laptop, drawer, safe, microwave, trashcan]
  instances: 16
record:
  operator: scripted
  episodes_per_instance: 4
  fps: 15
  sim_hz: 240
  workers: 2
render:
  views: 8
  width: 640
  height: 480
  stereo: d415
  stereo_width: 848
  cameras: hemisphere
label:
  threshold: 0.005
  points: 1024
  depth: both
  surface_samples: auto
split:
  seed: 0
tag: v1
