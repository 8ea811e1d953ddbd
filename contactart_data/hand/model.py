"""The hand model data type: MANO-keyed arrays (validated), and the identity a dataset records of its model.

Loading lives beside it: `mano.py` reads MANO pickles, `standin.py` builds the bundled hand, and `resolve.py`
chooses between them (`load_hand_model`, `load_hand_model_for`)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from contactart_data.conventions.keypoints import NUM_JOINTS, PARENTS
from contactart_data.errors import HandModelError

NUM_BETAS = 10
NUM_POSE_FEATURES = 9 * (NUM_JOINTS - 1)
MODEL_KEYS = (
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "f",
    "hands_components",
    "hands_mean",
)


@dataclass(frozen=True, eq=False)
class HandModel:
    """A hand model's arrays under MANO's key names (float64, int64), plus its name, side and fingertip vertices."""

    name: str
    side: str
    v_template: np.ndarray  # [V, 3]
    shapedirs: np.ndarray  # [V, 3, 10]
    posedirs: np.ndarray  # [V, 3, 135]
    J_regressor: np.ndarray  # [16, V], dense
    weights: np.ndarray  # [V, 16]
    kintree_table: np.ndarray  # [2, 16]
    f: np.ndarray  # [F, 3]
    hands_components: np.ndarray  # [45, 45], rows are components
    hands_mean: np.ndarray  # [45]
    tip_ids: np.ndarray  # [5] fingertip vertex ids, thumb..pinky
    extras: dict = field(default_factory=dict)  # non-array facts (e.g. the stand-in's design numbers)

    @property
    def num_vertices(self) -> int:
        """Number of mesh vertices."""
        return int(self.v_template.shape[0])

    def as_dict(self) -> dict[str, np.ndarray]:
        """The arrays under MANO's key names (plus tip_ids)."""
        out = {k: getattr(self, k) for k in MODEL_KEYS}
        out["tip_ids"] = self.tip_ids
        return out


def _expected_shapes(v: int) -> dict[str, tuple[int, ...]]:
    return {
        "v_template": (v, 3),
        "shapedirs": (v, 3, NUM_BETAS),
        "posedirs": (v, 3, NUM_POSE_FEATURES),
        "J_regressor": (NUM_JOINTS, v),
        "weights": (v, NUM_JOINTS),
        "kintree_table": (2, NUM_JOINTS),
        "hands_components": (45, 45),
        "hands_mean": (45,),
    }


def model_from_arrays(
    arrays: dict, name: str, side: str, tip_ids, source: str, extras: dict | None = None
) -> HandModel:
    """Validate MANO-keyed arrays and build a HandModel; errors name the missing key or bad shape."""
    for key in MODEL_KEYS:
        if key not in arrays:
            raise HandModelError(f"{source}: missing key {key!r}")
    conv = {}
    for key in MODEL_KEYS:
        value = arrays[key]
        if hasattr(value, "toarray"):  # scipy sparse (MANO's J_regressor)
            value = value.toarray()
        try:
            conv[key] = np.asarray(value)
        except Exception as exc:  # noqa: BLE001 - anything unconvertible is a corrupt file
            raise HandModelError(f"{source}: key {key!r} is not an array ({type(value).__name__})") from exc
    v_template = conv["v_template"]
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        raise HandModelError(f"{source}: bad shape for 'v_template': {v_template.shape}, expected (V, 3)")
    v = v_template.shape[0]
    if conv["shapedirs"].ndim == 3 and conv["shapedirs"].shape[2] > NUM_BETAS:
        conv["shapedirs"] = conv["shapedirs"][:, :, :NUM_BETAS]
    for key, shape in _expected_shapes(v).items():
        if conv[key].shape != shape:
            raise HandModelError(f"{source}: bad shape for {key!r}: {conv[key].shape}, expected {shape}")
    f = conv["f"]
    if f.ndim != 2 or f.shape[1] != 3:
        raise HandModelError(f"{source}: bad shape for 'f': {f.shape}, expected (F, 3)")
    out = {}
    for key in MODEL_KEYS:
        dtype = np.int64 if key in ("kintree_table", "f") else np.float64
        try:
            out[key] = np.ascontiguousarray(conv[key], dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise HandModelError(f"{source}: key {key!r} is not numeric ({conv[key].dtype})") from exc
    if f.size and (out["f"].min() < 0 or out["f"].max() >= v):
        raise HandModelError(f"{source}: 'f' indexes vertices outside 0..{v - 1}")
    parents = out["kintree_table"][0, 1:]
    if tuple(int(p) for p in parents) != PARENTS[1:]:
        raise HandModelError(
            f"{source}: 'kintree_table' parents {parents.tolist()} are not MANO's {list(PARENTS[1:])}"
        )
    out["kintree_table"][0, 0] = -1  # MANO stores the root's parent as uint32 max
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights"):
        if not np.all(np.isfinite(out[key])):
            raise HandModelError(f"{source}: key {key!r} holds NaN or inf")
    tips = np.asarray(tip_ids, dtype=np.int64)
    if tips.shape != (5,) or tips.min() < 0 or tips.max() >= v:
        raise HandModelError(f"{source}: fingertip vertex ids {tips.tolist()} do not fit a {v}-vertex mesh")
    for arr in out.values():
        arr.setflags(write=False)
    return HandModel(name=name, side=side, tip_ids=tips, extras=dict(extras or {}), **out)


def hand_model_identity(model: HandModel) -> dict[str, str]:
    """{"name", "side", "sha256"}: which hand model made a dataset; the hash covers every array the layer uses."""
    h = hashlib.sha256()
    for key, arr in sorted(model.as_dict().items()):
        if arr.dtype.kind in "iu":
            canon = np.ascontiguousarray(arr, dtype="<i8")
        else:
            # Rounded to 1e-9 (and -0.0 folded into 0.0) so last-bit float noise between platforms does not
            # change the identity of a regenerated stand-in.
            canon = np.ascontiguousarray(np.round(arr, 9) + 0.0, dtype="<f8")
        h.update(f"{key}:{canon.dtype.str}:{canon.shape};".encode())
        h.update(canon.tobytes())
    return {"name": model.name, "side": model.side, "sha256": h.hexdigest()}
