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
from contactart_data.conventions.overrides import set_dotted
from contactart_data.errors import ContactArtError

METHODS = ("contactart", "ancsh")
BOX_SOURCES = ("category_mean", "predicted_nocs")
RECOVERIES = ("plain", "trimmed", "ransac")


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

    def check(self) -> LossConfig:
        for k in ("seg", "rot", "nocs"):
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
    ransac_hypotheses: int = 128     # the ANCSH baseline's RANSAC-Umeyama
    ransac_threshold: float = 0.02   # m

    def check(self) -> PoseConfig:
        if self.box not in BOX_SOURCES:
            raise ConfigError(f"pose.box must be one of {', '.join(BOX_SOURCES)}, got {self.box!r}")
        if self.recovery not in RECOVERIES:
            raise ConfigError(f"pose.recovery must be one of {', '.join(RECOVERIES)}, got {self.recovery!r}")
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
    lr: float = 1e-4                 # Adam
    unit: str = "frame"              # adapt per frame, or per sequence (an episode-view's frames together)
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

    def check(self) -> ModelConfig:
        if self.method not in METHODS:
            raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not self.name or "/" in self.name:
            raise ConfigError(f"name must be a non-empty folder name, got {self.name!r}")
        for part in (self.data, self.net, self.loss, self.train, self.pose, self.adv, self.tta):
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
             "adv": AdvConfig, "tta": TTAConfig}


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _tuples(x: Any) -> Any:
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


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
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        out[k] = _tuples(v)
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
