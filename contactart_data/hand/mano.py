"""Official MANO pickles (MANO_RIGHT.pkl / MANO_LEFT.pkl) read without chumpy, and where to find them."""

from __future__ import annotations

import copyreg
import io
import os
import pickle
from pathlib import Path

import numpy as np

from contactart_data.conventions.keypoints import MANO_TIP_VERTEX_IDS
from contactart_data.errors import HandModelError
from contactart_data.hand.model import HandModel, model_from_arrays

MANO_DIR_ENV = "CONTACTART_MANO_DIR"
MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}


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
