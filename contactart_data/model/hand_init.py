"""The MediaPipe initial hand (issue 16): the paper starts from FrankMocap, an RGB hand estimator that needs
MANO; ours is the nearest real equivalent we have, run on the rendered RGB of the same view.

Per (episode, view, frame):
1. MediaPipe HandLandmarker (IMAGE mode, one hand) on the view's RGB: 21 image landmarks (pixels) and 21 world
   landmarks w_k (metres, about the hand's centre, camera-aligned axes);
2. lifted with the view's depth (`hand.mediapipe_depth`: the stereo depth by default, as the point clouds):
   each landmark pixel u_k with a valid depth d_k back-projects to p_k = d_k K^-1 [u_k, 1]; the hand is placed
   at t = median_k (p_k - w_k) and the keypoints are w_k + t (the world landmarks keep the hand's shape where
   the depth at a pixel hits the object behind a finger; the median rejects those pixels);
3. fitted with `hand.fit_to_keypoints` (pose, shape, translation of the dataset's hand model).

A frame where MediaPipe finds no hand, or no landmark has a valid depth, has no initial hand (`detected`
False): the hand table counts it in `detection_rate` and reports errors over detected frames only.
MediaPipe's handedness label is not used (our hands are right hands; it labels an unmirrored right hand
"Left").

Shapes: S samples.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from contactart_data.conventions.keypoints import mediapipe_to_keypoints
from contactart_data.errors import ContactArtError
from contactart_data.hand.fit import fit_to_keypoints
from contactart_data.hand.model import HandModel
from contactart_data.model.data import Samples


def _landmarker(min_confidence: float):
    try:
        from mediapipe import Image, ImageFormat
        from mediapipe.tasks.python import vision
        from mediapipe.tasks.python.core.base_options import BaseOptions
    except ImportError as exc:
        raise ContactArtError(f"the MediaPipe initial hand needs mediapipe>=1.2 (pip install "
                              f"'contactart-data[video]'): {exc}") from None
    from contactart_data.hand.mediapipe_models import ensure_hand_landmarker_task

    task = ensure_hand_landmarker_task(download=False)
    options = vision.HandLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=str(task)), running_mode=vision.RunningMode.IMAGE, num_hands=1,
        min_hand_detection_confidence=min_confidence, min_hand_presence_confidence=min_confidence)
    return vision.HandLandmarker.create_from_options(options), Image, ImageFormat.SRGB


def lift_landmarks(image_xy: np.ndarray, world: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray
                   ) -> np.ndarray | None:
    """(21, 3) camera-frame keypoints from image landmarks (21, 2) in pixels, world landmarks (21, 3) in metres
    and a depth image (H, W) in metres with intrinsics (3, 3); None when no landmark falls on a valid depth."""
    h, w = depth.shape
    u = np.clip(np.round(image_xy[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(image_xy[:, 1]).astype(int), 0, h - 1)
    d = depth[v, u].astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return None
    rays = np.linalg.inv(intrinsics) @ np.stack([image_xy[:, 0], image_xy[:, 1], np.ones(21)])
    p = (rays * d).T                                                     # (21, 3)
    t = np.median((p - world)[ok], axis=0)
    return world + t


def mediapipe_hands(path: str, samples: Samples, model: HandModel, depth: str = "stereo",
                    min_confidence: float = 0.3) -> dict[str, Any]:
    """Initial hands for every sample of `samples` (its episode, view and frame) from the RGB and depth of the
    store at `path` (the samples' version): pose (S, 48), shape (S, 10), trans (S, 3) (zeros where not
    detected), `detected` (S,) bool, and seconds per frame."""
    from contactart_data.loaders import FrameDataset

    if depth not in ("stereo", "clean"):
        raise ContactArtError(f"hand.mediapipe_depth must be stereo or clean, got {depth!r}")
    ds = FrameDataset(path, split=samples.dataset["split"], version=samples.dataset["version"],
                      categories=[samples.category], depth=samples.dataset["depth"], points=samples.dataset["points"],
                      threshold=samples.dataset["threshold"])
    want = {k: i for i, k in enumerate(zip(samples.ids["episode_id"], samples.ids["view"], samples.ids["frame"],
                                           strict=True))}
    s = len(samples)
    pose, shape, trans = np.zeros((s, 48)), np.zeros((s, 10)), np.zeros((s, 3))
    detected = np.zeros(s, dtype=bool)
    landmarker, image_cls, srgb = _landmarker(min_confidence)
    started = time.time()
    try:
        for j in range(len(ds)):
            x = ds[j]
            key = (x["episode_id"], int(x["view"]), int(x["frame"]))
            i = want.get(key)
            if i is None:
                continue
            rgb = np.ascontiguousarray(np.asarray(x["rgb"], dtype=np.uint8))
            result = landmarker.detect(image_cls(image_format=srgb, data=rgb))
            if not result.hand_landmarks:
                continue
            hgt, wid = rgb.shape[:2]
            xy = mediapipe_to_keypoints(np.array([[q.x * wid, q.y * hgt] for q in result.hand_landmarks[0]]))
            world = mediapipe_to_keypoints(np.array([[q.x, q.y, q.z] for q in result.hand_world_landmarks[0]]))
            d = np.asarray(x["stereo_depth" if depth == "stereo" else "depth"], dtype=np.float64)
            kp = lift_landmarks(xy, world, d, np.asarray(x["intrinsics"], dtype=np.float64))
            if kp is None:
                continue
            fit = fit_to_keypoints(kp, model=model)
            pose[i], shape[i], trans[i] = fit.pose, fit.shape, fit.trans
            detected[i] = True
    finally:
        landmarker.close()
    return {"pose": pose, "shape": shape, "trans": trans, "detected": detected,
            "seconds_per_frame": (time.time() - started) / max(s, 1)}


__all__ = ["lift_landmarks", "mediapipe_hands"]
