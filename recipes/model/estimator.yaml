# The ContactArt part-pose estimator (paper Sec 4.1): PointNet++ + segmentation, part-NOCS and 6D-rotation heads,
# s and T by Umeyama with the predicted rotation. One model per category. `contactart train` reads this file;
# `--set key=value` overrides any entry. The paper gives no number for any value below (model-spec.md §1):
# every one is OUR CHOICE unless marked "paper".
name: estimator
method: contactart            # paper: seg + NOCS + 6D rotation, Umeyama s/T
runs_dir: runs                # git-ignored
data:
  dataset: data/train5        # recipes/train5.yaml (docs/quickstart.md)
  version: v1
  categories: [laptop, microwave, safe, trashcan, drawer]   # paper: one model per category
  depth: stereo               # simulated D415 stereo, as the paper trains on
  points: 1024                # our choice (paper: N unspecified); the label set pc_v*_stereo_n1024_t5mm
  threshold: 0.005
  train_split: train
  val_split: val              # model selection on val only; test is for `contactart eval`
  val_samples: 256            # our choice: val passes on 256 evenly strided samples (~8 s here)
net:                          # our choice: SSG PointNet++ sized for 2 CPU cores (0.33 M parameters)
  sa:                         # [npoint, radius m, nsample, mlp]; the last groups all points
    - [256, 0.05, 16, [32, 32, 64]]
    - [64, 0.15, 16, [64, 64, 128]]
    - [null, 0.0, 0, [128, 256]]
  fp: [[256, 128], [128, 128], [128, 128]]
  head_hidden: 64             # paper: "three separate MLPs"; width ours
  rot_hidden: 128             # rotation from the global feature (paper: unspecified)
loss:                         # paper Eq 1 (CE + L2 6D + L2 NOCS on object points); weights ours, means not sums
  seg: 1.0
  rot: 1.0
  nocs: 1.0
  seg_hand: 1.0               # the hand class's weight in the CE (1 = the paper's plain CE; config.py says why > 1)
train:
  seed: 0
  batch_size: 16              # ours
  steps: 20000                # ours: ~20 min at ~46 samples/s... see docs/results.md for the budget actually run
  lr: 0.001                   # Adam, cosine decay to lr_final (ours)
  lr_final: 0.00001
  weight_decay: 0.0
  eval_every: 1000
  checkpoint_every: 500
  threads: 2
  jitter: 0.0                 # no augmentation (ours): stereo noise is in the data
pose:
  box: category_mean          # canonical box of an unseen instance: the train split's mean NOCS box per slot
                              # (model-spec §1.4 option c; predicted_nocs = option a, compared in docs/results.md)
  robust_iters: 2             # ours: 2 trimmed refits of s, T at eval (residual > 3x median dropped)
  rotation: nocs_gated        # ours, at eval: R from the weighted Umeyama fit of the predicted part NOCS onto the
  rotation_gate: 30           # points where within 30 deg of the 6D head's R, else the head's (paper: the head's
  rotation_iters: 2           # R; `--set pose.rotation=head`), with 2 trimmed refits of that fit. Chosen on val by
                              # the lowest mean R_err over laptop and drawer (docs/results.md, issue 14; 8 views,
                              # 4500 steps): 48.0 deg against 49.0 with the head's R; laptop 5deg5cm 3.70 -> 11.60
tta:                          # test-time adaptation by L_adv (paper Sec 4.4; `contactart eval --tta`): all ours,
                              # chosen on val (docs/results.md, issue 15): laptop and safe seed 0 both had their
                              # lowest val R_err w/ TTA with these, of lr 1e-4/1e-3/3e-3 per frame, 10 steps,
                              # heads or all parameters, and per sequence
  params: norm                # BatchNorm affine only: heads or all let TTA fool D (val R_err 61 -> 73 and 62)
  steps: 5
  lr: 0.001
  unit: sequence              # one adaptation per episode-view's frames: laptop val R_err 61.1 -> 53.3 (per frame
                              # at lr 1e-3: -> 56.7), and D lifted less (0.39 -> 0.48, per frame -> 0.67)
  reset: true
