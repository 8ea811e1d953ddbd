# `make demo`: a small but complete dataset in a few minutes on 2 CPU cores (set-up excluded).
name: quickstart
description: 2 categories x 2 instances x 2 scripted episodes, 2 views at 320x240 with simulated D415 stereo.
out: data/quickstart
seed: 0
assets:
  categories: [laptop, microwave]
  instances: 2
record:
  operator: scripted
  episodes_per_instance: 2
  fps: 5            # 5 recorded frames per second keeps rendering within the time budget
  sim_hz: 240
render:
  views: 2
  width: 320
  height: 240
  stereo: d415
  stereo_width: 424 # half-resolution IR pair (the D415's 1280x720 scaled), 4x cheaper than 848
  cameras: hemisphere
label:
  threshold: 0.005
  points: 1024
  depth: stereo
  surface_samples: auto
split:
  seed: 0
tag: v1
