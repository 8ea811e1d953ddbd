"""The video operator: single-camera teleoperation from a hand video (or a live camera), as the reference system did.

detect   MediaPipe HandLandmarker (tasks API, VIDEO mode): 21 image + 21 world landmarks per frame
fill     frames without a hand are interpolated (flagged); too many missing is an error
fit      fit_to_keypoints on the world landmarks (sequence: warm start + smoothing) -> MANO pose per frame,
         in MediaPipe's camera-aligned, hand-centred world frame (global rotation included)
place    camera-frame translation from a pinhole model: the fitted hand's palm (constant metric size) is
         matched to the palm's image landmarks by linear least squares (known rotation, unknown translation)
map      camera axes -> object axes (the camera stands where the object is, looking at the operator), the
         start pose to `standoff` in front of the interaction target, motion scaled by `motion_scale`
result   a MANO Trajectory in the object frame at `fps`, for record_episode(operator="trajectory")
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from contactart_data.conventions.keypoints import mediapipe_to_keypoints
from contactart_data.errors import ContactArtError
from contactart_data.hand.fit import fit_to_keypoints
from contactart_data.hand.layer import HandLayer, rest_hand
from contactart_data.hand.model import HandModel
from contactart_data.hand.resolve import load_hand_model
from contactart_data.hand.rotations import axis_angle_to_matrix_np, matrix_to_axis_angle_np
from contactart_data.record.trajectory import Trajectory

# Palm keypoints rigid with the wrist, without thumb1 (MANO's thumb1 sits far from MediaPipe's THUMB_CMC).
PLACE_KEYPOINTS = (0, 5, 9, 13, 17)


class VideoError(ContactArtError):
    """A hand video cannot be read, or holds too little hand to teleoperate with."""


def _number(name: str, value: object) -> float:
    """`value` as a finite float, or a one-line VideoError naming the parameter."""
    # bool is an int to Python, but fps=True is a mistake, not 1 fps.
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise VideoError(f"{name}= must be a number, got {value!r}")
    if not np.isfinite(value):
        raise VideoError(f"{name}= must be finite, got {value}")
    return float(value)


def _positive(name: str, value: object) -> None:
    if not _number(name, value) > 0:
        raise VideoError(f"{name}= must be positive, got {value}")


def _non_negative(name: str, value: object) -> None:
    if not _number(name, value) >= 0:
        raise VideoError(f"{name}= must be non-negative, got {value}")


def _integer(name: str, value: object, least: int, none: str = "") -> None:
    """An int (not a bool) >= least; `none` says what None means where None is allowed."""
    if value is None and none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        also = f" or None ({none})" if none else ""
        raise VideoError(f"{name}= must be an integer >= {least}{also}, got {value!r}")


def _motion_scale(value: float | tuple[float, float, float]) -> np.ndarray:
    """motion_scale as a factor per camera axis [3] (float64), or a one-line VideoError."""
    try:
        scale = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    except (TypeError, ValueError):
        raise VideoError(f"motion_scale= must be one number or three (x, y, z), got {value!r}") from None
    if not np.all(np.isfinite(scale)):
        raise VideoError(f"motion_scale= must be finite, got {value}")
    if np.any(scale < 0):
        raise VideoError(f"motion_scale= must be non-negative, got {value}")
    return scale


@dataclass(frozen=True)
class VideoOptions:
    """How a hand video becomes a trajectory: record clock, camera, workspace mapping, fit and detector.

    The defaults are the reference system's setting: a phone camera at 15 fps, a 60-degree horizontal view,
    and the zero-shape hand that record_episode's physical hand uses.
    """

    fps: float = 15.0  # record clock: the video frame nearest each k / fps is used, and the result's clock
    focal_px: float | None = None  # pinhole focal length in pixels; None: from fov_deg and the video's width
    fov_deg: float = 60.0  # horizontal field of view in degrees, used when focal_px is None
    motion_scale: float | tuple[float, float, float] = 1.0  # motion factor: one, or per camera axis x, y, z
    max_frames: int | None = None  # at most this many frames; None: the whole video (give it for a camera)
    standoff: float = 0.13  # m, the start palm's distance in front of the target along -approach
    target_link: str | None = None  # the movable part to approach; None: record_episode's (the first)
    fit_shape: bool = False  # also fit the hand's shape (the physical hand uses the zero shape)
    mirror: bool | None = None  # mirror the landmarks in x; None: when the handedness is not the model's side
    smooth_s: float = 0.07  # s, sigma of the Gaussian smoothing the camera-frame translation (0: none)
    max_missing: float = 0.25  # the largest fraction of used frames without a hand (they are interpolated)
    fit_iterations: int = 30  # L-BFGS iterations per frame of the sequence fit
    fit_smooth: float = 0.1  # temporal smoothing weight of the sequence fit
    model_path: str | os.PathLike | None = None  # MediaPipe HandLandmarker .task; None: the cached bundle
    video_fps: float | None = None  # overrides the file's frame rate (for files without one); None: file's

    def check(self) -> VideoOptions:
        """Raise VideoError naming the first bad option by its parameter name; return self.

        Only what the values alone decide: the video, the asset and the hand are checked where they are used.
        """
        _positive("fps", self.fps)
        if self.focal_px is not None:
            _positive("focal_px", self.focal_px)
        # Outside (1, 179) degrees the pinhole focal length is degenerate (or negative): a typo, not a lens.
        if not 1.0 < _number("fov_deg", self.fov_deg) < 179.0:
            raise VideoError(f"fov_deg= must be in (1, 179), got {self.fov_deg}")
        _motion_scale(self.motion_scale)
        # One frame cannot make a trajectory (the fit and the resampling need a time span).
        _integer("max_frames", self.max_frames, 2, none="the whole video")
        _non_negative("standoff", self.standoff)
        if self.target_link is not None and not isinstance(self.target_link, str):
            raise VideoError(f"target_link= must be a link name or None, got {self.target_link!r}")
        if not isinstance(self.fit_shape, (bool, np.bool_)):
            raise VideoError(f"fit_shape= must be True or False, got {self.fit_shape!r}")
        if self.mirror is not None and not isinstance(self.mirror, (bool, np.bool_)):
            raise VideoError(f"mirror= must be True, False or None (by handedness), got {self.mirror!r}")
        _non_negative("smooth_s", self.smooth_s)
        if not 0.0 <= _number("max_missing", self.max_missing) <= 1.0:
            raise VideoError(f"max_missing= must be a fraction in [0, 1], got {self.max_missing}")
        _integer("fit_iterations", self.fit_iterations, 1)
        _non_negative("fit_smooth", self.fit_smooth)
        if self.model_path is not None and not isinstance(self.model_path, (str, os.PathLike)):
            raise VideoError(f"model_path= must be a path or None (the cached one), got {self.model_path!r}")
        if self.video_fps is not None:
            _positive("video_fps", self.video_fps)
        return self


@dataclass
class Detections:
    """MediaPipe's output for the frames used, in our keypoint order."""

    timestamps: np.ndarray  # [N] s, video time of each used frame
    frame_index: np.ndarray  # [N] index of the frame in the video (-1 for live capture)
    image: np.ndarray  # [N, 21, 3] normalised x (of width), y (of height), relative z; NaN where no hand
    world: np.ndarray  # [N, 21, 3] m, camera-aligned (x right, y down, z away), hand-centred; NaN if none
    detected: np.ndarray  # [N] bool
    handedness: list[str]  # per used frame: "Right", "Left" or "" when no hand
    width: int
    height: int
    video_fps: float
    frames_read: int
    seconds: float


