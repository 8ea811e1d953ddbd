"""Model configs: frozen dataclasses with `check()`, read from YAML (recipes/model/*.yaml) with `--set` overrides.

Every field has a default here, so a YAML file names only what it changes; the YAML files carry the comments
on which values are the paper's and which are our choices (the paper gives no number for any of them:
../shared/paper/model-spec.md §1). `ModelConfig.to_dict()` is what a checkpoint stores.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from contactart_data.conventions.categories import CATEGORIES
from contactart_data.conventions.labelsets import DEPTH_KINDS
from contactart_data.conventions.overrides import set_dotted, yaml_float
from contactart_data.errors import ContactArtError

METHODS = ("contactart", "ancsh")
BOX_SOURCES = ("category_mean", "predicted_nocs")
RECOVERIES = ("plain", "trimmed", "ransac")
ROTATIONS = ("head", "nocs_gated")


class ConfigError(ContactArtError):
    """A model config file is missing, malformed, or holds an unknown key or a bad value."""


@dataclass(frozen=True)
class DataConfig:
    dataset: str = "data/train5"
    version: str | None = "v1"
    categories: tuple[str, ...] = CATEGORIES
    depth: str = "stereo"
    points: int = 1024
    threshold: float = 0.005
    train_split: str = "train"
    val_split: str = "val"
    val_samples: int = 256          # val passes use the first (in sample order, evenly strided) this many

    def check(self) -> DataConfig:
        for c in self.categories:
            if c not in CATEGORIES:
                raise ConfigError(f"data.categories: unknown category {c!r}; known: {', '.join(CATEGORIES)}")
        if self.depth not in DEPTH_KINDS:
            raise ConfigError(f"data.depth must be one of {', '.join(DEPTH_KINDS)}, got {self.depth!r}")
        if self.points < 16:
            raise ConfigError(f"data.points must be >= 16, got {self.points}")
        if self.val_samples < 1:
            raise ConfigError(f"data.val_samples must be >= 1, got {self.val_samples}")
        return self


@dataclass(frozen=True)
class NetConfig:
    # (npoint, radius in metres, nsample, mlp widths) per set abstraction; npoint null = group all.
    # Sized for 2 CPU cores (benchmarks/model_bench.py): 0.33 M parameters, ~46 samples/s training at batch 16
    # and ~32 ms per cloud at inference; the 0.93 M layout with 512/128/32 centres and 32 neighbours trained at
    # ~13 samples/s and inferred in ~73 ms here.
    sa: tuple[tuple[Any, ...], ...] = ((256, 0.05, 16, (32, 32, 64)), (64, 0.15, 16, (64, 64, 128)),
                                       (None, 0.0, 0, (128, 256)))
    fp: tuple[tuple[int, ...], ...] = ((256, 128), (128, 128), (128, 128))
    head_hidden: int = 64
    rot_hidden: int = 128

    def check(self) -> NetConfig:
        if len(self.sa) != len(self.fp):
            raise ConfigError(f"net.sa has {len(self.sa)} layers but net.fp {len(self.fp)}; they pair up")
        if self.sa[-1][0] is not None:
            raise ConfigError("net.sa: the last set abstraction must group all points (npoint null)")
        return self


@dataclass(frozen=True)
class LossConfig:
    seg: float = 1.0
    rot: float = 1.0
    nocs: float = 1.0
    # The hand class's weight in the segmentation CE (1 = the paper's plain CE). The cropped clouds hold few hand
    # points (val, points with contacts: ~63 of 1024 on laptop, ~9 on drawer), and with 1 the estimator segments
    # 0% of drawer's and 29% of laptop's hand points as hand (runs/cx-s0, docs/results.md), so the contact
    # heads' features hardly see the hand they touch.
    seg_hand: float = 1.0

    def check(self) -> LossConfig:
        for k in ("seg", "rot", "nocs", "seg_hand"):
            if getattr(self, k) < 0:
                raise ConfigError(f"loss.{k} must be >= 0, got {getattr(self, k)}")
        return self


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    batch_size: int = 16
    steps: int = 2000
    lr: float = 1e-3
    lr_final: float = 1e-5
    weight_decay: float = 0.0
    eval_every: int = 250
    checkpoint_every: int = 250
    threads: int = 2
    device: str = "auto"             # auto: CUDA when torch sees a GPU, else CPU; or "cpu", "cuda", "cuda:1"
    jitter: float = 0.0              # per-point Gaussian noise (m) added to training inputs; 0 = off
    # Each training sample turned about the world up axis by U(-a, a) degrees (loaders' RotateUp). train5 has
    # only 48 camera poses per category (12 instances x 2 episodes x 2 views): without it the estimator
    # memorised them (laptop, step 500: train R_err 15 deg, val 72 deg; docs/results.md).
    rotate_up: float = 180.0

    def check(self) -> TrainConfig:
        for k in ("batch_size", "steps", "eval_every", "checkpoint_every", "threads"):
            if getattr(self, k) < 1:
                raise ConfigError(f"train.{k} must be >= 1, got {getattr(self, k)}")
        if not (self.device in ("auto", "cpu") or self.device.startswith("cuda")):
            raise ConfigError(f"train.device must be auto, cpu or cuda[:N], got {self.device!r}")
        if not 0 <= self.rotate_up <= 180:
            raise ConfigError(f"train.rotate_up must be in [0, 180] degrees, got {self.rotate_up}")
        if not self.lr > 0 or self.lr_final < 0:
            raise ConfigError(f"train.lr must be > 0 and train.lr_final >= 0, got {self.lr}, {self.lr_final}")
        return self


@dataclass(frozen=True)
class PoseConfig:
    box: str = "category_mean"       # canonical NOCS box of an unseen instance (model-spec §1.4): our choice
    # s, T with R fixed, at evaluation (training has no pose-recovery loss): plain = the weighted least squares
    # of the paper; trimmed = robust_iters refits without residuals > 3x the median; ransac = 2-point RANSAC
    # (recovery_hypotheses, inliers within recovery_threshold m) and a refit on its inliers.
    recovery: str = "trimmed"
    robust_iters: int = 2
    recovery_hypotheses: int = 32
    recovery_threshold: float = 0.01
    # R at evaluation: head = the 6D head's (the paper); nocs_gated = the weighted Umeyama rotation of the part's
    # predicted NOCS onto its points where it lies within rotation_gate degrees of the head's, else the head's.
    rotation: str = "head"
    rotation_gate: float = 15.0
    rotation_iters: int = 0          # trimmed refits of that fit (residual > 3x the weighted median dropped)
    ransac_hypotheses: int = 128     # the ANCSH baseline's RANSAC-Umeyama
    ransac_threshold: float = 0.02   # m

    def check(self) -> PoseConfig:
        if self.box not in BOX_SOURCES:
            raise ConfigError(f"pose.box must be one of {', '.join(BOX_SOURCES)}, got {self.box!r}")
        if self.recovery not in RECOVERIES:
            raise ConfigError(f"pose.recovery must be one of {', '.join(RECOVERIES)}, got {self.recovery!r}")
        if self.rotation not in ROTATIONS:
            raise ConfigError(f"pose.rotation must be one of {', '.join(ROTATIONS)}, got {self.rotation!r}")
        if self.rotation_iters < 0:
            raise ConfigError(f"pose.rotation_iters must be >= 0, got {self.rotation_iters!r}")
        if not 0 < self.rotation_gate <= 180:
            raise ConfigError(f"pose.rotation_gate must be in (0, 180] degrees, got {self.rotation_gate!r}")
        if self.recovery_hypotheses < 1 or not self.recovery_threshold > 0:
            raise ConfigError("pose.recovery_hypotheses >= 1 and pose.recovery_threshold > 0")
        if self.robust_iters < 0 or self.ransac_hypotheses < 1 or not self.ransac_threshold > 0:
            raise ConfigError("pose.robust_iters >= 0, pose.ransac_hypotheses >= 1, pose.ransac_threshold > 0")
        return self


@dataclass(frozen=True)
class AdvConfig:
    """The articulation discriminator (paper Sec 4.2; model-spec §2): all values ours unless marked."""

    weight: float = 0.0              # lambda_adv of L = L_pose + lambda_adv L_adv (paper Eq 8); 0 = no D
    frame: str = "object"            # boxes as D sees them: camera (m) or object (centred, RMS-scaled)
    hidden: int = 128
    lr: float = 1e-4                 # Adam for D
    d_steps: int = 1                 # D updates per estimator step (D's step sees detached estimates)
    # Spectral normalisation of D's linear layers (Miyato et al. 2018): a 1-Lipschitz D, harder for TTA to fool
    # (per-frame TTA lifted D's score of the estimates 0.27 -> 0.51 with R_err worse, 50.6 -> 51.9, laptop seed
    # 1 test, without it). Measured (docs/results.md, laptop): val seed 0 R_err w/ TTA 52.8 with, 53.3 without,
    # within noise; test seeds 0-1, TTA lowers R_err 18.7% with, 6.9% without. Off by default until more seeds
    # decide it on val (and checkpoints saved without the key must keep loading as they were saved).
    spectral_norm: bool = False
    # The plug-in check: a run folder of estimators trained without L_adv (its <category>/last); they stay
    # frozen and only D trains, on their boxes against the ground truth. null = train jointly (weight > 0).
    estimator: str | None = None

    def check(self) -> AdvConfig:
        if self.weight < 0 or not self.lr > 0 or self.d_steps < 1 or self.hidden < 1:
            raise ConfigError("adv.weight >= 0, adv.lr > 0, adv.d_steps >= 1, adv.hidden >= 1")
        if self.frame not in ("camera", "object"):
            raise ConfigError(f"adv.frame must be camera or object, got {self.frame!r}")
        if self.estimator is not None and self.weight > 0:
            raise ConfigError("adv.estimator (train D alone against a frozen estimator) needs adv.weight 0")
        return self


TTA_PARAMS = ("all", "heads", "norm")
TTA_UNITS = ("frame", "sequence")


@dataclass(frozen=True)
class TTAConfig:
    """Test-time adaptation of the estimator by L_adv alone, D frozen (paper Sec 4.4): all values ours."""

    params: str = "norm"             # which estimator parameters move: all, heads, or norm (BatchNorm affine)
    steps: int = 5
    # lr and unit chosen on val (docs/results.md, issue 15; recipes/model/estimator.yaml says why); checkpoints
    # trained before 2026-12-22 carry the earlier defaults, lr 1e-4 per frame, in their config.yaml
    lr: float = 1e-3                 # Adam
    unit: str = "sequence"           # adapt per frame, or per sequence (an episode-view's frames together)
    reset: bool = True               # restore the weights before each unit
    grad_clip: float = 1.0           # gradient-norm clip of each step

    def check(self) -> TTAConfig:
        if self.params not in TTA_PARAMS:
            raise ConfigError(f"tta.params must be one of {', '.join(TTA_PARAMS)}, got {self.params!r}")
        if self.unit not in TTA_UNITS:
            raise ConfigError(f"tta.unit must be one of {', '.join(TTA_UNITS)}, got {self.unit!r}")
        if self.steps < 0 or not self.lr > 0 or not self.grad_clip > 0:
            raise ConfigError("tta.steps >= 0, tta.lr > 0 and tta.grad_clip > 0")
        return self


CONTACT_HEADS = ("none", "diffusion", "affine", "regression")
# contact.* settings that change only how a trained head samples: `eval --set` may change them, and a
# training run that differs only in them (or in hand.*, evaluation-only) resumes
CONTACT_SAMPLING = ("threshold", "samples", "sampler", "sample_steps")
SCHEDULES = ("linear", "cosine")
SAMPLERS = ("ddpm", "ddim")


@dataclass(frozen=True)
class ContactConfig:
    """The contact prior (paper Sec 4.3, Eq 7-8; model-spec §3): the paper gives no number for any value here,
    every one is ours. `head: none` trains no contact head (the estimator alone)."""

    head: str = "none"               # diffusion (paper Eq 7), affine (ConcatSquash baseline), regression (BCE)
    # The contact map: object points whose clean point lies within `radius` m of the hand surface (the paper:
    # "smaller than a threshold", unspecified). null = the label set's own `contact` (data.threshold, 5 mm).
    # Partial clouds rarely hold points within 5 mm of the hand (the hand hides its own contact patch):
    # RADIUS_NOTE in docs/model.md gives the measured shares. It must lie within the range where the label set's
    # contact_dist is exact (`contact_exact`: 3 cm for sets labelled since 2026-12-24, 1 cm before; beyond it
    # a lower bound that called points up to ~7 cm from the hand "in contact"): data.true_contacts refuses more.
    radius: float | None = 0.02
    # A contact point's weight in L_diff (or the BCE) against 1 for the others. 1 = the paper's plain mean. The
    # exact 2 cm map is 0.4% of the points (laptop val), and at 1 every head learned little of it (test F1
    # 3-9%, docs/results.md); > 1 weights the rare class up (measured on val: docs/results.md).
    pos_weight: float = 1.0
    # Also condition the head on each point's distance to the nearest point the estimator segments as hand
    # (model.estimator.hand_proximity, one more channel beside z; detached). Not in the paper (z alone). Why: on
    # train5-laptop val the rule "object points within 3 cm of a hand point" (true segmentation) scores F1 51.5%
    # against the 2 cm map, the heads on z alone 3-8% (docs/results.md).
    hand_feature: bool = False
    weight: float = 1.0              # lambda_diff of L = L_pose + lambda_adv L_adv + lambda_diff L_diff (Eq 8)
    hidden: int = 128                # width of the noise (or regression) MLP's hidden layers
    layers: int = 3                  # hidden layers
    time_dim: int = 32               # sinusoidal time embedding
    steps: int = 100                 # T: diffusion steps in training
    schedule: str = "cosine"         # noise schedule (Nichol & Dhariwal); linear = Ho et al.'s betas
    beta_start: float = 1e-4         # linear schedule only
    beta_end: float = 0.02
    sampler: str = "ddim"            # ddim (eta 0) over sample_steps, or ddpm (ancestral, all T steps)
    sample_steps: int = 10
    samples: int = 4                 # K generations averaged (SegDiff's "multiple generations")
    threshold: float = 0.5           # a point is in contact when the mean of (x0 + 1) / 2 exceeds it

    def check(self) -> ContactConfig:
        if self.head not in CONTACT_HEADS:
            raise ConfigError(f"contact.head must be one of {', '.join(CONTACT_HEADS)}, got {self.head!r}")
        if self.schedule not in SCHEDULES:
            raise ConfigError(f"contact.schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}")
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"contact.sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        for k in ("hidden", "layers", "steps", "sample_steps", "samples"):
            if getattr(self, k) < 1:
                raise ConfigError(f"contact.{k} must be >= 1, got {getattr(self, k)}")
        if self.time_dim < 2 or self.time_dim % 2:
            raise ConfigError(f"contact.time_dim must be even and >= 2, got {self.time_dim}")
        if self.sample_steps > self.steps:
            raise ConfigError(f"contact.sample_steps ({self.sample_steps}) must be <= contact.steps ({self.steps})")
        if self.radius is not None and not 0 < self.radius < 0.2:
            raise ConfigError(f"contact.radius must be null or in (0, 0.2) m, got {self.radius}")
        if not isinstance(self.hand_feature, bool):
            raise ConfigError(f"contact.hand_feature must be true or false, got {self.hand_feature!r}")
        if not self.pos_weight > 0:
            raise ConfigError(f"contact.pos_weight must be > 0, got {self.pos_weight}")
        if self.weight < 0 or not 0 < self.threshold < 1:
            raise ConfigError("contact.weight >= 0 and 0 < contact.threshold < 1")
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ConfigError("contact: 0 < beta_start < beta_end < 1")
        return self


HAND_INITS = ("noisy_gt", "mediapipe")


@dataclass(frozen=True)
class HandConfig:
    """Hand refinement from predicted contacts (paper Sec 4.4, Eq 9; model-spec §3.4) and its initial hands.
    The paper gives only the Chamfer term; everything else here is ours."""

    # Initial hand. noisy_gt: the ground-truth hand with seeded noise scaled so that the mean MPJPE over the evaluated
    # frames with contacts is init_mpjpe (FrankMocap's 64.3 mm on HOI4D, the paper's Table 4); mediapipe: HandLandmarker on the
    # view's RGB, lifted with its depth and fitted with hand.fit_to_keypoints (model/hand_init.py); both are
    # reported, each in its own table, never mixed.
    inits: tuple[str, ...] = ("noisy_gt", "mediapipe")
    mediapipe_depth: str = "stereo"  # the depth the landmarks are lifted with (stereo, as the point clouds)
    mediapipe_confidence: float = 0.3  # MediaPipe's detection and presence thresholds
    init_mpjpe: float = 64.3         # mm
    # The noise's shape before scaling: per-axis translation (m), global rotation (rad, axis-angle, isotropic)
    # and finger Euler angles (rad), all Gaussian; one scale multiplies all three.
    noise_trans: float = 0.03
    noise_rot: float = 0.15
    noise_fingers: float = 0.15
    # The optimisation: Adam on (global rotation 6D, translation, 15 x 3 finger Euler angles); shape fixed.
    iters: int = 100
    lr: float = 0.005                # Adam, rotations (6D) and finger angles (rad)
    # m: about how far one step moves the hand. With the true contacts of a 256-point laptop store (66 frames,
    # init 64.6 mm) two_way gave MPJPE 53.2 / 53.9 / 57.0 mm at 5e-5 / 1e-4 / 3e-4 (lr 0.005; 1e-3: 70.5):
    # free translation lets Eq 9's hand -> contacts term pull the whole hand onto the contact patch. That store
    # shares an instance with train5's test split; re-chosen on train5 laptop val (139 contact frames, init 64.3
    # mm; tools/hand_lr_val.py): 49.6 / 49.3 / 50.7 / 53.6 mm at 5e-5 / 1e-4 / 2e-4 / 3e-4, the same choice.
    lr_trans: float = 1e-4
    refine: str = "all"              # all: global rotation, translation and finger angles; global: fingers fixed
    chamfer: str = "two_way"         # two_way = the paper's Eq 9; points_to_hand = only its contact -> hand term
    margin: float = 0.0              # m: a contact point costs max(0, distance - margin) (0 = Eq 9 as written)
    w_chamfer: float = 1.0           # Eq 9, in metres
    w_free: float = 0.0              # object points not in contact stay >= margin from the hand (0 = paper)
    w_limit: float = 1.0             # squared hinge of finger angles outside hand.limits (rad^2)
    w_init: float = 0.01             # stay near the initial hand: mean keypoint displacement^2 / (5 cm)^2
    # Closest baseline (paper: "optimize the hand towards the closest object vertices"): C = the closest_k
    # object points (segmented as object by the estimator) nearest to the initial hand's vertices.
    closest_k: int = 32
    min_contacts: int = 1            # fewer predicted contact points than this: keep the initial hand

    def check(self) -> HandConfig:
        for i in self.inits:
            if i not in HAND_INITS:
                raise ConfigError(f"hand.inits: unknown {i!r} ({', '.join(HAND_INITS)})")
        if self.chamfer not in ("two_way", "points_to_hand"):
            raise ConfigError(f"hand.chamfer must be two_way or points_to_hand, got {self.chamfer!r}")
        if self.refine not in ("all", "global"):
            raise ConfigError(f"hand.refine must be all or global, got {self.refine!r}")
        if self.mediapipe_depth not in ("stereo", "clean"):
            raise ConfigError(f"hand.mediapipe_depth must be stereo or clean, got {self.mediapipe_depth!r}")
        if not 0 < self.mediapipe_confidence < 1:
            raise ConfigError(f"hand.mediapipe_confidence must be in (0, 1), got {self.mediapipe_confidence}")
        if not self.lr_trans > 0:
            raise ConfigError(f"hand.lr_trans must be > 0, got {self.lr_trans}")
        if self.iters < 0 or not self.lr > 0 or self.closest_k < 1 or self.min_contacts < 1:
            raise ConfigError("hand.iters >= 0, hand.lr > 0, hand.closest_k >= 1, hand.min_contacts >= 1")
        for k in ("margin", "w_free", "init_mpjpe", "noise_trans", "noise_rot", "noise_fingers", "w_chamfer", "w_limit", "w_init"):
            if getattr(self, k) < 0:
                raise ConfigError(f"hand.{k} must be >= 0, got {getattr(self, k)}")
        return self


@dataclass(frozen=True)
class ModelConfig:
    name: str = "estimator"
    method: str = "contactart"       # contactart: seg + NOCS + 6D rotation heads; ancsh: seg + NOCS, RANSAC pose
    runs_dir: str = "runs"
    data: DataConfig = field(default_factory=DataConfig)
    net: NetConfig = field(default_factory=NetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    adv: AdvConfig = field(default_factory=AdvConfig)
    tta: TTAConfig = field(default_factory=TTAConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    hand: HandConfig = field(default_factory=HandConfig)

    def check(self) -> ModelConfig:
        if self.method not in METHODS:
            raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not self.name or "/" in self.name:
            raise ConfigError(f"name must be a non-empty folder name, got {self.name!r}")
        for part in (self.data, self.net, self.loss, self.train, self.pose, self.adv, self.tta, self.contact,
                     self.hand):
            part.check()
        return self

    def device(self) -> torch.device:
        """The torch device of `train.device` (auto: CUDA when available)."""
        name = self.train.device
        if name == "auto":
            name = "cuda" if torch.cuda.is_available() else "cpu"
        return torch.device(name)

    def to_dict(self) -> dict[str, Any]:
        return _plain(dataclasses.asdict(self))

    def run_dir(self, category: str) -> Path:
        return Path(self.runs_dir) / self.name / category


_SECTIONS = {"data": DataConfig, "net": NetConfig, "loss": LossConfig, "train": TrainConfig, "pose": PoseConfig,
             "adv": AdvConfig, "tta": TTAConfig, "contact": ContactConfig, "hand": HandConfig}


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _tuples(x: Any) -> Any:
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


def _scalar(default: Any, v: Any, key: str, optional: bool) -> Any:
    """v checked against the type of a number or flag field's default (YAML's `lr: 1` is an int, `3e-4` a
    string: both become the float), so a wrong type fails naming the key instead of deep in check()."""
    if v is None and optional:
        return v
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise ConfigError(f"{key}: expected true or false, got {v!r}")
    elif isinstance(default, int):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{key}: expected an integer, got {v!r}")
    elif isinstance(default, float):
        v = yaml_float(v)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {v!r}")
        v = float(v)
    return v


def _build(cls: type, values: dict[str, Any], where: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"unknown key {where}{unknown[0]} (known: {', '.join(sorted(names))})")
    out = {}
    for k, v in values.items():
        f = names[k]
        if k in _SECTIONS and where == "":
            if not isinstance(v, dict):
                raise ConfigError(f"{k}: a mapping of settings, got {v!r}")
            out[k] = _build(_SECTIONS[k], v, f"{k}.")
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        out[k] = _tuples(_scalar(default, v, f"{where}{k}", "None" in str(f.type)))
    return cls(**out)


def config_from_dict(values: dict[str, Any]) -> ModelConfig:
    """A checked ModelConfig from a (YAML) mapping; unknown keys and bad values raise ConfigError."""
    if not isinstance(values, dict):
        raise ConfigError("a model config is a mapping")
    try:
        return _build(ModelConfig, values, "").check()
    except TypeError as exc:
        raise ConfigError(f"bad config: {exc}") from None


def load_config(path: str | os.PathLike, overrides: list[str] | tuple[str, ...] = ()) -> ModelConfig:
    """Read a model config YAML file and apply `--set` overrides."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"model config not found: {path}")
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: a model config is a mapping")
    values = copy.deepcopy(values)
    for assignment in overrides:
        set_dotted(values, assignment, ConfigError)
    try:
        return config_from_dict(values)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
