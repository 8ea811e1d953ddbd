# The ContactArt estimator with the contact prior (paper Sec 4.3-4.4, Eq 7-9; model-spec §3): a DDPM over the
# per-point contact map, conditioned on the estimator's PointNet++ point features and trained with it end to
# end, L = L_pose + lambda_diff L_diff (Eq 8). Every value not repeated here is the estimator's (config.py
# defaults = estimator.yaml). The baselines of the paper's Table 4 are this file with one change each, so they
# get the same data, network and budget:
#   contactart train recipes/model/contact.yaml                                        # Ours (diffusion)
#   contactart train recipes/model/contact.yaml --set contact.head=affine --set name=contact-affine
#   contactart train recipes/model/contact.yaml --set contact.head=regression --set name=contact-regression
#   contactart eval runs/contact data/train5 --at v1 --hands                           # Table 4 columns
# The paper gives no number for any value below: every one is OUR CHOICE unless marked "paper".
name: contact
method: contactart
data:
  dataset: data/train5
  version: v1
  categories: [laptop, microwave, safe, trashcan, drawer]
train:
  steps: 20000
  eval_every: 1000
  checkpoint_every: 500
contact:
  head: diffusion             # paper: DDPM with an MLP noise network over [z, x_t, t] (Eq 7)
  weight: 1.0                 # lambda_diff (paper Eq 8: unspecified)
  pos_weight: 1.0             # a contact point's weight in L_diff / BCE (1 = the paper's plain mean; the 2 cm map
                              # is 0.4% of the points: docs/results.md measures > 1 on val)
  radius: 0.02                # contact = object point within 2 cm of the hand surface (paper: "a threshold");
                              # at 5 mm only 2-16% of train5's training clouds hold any contact point, ~1.3 each;
                              # at 2 cm 20-74%, 9-16 each (docs/model.md)
  hidden: 128
  layers: 3
  time_dim: 32
  steps: 100                  # T
  schedule: cosine
  sampler: ddim               # eta 0, 10 steps: ~10x fewer network calls than ancestral sampling over T
  sample_steps: 10
  samples: 4                  # K generations averaged (paper: "multiple generations", after SegDiff)
  threshold: 0.5
hand:
  inits: [noisy_gt, mediapipe] # GT hand + noise scaled to FrankMocap's 64.3 mm (paper Tab 4); MediaPipe on the RGB
  init_mpjpe: 64.3
  iters: 100                  # Adam steps of the refinement
  refine: all                 # global rotation, translation and finger angles (global: fingers fixed; docs/results.md)
  chamfer: two_way            # paper Eq 9
  w_chamfer: 1.0
  w_limit: 1.0                # joint limits (ours)
  w_init: 0.01                # stay near the initial hand (ours)
  closest_k: 32               # the Closest baseline's object points
