# Import the PartNet-Mobility folders you name, then record, render and label them. For example:
#   contactart run recipes/partnet.yaml --set 'assets.partnet=[/data/pm/10211, /data/pm/7310]' \
#       --set 'assets.categories=[laptop, microwave]'
name: partnet
description: Record on imported PartNet-Mobility objects (no procedural instances).
out: data/partnet
seed: 0
assets:
  categories: [laptop, drawer, microwave]
  instances: 0
  partnet: []
record:
  operator: scripted
  episodes_per_instance: 4
  fps: 15
render:
  views: 4
  width: 640
  height: 480
  stereo: d415
label:
  threshold: 0.005
  points: 1024
  depth: stereo
tag: v1
