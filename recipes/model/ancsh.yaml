# The ANCSH-style baseline (model-spec §4): the same backbone, data and budget as recipes/model/estimator.yaml,
# with the segmentation and part-NOCS heads only; R, s and T per part from RANSAC-Umeyama between the predicted
# NOCS and the points segmented as the part. Every value not repeated here is the estimator's (config.py
# defaults = estimator.yaml); `contactart train recipes/model/ancsh.yaml`.
name: ancsh
method: ancsh
data:
  dataset: data/train5
  version: v1
  categories: [laptop, microwave, safe, trashcan, drawer]
train:
  steps: 20000
  eval_every: 1000
  checkpoint_every: 500
pose:
  box: category_mean
  ransac_hypotheses: 128      # ours
  ransac_threshold: 0.02      # ours: inlier within 2 cm