@dataclass
class VideoReport:
    """What the video operator measured; `as_dict()` goes into the episode's operator attributes."""

    source: str
    video_fps: float
    width: int
    height: int
    frames_read: int
    frames_used: int
    detected: int
    detection_rate: float
    interpolated_frames: list[int]
    handedness: str
    mirrored: bool
    focal_px: float
    motion_scale: list[float]
    standoff: float
    target_link: str
    fit_error_mm: dict  # mean / p95 / max, raw and after per-frame rigid alignment, on detected frames
    depth_m: dict  # min / median / max camera distance of the palm
    reprojection_px: (
        float  # mean image distance of the placed palm keypoints from MediaPipe's (before smoothing)
    )
    start_palm_angle_deg: float  # angle between the palm normal and the approach direction at the start
    seconds: dict = field(default_factory=dict)  # detect / fit / total, and per frame

    def as_dict(self) -> dict:
        """Plain values for JSON."""
        return asdict(self)


# --- 1. detect ----------------------------------------------------------------------------------------------
def _open_capture(source: str | os.PathLike | int):
    import cv2

    if isinstance(source, int):
        cap = cv2.VideoCapture(source)
        if not cap.isOpened():
            raise VideoError(f"cannot open camera {source}")
        return cap
    path = Path(source)
    if not path.is_file():
        raise VideoError(f"video file not found: {path}")
    cap = cv2.VideoCapture(str(path))
    ok = cap.isOpened() and cap.grab()
    if not ok:
        cap.release()
        raise VideoError(f"{path}: not a readable video (no frame could be decoded)")
    cap.release()
    return cv2.VideoCapture(str(path))  # reopened: the probe consumed the first frame


