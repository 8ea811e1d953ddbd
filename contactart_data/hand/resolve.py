"""Which hand model to use: the active one (`load_hand_model`), or the one a dataset was recorded with
(`load_hand_model_for`), checked by its sha256. Every stage resolves its hand model here, once per process."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from contactart_data.errors import HandModelError
from contactart_data.hand.mano import MANO_DIR_ENV, load_mano, mano_path
from contactart_data.hand.model import HandModel, hand_model_identity

# (name, side, resolved MANO file or None) -> (model, its identity). MANO pickles take ~0.3 s to read and the
# stand-in ~1 s to build; posed_vertices and rest_hand keep one layer per model object, so one object per file.
_MODELS: dict[tuple[str, str, str | None], tuple[HandModel, dict[str, str]]] = {}


def _cached(name: str, side: str, mano_dir: str | os.PathLike | None) -> tuple[HandModel, dict[str, str]]:
    path = mano_path(mano_dir, side) if name == "mano" else None
    key = (name, side, str(Path(path).resolve()) if path is not None else None)
    if key not in _MODELS:
        if name == "mano":
            model = load_mano(mano_dir, side)
        elif name == "standin":
            if side != "right":
                raise HandModelError("the stand-in hand is right-handed only; use MANO for left hands")
            from contactart_data.hand.standin import standin_hand_model

            model = standin_hand_model()
        else:
            raise HandModelError(f"unknown hand model {name!r}: expected 'auto', 'mano' or 'standin'")
        _MODELS[key] = (model, hand_model_identity(model))
    return _MODELS[key]


def load_hand_model(
    name: str = "auto", mano_dir: str | os.PathLike | None = None, side: str = "right"
) -> HandModel:
    """The active hand model: 'mano', 'standin', or 'auto' (MANO when a MANO folder is configured, else stand-in)."""
    if name == "auto":
        name = "mano" if mano_path(mano_dir, side) is not None else "standin"
    return _cached(name, side, mano_dir)[0]


def load_hand_model_for(
    identity: dict[str, Any] | None, mano_dir: str | os.PathLike | None = None, where: str = "the dataset"
) -> HandModel:
    """The hand model a dataset was recorded with, from its identity {"name", "side", "sha256"} (`Dataset.hand_model`).

    None (a dataset with no hand yet) gives the active model. A model that is not available, or whose arrays hash
    to another sha256 than the recorded one, is a one-line HandModelError naming both hashes: posing a MANO
    dataset's hand with the stand-in (or another MANO release) would silently move every hand vertex."""
    if not identity:
        return load_hand_model("auto", mano_dir)
    name, side, want = identity.get("name"), identity.get("side", "right"), identity.get("sha256")
    if name == "mano" and mano_path(mano_dir, side) is None:
        raise HandModelError(
            f"{where} was recorded with hand model mano/{side} (sha256 {want}), but no MANO folder is set "
            f"(set {MANO_DIR_ENV} or pass --mano-dir; the stand-in cannot replace it)"
        )
    model, have = _cached(str(name), str(side), mano_dir)
    if want and have["sha256"] != want:
        raise HandModelError(
            f"{where} was recorded with hand model {name}/{side} sha256 {want}, but the available {have['name']} "
            f"hashes to {have['sha256']}"
        )
    return model
