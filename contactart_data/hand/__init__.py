"""Hand model: MANO-compatible differentiable layer, bundled stand-in hand, physical SAPIEN hand, keypoint fitting."""

from __future__ import annotations

from contactart_data.hand.fit import FitResult, fit_to_keypoints
from contactart_data.hand.layer import HandLayer, HandOutput, posed_vertices, rest_hand, rest_wrist
from contactart_data.hand.limits import JOINT_LIMITS, joint_limits, sample_pose_in_limits
from contactart_data.hand.mano import MANO_DIR_ENV, load_mano, load_mano_pkl
from contactart_data.hand.model import HandModel, hand_model_identity
from contactart_data.hand.resolve import load_hand_model, load_hand_model_for
from contactart_data.hand.standin import standin_hand_model


def __getattr__(name: str):
    # SimHand imports sapien (slow, heavy): load it only when asked for.
    if name in ("SimHand", "DriveGains"):
        from contactart_data.hand import sim_hand

        return getattr(sim_hand, name)
    raise AttributeError(name)


__all__ = [
    "JOINT_LIMITS",
    "MANO_DIR_ENV",
    "DriveGains",
    "FitResult",
    "HandLayer",
    "HandModel",
    "HandOutput",
    "SimHand",
    "fit_to_keypoints",
    "hand_model_identity",
    "joint_limits",
    "load_hand_model",
    "load_hand_model_for",
    "load_mano",
    "load_mano_pkl",
    "posed_vertices",
    "rest_hand",
    "rest_wrist",
    "sample_pose_in_limits",
    "standin_hand_model",
]