def _frames(cap, live: bool, fps: float, video_fps: float, max_frames: int | None):
    """Yield (video time, frame index, BGR image) at about `fps`; frames in between are grabbed, not converted."""
    if live:
        start, last, n = time.monotonic(), -np.inf, 0
        while max_frames is None or n < max_frames:
            ok, image = cap.read()
            if not ok:
                return
            t = time.monotonic() - start
            if t - last >= 0.999 / fps:
                last, n = t, n + 1
                yield t, -1, image
        return
    # The video frame nearest to each record time k / fps (every frame when fps >= video_fps).
    step = video_fps / fps
    k, index = 0, 0
    while max_frames is None or k < max_frames:
        want = int(round(k * step)) if step > 1 else index
        while index < want:
            if not cap.grab():
                return
            index += 1
        ok, image = cap.read()
        if not ok:
            return
        yield index / video_fps, index, image
        index += 1
        k += 1


def detect_hands(
    source: str | os.PathLike | int,
    *,
    fps: float = 15.0,
    max_frames: int | None = None,
    model_path: str | os.PathLike | None = None,
    min_confidence: float = 0.5,
    video_fps: float | None = None,
) -> Detections:
    """Run MediaPipe HandLandmarker (VIDEO mode) on the frames of `source` nearest to each 1/fps step."""
    import cv2

    live = isinstance(source, int)
    cap = _open_capture(source)  # a bad input is reported before anything else is loaded
    try:
        vision, mp_image, base_options = _mediapipe()
        from contactart_data.record.mediapipe_models import ensure_hand_landmarker_task

        task = Path(model_path) if model_path is not None else ensure_hand_landmarker_task()
        vfps = float(video_fps or cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not live and not (np.isfinite(vfps) and vfps > 0):
            raise VideoError(f"{source}: the video has no frame rate; pass video_fps")
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        options = vision.HandLandmarkerOptions(
            base_options=base_options(model_asset_path=str(task)),
            running_mode=vision.RunningMode.VIDEO,
            num_hands=1,
            min_hand_detection_confidence=min_confidence,
            min_hand_presence_confidence=min_confidence,
            min_tracking_confidence=min_confidence,
        )
        try:
            landmarker = vision.HandLandmarker.create_from_options(options)
        except (RuntimeError, ValueError) as exc:
            raise ContactArtError(
                f"{task}: MediaPipe cannot load the hand model ({str(exc).splitlines()[0]})"
            ) from None
        start = time.perf_counter()
        ts, idx, image, world, hand = [], [], [], [], []
        with landmarker:
            for t, i, bgr in _frames(cap, live, fps, vfps or fps, max_frames):
                height, width = bgr.shape[:2]
                rgb = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                result = landmarker.detect_for_video(
                    mp_image(image_format=_srgb(), data=rgb), int(round(t * 1000.0))
                )
                ts.append(t)
                idx.append(i)
                if result.hand_landmarks:
                    image.append([[p.x, p.y, p.z] for p in result.hand_landmarks[0]])
                    world.append([[p.x, p.y, p.z] for p in result.hand_world_landmarks[0]])
                    hand.append(result.handedness[0][0].category_name)
                else:
                    image.append(np.full((21, 3), np.nan))
                    world.append(np.full((21, 3), np.nan))
                    hand.append("")
        frames_read = (idx[-1] + 1) if idx and not live else len(idx)
    finally:
        cap.release()
    if not ts:
        raise VideoError(f"{source}: no frame could be read")
    image_arr = mediapipe_to_keypoints(np.asarray(image, dtype=np.float64))
    world_arr = mediapipe_to_keypoints(np.asarray(world, dtype=np.float64))
    return Detections(
        timestamps=np.asarray(ts, dtype=np.float64),
        frame_index=np.asarray(idx, dtype=np.int64),
        image=image_arr,
        world=world_arr,
        detected=np.isfinite(world_arr).all(axis=(1, 2)),
        handedness=hand,
        width=width,
        height=height,
        video_fps=vfps if vfps > 0 else fps,
        frames_read=frames_read,
        seconds=time.perf_counter() - start,
    )


def _mediapipe():
    """The tasks API pieces, or one clear error naming the extra to install."""
    try:
        from mediapipe import Image
        from mediapipe.tasks.python import vision
        from mediapipe.tasks.python.core.base_options import BaseOptions
    except ImportError as exc:
        raise ContactArtError(
            f"the video operator needs mediapipe>=1.2 (pip install 'contactart-data[video]'): {exc}"
        ) from None
    return vision, Image, BaseOptions


def _srgb():
    from mediapipe import ImageFormat

    return ImageFormat.SRGB


# --- 2. fill ------------------------------------------------------------------------------------------------
def fill_missing(values: np.ndarray, detected: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation in time over the frames without a hand (held constant before the first, after the last)."""
    out = values.copy()
    flat = out.reshape(len(t), -1)
    good = np.flatnonzero(detected)
    for j in range(flat.shape[1]):
        flat[:, j] = np.interp(t, t[good], flat[good, j])
    return out


# --- 3. place -----------------------------------------------------------------------------------------------
def focal_length(width: int, focal_px: float | None, fov_deg: float) -> float:
    """Focal length in pixels: the flag, else from the horizontal field of view."""
    if focal_px is not None:
        if not focal_px > 0:
            raise VideoError(f"focal_px= must be positive, got {focal_px}")
        return float(focal_px)
    if not 1.0 < fov_deg < 179.0:
        raise VideoError(f"fov_deg= must be in (1, 179), got {fov_deg}")
    return 0.5 * width / np.tan(np.radians(0.5 * fov_deg))


def place_in_camera(
    points: np.ndarray, image: np.ndarray, width: int, height: int, focal: float
) -> np.ndarray:
    """Per-frame camera translation c [N,3] such that points + c project onto the image landmarks.

    points [N,K,3] metric, camera-aligned (the fitted hand); image [N,K,2] normalised. For a pinhole camera
    u = f (X + cx) / (Z + cz) is linear in c once multiplied out, so this is a small least-squares solve: depth
    follows from the hand's apparent size, x and y from back-projection.
    """
    u = image[..., 0] * width - 0.5 * width
    v = image[..., 1] * height - 0.5 * height
    out = np.zeros((len(points), 3))
    k = points.shape[1]
    for i in range(len(points)):
        x, y, z = points[i].T
        a = np.zeros((2 * k, 3))
        a[:k, 0], a[:k, 2] = focal, -u[i]
        a[k:, 1], a[k:, 2] = focal, -v[i]
        b = np.concatenate([u[i] * z - focal * x, v[i] * z - focal * y])
        out[i] = np.linalg.lstsq(a, b, rcond=None)[0]
    return out


def _reprojection_px(points: np.ndarray, image: np.ndarray, det: Detections, focal: float) -> float:
    """Mean pixel distance between the placed palm points' projections and MediaPipe's image landmarks."""
    size = np.array([det.width, det.height], dtype=np.float64)
    proj = focal * points[..., :2] / points[..., 2:] + 0.5 * size
    return float(np.linalg.norm(proj - image * size, axis=-1).mean())


def _smooth(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    if sigma_frames <= 0 or len(x) < 3:
        return x
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(x, sigma_frames, axis=0, mode="nearest")


# --- 4. map to the workspace --------------------------------------------------------------------------------
def camera_to_object(approach: np.ndarray) -> np.ndarray:
    """Rotation taking camera axes (x right, y down, z away from the camera) to object axes.

    The camera stands in for the object, looking at the operator: reaching toward the camera (-z) moves along
    `approach` into the object, the camera's down is the object's down (-z; +x when approaching vertically),
    so a palm shown to the camera faces the target.
    """
    toward = np.asarray(approach, dtype=np.float64)
    toward = toward / np.linalg.norm(toward)
    up = np.array([0.0, 0.0, 1.0]) if abs(toward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    up = up - toward * (up @ toward)
    up /= np.linalg.norm(up)
    z_cam, y_cam = -toward, -up
    return np.stack([np.cross(y_cam, z_cam), y_cam, z_cam], axis=1)  # columns: images of x, y, z


def _target_part(meta: dict, target_link: str | None) -> dict:
    from contactart_data.record.scripted import movable_parts

    parts = movable_parts(meta)
    if not parts:
        raise VideoError(f"asset {meta.get('id')} has no movable part with an interaction target")
    if target_link is None:
        return parts[0]  # record_episode's trajectory operator targets the same part
    for part in parts:
        if part["link"] == target_link:
            return part
    raise VideoError(
        f"asset {meta.get('id')} has no movable part {target_link!r}: {[p['link'] for p in parts]}"
    )


def _unwrap_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle [T,3] made continuous in time (r and r - 2 pi r/|r| are the same rotation), for interpolation."""
    out = rotvec.copy()
    for i in range(1, len(out)):
        r = out[i]
        angle = np.linalg.norm(r)
        if angle < 1e-9:
            continue
        axis = r / angle
        options = [axis * (angle + 2 * np.pi * k) for k in (-2, -1, 0, 1)]
        out[i] = min(options, key=lambda c: float(np.linalg.norm(c - out[i - 1])))
    return out


def _rigid_error(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-keypoint error [N,21] after the best per-frame rotation + translation (Kabsch)."""
    errs = []
    for p, q in zip(pred, target, strict=True):
        cp, cq = p.mean(0), q.mean(0)
        u, _, vt = np.linalg.svd((p - cp).T @ (q - cq))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        errs.append(np.linalg.norm((p - cp) @ r.T - (q - cq), axis=1))
    return np.asarray(errs)


def _stats_mm(err: np.ndarray) -> dict:
    return {
        "mean": round(float(err.mean() * 1e3), 3),
        "p95": round(float(np.percentile(err, 95) * 1e3), 3),
        "max": round(float(err.max() * 1e3), 3),
    }


# --- the operator, phase by phase ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Landmarks:
    """Phase 1's output: MediaPipe's landmarks with the gaps filled, mirrored to the hand model's side."""

    det: Detections  # the raw detections (timestamps [N], detected [N], sizes, timings)
    image: np.ndarray  # [N, 21, 3] normalised image landmarks, filled, x mirrored when `mirrored`
    world: np.ndarray  # [N, 21, 3] m, camera-aligned world landmarks, filled, x negated when `mirrored`
    handedness: str  # MediaPipe's majority label over the detected frames: "Right" or "Left"
    mirrored: bool


@dataclass(frozen=True)
class _HandFit:
    """Phase 2's output: the hand model fitted to the world landmarks, in MediaPipe's camera-aligned frame."""

    pose: np.ndarray  # [N, 48] axis-angle; the global rotation (first 3) is in camera axes
    trans: np.ndarray  # [N, 3] m
    shape: np.ndarray  # [10] float64 (zeros unless fit_shape)
    keypoints: np.ndarray  # [N, 21, 3] m, the fitted hand's keypoints
    rest_wrist: np.ndarray  # [3] m, rest J0 of `shape`: the centre the global rotation turns about
    rest_palm: np.ndarray  # [3] m, rest centre of the PLACE_KEYPOINTS of `shape`
    raw_err: np.ndarray  # [D, 21] m, |fitted - landmark| on the D detected frames
    rigid_err: np.ndarray  # [D, 21] m, the same after a per-frame rigid alignment
    seconds: float


@dataclass(frozen=True)
class _Placement:
    """Phase 3's output: the hand placed in the camera's frame."""

    focal: float  # px
    rot_cam: np.ndarray  # [N, 3, 3] the hand's global rotation in camera axes
    palm_cam: np.ndarray  # [N, 3] m, palm centre in the camera frame (x right, y down, z away), smoothed
    reprojection_px: float  # px, mean error of the placed palm keypoints (unsmoothed), detected frames


@dataclass(frozen=True)
class _Mapped:
    """Phase 4's output: MANO parameters in the object frame, per used frame."""

    pose: np.ndarray  # [N, 48] axis-angle, global rotation in object axes, unwrapped over time
    trans: np.ndarray  # [N, 3] m
    scale: np.ndarray  # [3] the motion scale per camera axis
    palm_angle_deg: float  # angle between the start palm's normal and the approach direction


def _detect(source: str | os.PathLike | int, options: VideoOptions, side: str) -> _Landmarks:
    """1. Detect the hand in the frames at `options.fps`, fill the frames without one, mirror to `side`.

    A VideoError when fewer than 2 frames are read, or too few of them (max_missing) show a hand.
    """
    det = detect_hands(
        source,
        fps=options.fps,
        max_frames=options.max_frames,
        model_path=options.model_path,
        video_fps=options.video_fps,
    )
    n, found = len(det.timestamps), int(det.detected.sum())
    if n < 2:
        raise VideoError(f"{source}: needs at least 2 frames, got {n}")
    missing = 1.0 - found / n
    if found < 2 or missing > options.max_missing:
        raise VideoError(
            f"{source}: a hand was found in {found} of {n} frames ({missing:.0%} missing, at most "
            f"{options.max_missing:.0%} allowed); show one hand clearly to the camera"
        )
    image = fill_missing(det.image, det.detected, det.timestamps)
    world = fill_missing(det.world, det.detected, det.timestamps)
    labels = [h for h in det.handedness if h]
    handedness = max(set(labels), key=labels.count)
    mirror = options.mirror
    if mirror is None:
        # A left hand drives a right-handed model as its mirror image (and vice versa).
        mirror = handedness.lower() != side
    if mirror:
        image[..., 0] = 1.0 - image[..., 0]
        world[..., 0] = -world[..., 0]
    return _Landmarks(det, image, world, handedness, bool(mirror))


def _fit(marks: _Landmarks, model: HandModel, options: VideoOptions) -> _HandFit:
    """2. Fit the hand model to the world landmarks [N, 21, 3] as one sequence, and measure the fit.

    The fit runs in MediaPipe's world frame (camera-aligned), so its global rotation is the camera-frame one.
    """
    t_fit = time.perf_counter()
    layer = HandLayer(model, dtype=torch.float64)
    fit = fit_to_keypoints(
        marks.world,
        shape=None if options.fit_shape else np.zeros(10),
        layer=layer,
        max_iter=options.fit_iterations,
        w_smooth=options.fit_smooth,
    )
    shape = np.asarray(fit.shape, dtype=np.float64)
    n = len(fit.pose)
    with torch.no_grad():
        out = layer(
            torch.tensor(fit.pose), torch.tensor(np.tile(shape, (n, 1))), torch.tensor(fit.trans),
            return_vertices=False,
        )  # fmt: skip
    # The project's one rest pose (full-mesh float64 path), so the palm centre placed here is the one the
    # label stage and the loaders compute from the same shape.
    rest_joints, rest_keypoints = rest_hand(model, shape)
    fitted = out.keypoints.numpy()
    seconds = time.perf_counter() - t_fit
    good = marks.det.detected
    return _HandFit(
        pose=fit.pose,
        trans=fit.trans,
        shape=shape,
        keypoints=fitted,
        rest_wrist=rest_joints[0],
        rest_palm=rest_keypoints[list(PLACE_KEYPOINTS)].mean(0),
        raw_err=np.linalg.norm(fitted[good] - marks.world[good], axis=-1),
        rigid_err=_rigid_error(fitted[good], marks.world[good]),
        seconds=seconds,
    )


def _place(marks: _Landmarks, fit: _HandFit, options: VideoOptions) -> _Placement:
    """3. Place the fitted hand in the camera frame: palm centre [N, 3] and global rotation [N, 3, 3].

    The fitted hand has a constant metric size, so its palm's apparent size in the image gives the depth.
    """
    det = marks.det
    focal = focal_length(det.width, options.focal_px, options.fov_deg)
    palm = list(PLACE_KEYPOINTS)
    good = det.detected
    offset = place_in_camera(fit.keypoints[:, palm], marks.image[:, palm, :2], det.width, det.height, focal)
    reproj = _reprojection_px(
        fit.keypoints[good][:, palm] + offset[good, None], marks.image[good][:, palm, :2], det, focal
    )
    offset = _smooth(offset, options.smooth_s * options.fps)
    rot_cam = axis_angle_to_matrix_np(fit.pose[:, :3])
    j0 = fit.rest_wrist
    palm_cam = np.einsum("nij,j->ni", rot_cam, fit.rest_palm - j0) + j0 + fit.trans + offset
    return _Placement(focal, rot_cam, palm_cam, reproj)


def _map_to_object(placed: _Placement, fit: _HandFit, part: dict, options: VideoOptions) -> _Mapped:
    """4. Map camera-frame motion to the object frame: pose [N, 48] and translation [N, 3].

    The start palm goes `standoff` in front of the part's interaction target, then the operator's motion
    follows, scaled per camera axis by `motion_scale`.
    """
    scale = _motion_scale(options.motion_scale)
    approach = np.asarray(part["interaction_target"]["approach"], dtype=np.float64)
    approach /= np.linalg.norm(approach)
    cam_to_obj = camera_to_object(approach)
    goal = np.asarray(part["interaction_target"]["center"], dtype=np.float64) - options.standoff * approach
    palm_cam = placed.palm_cam
    palm_obj = goal + ((palm_cam - palm_cam[0]) * scale) @ cam_to_obj.T
    rot_obj = cam_to_obj @ placed.rot_cam
    j0 = fit.rest_wrist
    trans_obj = palm_obj - np.einsum("nij,j->ni", rot_obj, fit.rest_palm - j0) - j0
    pose = fit.pose.copy()
    pose[:, :3] = _unwrap_rotvec(matrix_to_axis_angle_np(rot_obj))
    # Palm normal at the start: the model frame's -y (MANO right and left, and the stand-in).
    normal = rot_obj[0] @ np.array([0.0, -1.0, 0.0])
    palm_angle = float(np.degrees(np.arccos(np.clip(normal @ approach, -1.0, 1.0))))
    return _Mapped(pose, trans_obj, scale, palm_angle)


def _resample(t: np.ndarray, mapped: _Mapped, shape: np.ndarray, fps: float) -> Trajectory:
    """5. Resample the per-frame parameters (video times t [N]) onto the record clock k / fps from t[0].

    The result is float32, as record_episode stores it: pose [T, 48], trans [T, 3], shape [10].
    """
    raw = Trajectory(t - t[0], mapped.pose, mapped.trans, shape.astype(np.float32), None, "object")
    grid = np.arange(int(np.floor(raw.timestamps[-1] * fps + 1e-6)) + 1) / fps
    traj = raw.sample(grid)
    return Trajectory(grid, traj.hand_pose.astype(np.float32), traj.hand_trans.astype(np.float32),
                      shape.astype(np.float32), None, "object")  # fmt: skip


def _report(
    source: str,
    marks: _Landmarks,
    fit: _HandFit,
    placed: _Placement,
    mapped: _Mapped,
    part: dict,
    options: VideoOptions,
    t_start: float,
) -> VideoReport:
    """6. Report what the phases measured, rounded for the episode's attributes (t_start: at entry)."""
    det = marks.det
    n, found = len(det.timestamps), int(det.detected.sum())
    depth = placed.palm_cam[:, 2]
    total = time.perf_counter() - t_start
    return VideoReport(
        source=source,
        video_fps=det.video_fps,
        width=det.width,
        height=det.height,
        frames_read=det.frames_read,
        frames_used=n,
        detected=found,
        detection_rate=round(found / n, 4),
        interpolated_frames=[int(i) for i in np.flatnonzero(~det.detected)],
        handedness=marks.handedness,
        mirrored=marks.mirrored,
        focal_px=round(float(placed.focal), 3),
        motion_scale=[float(s) for s in mapped.scale],
        standoff=float(options.standoff),
        target_link=part["link"],
        fit_error_mm={"raw": _stats_mm(fit.raw_err), "rigid_aligned": _stats_mm(fit.rigid_err)},
        depth_m={
            "min": round(float(depth.min()), 4),
            "median": round(float(np.median(depth)), 4),
            "max": round(float(depth.max()), 4),
        },
        reprojection_px=round(placed.reprojection_px, 3),
        start_palm_angle_deg=round(mapped.palm_angle_deg, 2),
        seconds={
            "detect": round(det.seconds, 3),
            "fit": round(fit.seconds, 3),
            "total": round(total, 3),
            "per_frame": round(total / n, 4),
        },
    )


def video_trajectory(
    video_path: str | os.PathLike | int,
    meta: dict,
    options: VideoOptions | None = None,
    *,
    hand_model: HandModel | None = None,
) -> tuple[Trajectory, VideoReport]:
    """A MANO trajectory in the object frame at `options.fps` from a hand video (path) or a camera index.

    options: VideoOptions (None: the defaults), checked first. hand_model: the hand to fit (None: the active
    one, `load_hand_model()`); its side decides the mirroring when options.mirror is None. meta: the asset's
    metadata, whose movable part (options.target_link, else the first) gives the interaction target.
    Returns the trajectory and a VideoReport; errors are one-line VideoErrors (ContactArtErrors).
    """
    t_start = time.perf_counter()
    if options is None:
        options = VideoOptions()
    elif not isinstance(options, VideoOptions):
        raise TypeError(f"options must be a VideoOptions, got {type(options).__name__}")
    options.check()
    if not isinstance(video_path, int):
        _open_capture(video_path).release()  # a missing or unreadable file fails first, in one line
    model = hand_model if hand_model is not None else load_hand_model()
    part = _target_part(meta, options.target_link)

    marks = _detect(video_path, options, model.side)
    fit = _fit(marks, model, options)
    placed = _place(marks, fit, options)
    mapped = _map_to_object(placed, fit, part, options)
    traj = _resample(marks.det.timestamps, mapped, fit.shape, options.fps)
    return traj, _report(str(video_path), marks, fit, placed, mapped, part, options, t_start)
