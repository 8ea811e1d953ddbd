# The ANCSH-style baseline (model-spec §4): the same backbone, data and budget as recipes/model/estimator.yaml,
# with the segmentation and part-NOCS heads only; R, s and T per part from RANSAC-Umeyama between the predicted
# NOCS and the points segmented as the part. Every value not repeated here is a config.py default, the estimator's
# (estimator.yaml adds only pose.rotation, which this method does not use); `contactart train recipes/model/ancsh.yaml`.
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
  ransac_threshold: 0.32      # ours, chosen on laptop val (docs/results.md, issue 14; 8 views, 4500 steps): inliers
                              # within 32 cm, i.e. nearly every segmented point: the lowest val R_err of 1-100 cm
                              # (63.7 deg; 2 cm, the first choice: 74.4). Its NOCS errors are broad, not outliers
