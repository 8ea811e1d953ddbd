"""Hand model files: the MANO-keyed array bundle, the chumpy-free MANO pickle loader, and the model's identity."""

from __future__ import annotations

import copyreg
import hashlib
import io
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from contactart_data.conventions.keypoints import MANO_TIP_VERTEX_IDS, NUM_JOINTS, PARENTS
from contactart_data.errors import HandModelError

MANO_DIR_ENV = "CONTACTART_MANO_DIR"
MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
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


class ChumpyStub:
    """Stands in for any chumpy class while unpickling, so that chumpy (broken on current numpy) is not needed."""

    def __init__(self, *args, **kwargs):
        self._args = args

    def __setstate__(self, state):
        self._state = state

    def array(self) -> np.ndarray:
        """The array a chumpy Ch held (its 'x' state, as chumpy pickles it)."""
        state = getattr(self, "_state", None)
        if isinstance(state, dict):
            for key in ("x", "a", "_x"):
                if key in state:
                    return _plain(state[key])
            for value in state.values():
                if isinstance(value, np.ndarray):
                    return value
        if isinstance(state, np.ndarray):
            return state
        for arg in getattr(self, "_args", ()):
            if isinstance(arg, np.ndarray):
                return arg
        raise HandModelError("chumpy object in MANO pickle holds no array")


class SparseStub:
    """Stands in for a pickled scipy.sparse matrix of any scipy version; rebuilt from its arrays on use."""

    kind = "csc"

    def array(self) -> np.ndarray:
        """The dense matrix."""
        import scipy.sparse

        state = self.__dict__
        shape = tuple(int(x) for x in state.get("_shape", state.get("shape", ())))
        try:
            if "indptr" in state:
                cls = scipy.sparse.csr_matrix if self.kind == "csr" else scipy.sparse.csc_matrix
                mat = cls((state["data"], state["indices"], state["indptr"]), shape=shape)
            elif "row" in state:
                mat = scipy.sparse.coo_matrix((state["data"], (state["row"], state["col"])), shape=shape)
            else:
                raise KeyError("no indptr or row arrays")
        except Exception as exc:  # noqa: BLE001 - a sparse matrix we cannot rebuild is a corrupt file
            raise HandModelError(f"sparse matrix in MANO pickle cannot be rebuilt ({exc})") from exc
        return mat.toarray()


_SPARSE_STUBS: dict[str, type] = {}


def _sparse_stub(name: str) -> type:
    if name not in _SPARSE_STUBS:
        kind = "csr" if name.startswith("csr") else "coo" if name.startswith("coo") else "csc"
        _SPARSE_STUBS[name] = type(name, (SparseStub,), {"kind": kind})
    return _SPARSE_STUBS[name]


def _plain(value):
    if isinstance(value, (ChumpyStub, SparseStub)):
        return value.array()
    if hasattr(value, "toarray"):
        return value.toarray()
    return value


# Only what rebuilding arrays needs: numpy's other functions (save, load, ...) could be abused by a crafted pickle.
_NUMPY_OK = {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}
_BUILTINS_OK = {"object", "set", "frozenset", "slice", "complex", "bytearray", "list", "dict", "tuple", "int", "float", "str", "bool", "bytes"}  # fmt: skip


class _ManoUnpickler(pickle.Unpickler):
    """Maps chumpy.* and scipy.sparse.* to stubs; resolves only array-rebuilding names and plain containers."""

    def find_class(self, module: str, name: str):
        if module == "chumpy" or module.startswith("chumpy."):
            return ChumpyStub
        if module.startswith("scipy.sparse") and name.endswith(("_matrix", "_array")):
            # Rebuilt from its arrays: old scipy's pickled attribute layout need not match today's classes.
            return _sparse_stub(name)
        if module.startswith("numpy") and name in _NUMPY_OK:
            if module.startswith("numpy.core") and int(np.__version__.split(".")[0]) >= 2:
                module = "numpy._core" + module[len("numpy.core") :]
            return super().find_class(module, name)
        if module in ("copyreg", "copy_reg") and name in ("_reconstructor", "__newobj__", "__newobj_ex__"):
            return getattr(copyreg, name)
        if module in ("builtins", "__builtin__") and name in _BUILTINS_OK:
            return super().find_class("builtins", name)
        if module == "_codecs" and name == "encode":
            return super().find_class(module, name)
        if module == "collections" and name == "OrderedDict":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"unexpected class {module}.{name}")


def load_mano_pkl(path: str | os.PathLike, side: str | None = None) -> HandModel:
    """Load an official MANO pickle (MANO_RIGHT.pkl / MANO_LEFT.pkl) without chumpy."""
    path = Path(path)
    if side is None:
        side = "left" if "left" in path.name.lower() else "right"
    if side not in MANO_TIP_VERTEX_IDS:
        raise HandModelError(f"unknown hand side {side!r}: expected 'right' or 'left'")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise HandModelError(f"cannot read MANO model {path}: {exc.strerror or exc}") from exc
    try:
        raw = _ManoUnpickler(io.BytesIO(data), encoding="latin1").load()
    except HandModelError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure to unpickle means a corrupt or foreign file
        msg = " ".join(str(exc).split()) or "no detail"
        raise HandModelError(f"{path}: not a readable MANO pickle ({type(exc).__name__}: {msg})") from exc
    if not isinstance(raw, dict):
        raise HandModelError(f"{path}: not a MANO pickle (top level is {type(raw).__name__}, expected dict)")
    arrays = {key: _plain(value) for key, value in raw.items() if isinstance(key, str)}
    return model_from_arrays(arrays, "mano", side, MANO_TIP_VERTEX_IDS[side], str(path))


def mano_path(mano_dir: str | os.PathLike | None = None, side: str = "right") -> Path | None:
    """The MANO pickle path from mano_dir or $CONTACTART_MANO_DIR, or None when neither is set."""
    folder = mano_dir if mano_dir is not None else os.environ.get(MANO_DIR_ENV) or None
    if folder is None:
        return None
    if side not in MANO_FILES:
        raise HandModelError(f"unknown hand side {side!r}: expected 'right' or 'left'")
    return Path(folder) / MANO_FILES[side]


def load_mano(mano_dir: str | os.PathLike | None = None, side: str = "right") -> HandModel:
    """Load the official MANO model from mano_dir (or $CONTACTART_MANO_DIR)."""
    path = mano_path(mano_dir, side)
    if path is None:
        raise HandModelError(f"no MANO folder given: pass --mano-dir or set {MANO_DIR_ENV}")
    if not path.is_file():
        raise HandModelError(f"MANO model not found: {path} (the folder must hold {MANO_FILES[side]})")
    return load_mano_pkl(path, side)


def load_hand_model(
    name: str = "auto", mano_dir: str | os.PathLike | None = None, side: str = "right"
) -> HandModel:
    """The active hand model: 'mano', 'standin', or 'auto' (MANO when a MANO folder is configured, else stand-in)."""
    if name == "auto":
        name = "mano" if mano_path(mano_dir, side) is not None else "standin"
    if name == "mano":
        return load_mano(mano_dir, side)
    if name == "standin":
        if side != "right":
            raise HandModelError("the stand-in hand is right-handed only; use MANO for left hands")
        from contactart_data.hand.standin import standin_hand_model

        return standin_hand_model()
    raise HandModelError(f"unknown hand model {name!r}: expected 'auto', 'mano' or 'standin'")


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
