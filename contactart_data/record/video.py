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
from contactart_data.hand.layer import HandLayer
from contactart_data.hand.model import HandModel, load_hand_model
from contactart_data.hand.rotations import axis_angle_to_matrix_np, matrix_to_axis_angle_np
from contactart_data.record.trajectory import Trajectory

# Palm keypoints rigid with the wrist, without thumb1 (MANO's thumb1 sits far from MediaPipe's THUMB_CMC).
PLACE_KEYPOINTS = (0, 5, 9, 13, 17)


class VideoError(ContactArtError):
    """A hand video cannot be read, or holds too little hand to teleoperate with."""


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
            raise VideoError(f"focal_px must be positive, got {focal_px}")
        return float(focal_px)
    if not 1.0 < fov_deg < 179.0:
        raise VideoError(f"fov_deg must be in (1, 179), got {fov_deg}")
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


def video_trajectory(
    video_path: str | os.PathLike | int,
    meta: dict,
    *,
    fps: float = 15.0,
    focal_px: float | None = None,
    fov_deg: float = 60.0,
    motion_scale: float | tuple[float, float, float] = 1.0,
    max_frames: int | None = None,
    standoff: float = 0.13,
    target_link: str | None = None,
    hand_model: HandModel | None = None,
    fit_shape: bool = False,
    mirror: bool | None = None,
    smooth_s: float = 0.07,
    max_missing: float = 0.25,
    fit_iterations: int = 30,
    fit_smooth: float = 0.1,
    model_path: str | os.PathLike | None = None,
    video_fps: float | None = None,
) -> tuple[Trajectory, VideoReport]:
    """A MANO trajectory in the object frame at `fps` from a hand video (path) or a camera index, and a report.

    motion_scale multiplies the operator's motion (one value, or one per camera axis x, y, z: e.g. (1, 1, 0.5)
    damps monocular depth); standoff is the palm's start distance in front of the target along -approach;
    mirror=None mirrors when MediaPipe's handedness differs from the hand model's side; fit_shape also fits the
    hand's shape (record_episode's physical hand uses the zero shape).
    """
    t_start = time.perf_counter()
    if not isinstance(video_path, int):
        _open_capture(video_path).release()  # a missing or unreadable file fails first, in one line
    model = hand_model if hand_model is not None else load_hand_model()
    part = _target_part(meta, target_link)
    scale = np.broadcast_to(np.asarray(motion_scale, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(scale)) or np.any(scale < 0):
        raise VideoError(f"motion_scale must be non-negative, got {motion_scale}")
    if not fps > 0:
        raise VideoError(f"fps must be positive, got {fps}")

    det = detect_hands(video_path, fps=fps, max_frames=max_frames, model_path=model_path, video_fps=video_fps)
    n, found = len(det.timestamps), int(det.detected.sum())
    source = str(video_path)
    if n < 2:
        raise VideoError(f"{source}: needs at least 2 frames, got {n}")
    missing = 1.0 - found / n
    if found < 2 or missing > max_missing:
        raise VideoError(
            f"{source}: a hand was found in {found} of {n} frames ({missing:.0%} missing, at most "
            f"{max_missing:.0%} allowed); show one hand clearly to the camera"
        )
    t = det.timestamps
    image = fill_missing(det.image, det.detected, t)
    world = fill_missing(det.world, det.detected, t)
    labels = [h for h in det.handedness if h]
    handedness = max(set(labels), key=labels.count)
    if mirror is None:
        # A left hand drives a right-handed model as its mirror image (and vice versa).
        mirror = handedness.lower() != model.side
    if mirror:
        image[..., 0] = 1.0 - image[..., 0]
        world[..., 0] = -world[..., 0]

    # 2. Fit, in MediaPipe's world frame (camera-aligned), so the global rotation is the camera-frame one.
    t_fit = time.perf_counter()
    layer = HandLayer(model, dtype=torch.float64)
    fit = fit_to_keypoints(
        world,
        shape=None if fit_shape else np.zeros(10),
        layer=layer,
        max_iter=fit_iterations,
        w_smooth=fit_smooth,
    )
    shape = np.asarray(fit.shape, dtype=np.float64)
    with torch.no_grad():
        out = layer(
            torch.tensor(fit.pose), torch.tensor(np.tile(shape, (n, 1))), torch.tensor(fit.trans),
            return_vertices=False,
        )  # fmt: skip
        rest = layer(
            torch.zeros(1, 48, dtype=torch.float64), torch.tensor(shape[None]), return_vertices=False
        )
    fitted = out.keypoints.numpy()
    fit_seconds = time.perf_counter() - t_fit
    good = det.detected
    raw_err = np.linalg.norm(fitted[good] - world[good], axis=-1)
    rigid_err = _rigid_error(fitted[good], world[good])

    # 3. Place: the fitted hand has a constant metric size, so its palm's apparent size gives the depth.
    focal = focal_length(det.width, focal_px, fov_deg)
    palm = list(PLACE_KEYPOINTS)
    offset = place_in_camera(fitted[:, palm], image[:, palm, :2], det.width, det.height, focal)
    reproj = _reprojection_px(
        fitted[good][:, palm] + offset[good, None], image[good][:, palm, :2], det, focal
    )
    offset = _smooth(offset, smooth_s * fps)
    rot_cam = axis_angle_to_matrix_np(fit.pose[:, :3])
    rest_joints = rest.joints[0].numpy()
    rest_palm = rest.keypoints[0].numpy()[palm].mean(0)
    j0 = rest_joints[0]
    palm_cam = np.einsum("nij,j->ni", rot_cam, rest_palm - j0) + j0 + fit.trans + offset

    # 4. Map: start palm to `standoff` in front of the target, then the operator's motion, scaled.
    approach = np.asarray(part["interaction_target"]["approach"], dtype=np.float64)
    approach /= np.linalg.norm(approach)
    cam_to_obj = camera_to_object(approach)
    goal = np.asarray(part["interaction_target"]["center"], dtype=np.float64) - standoff * approach
    palm_obj = goal + ((palm_cam - palm_cam[0]) * scale) @ cam_to_obj.T
    rot_obj = cam_to_obj @ rot_cam
    trans_obj = palm_obj - np.einsum("nij,j->ni", rot_obj, rest_palm - j0) - j0
    pose = fit.pose.copy()
    pose[:, :3] = _unwrap_rotvec(matrix_to_axis_angle_np(rot_obj))
    # Palm normal at the start: the model frame's -y (MANO right and left, and the stand-in).
    normal = rot_obj[0] @ np.array([0.0, -1.0, 0.0])
    palm_angle = float(np.degrees(np.arccos(np.clip(normal @ approach, -1.0, 1.0))))

    # 5. Resample onto the record clock k / fps from the first used frame.
    raw = Trajectory(t - t[0], pose, trans_obj, shape.astype(np.float32), None, "object")
    grid = np.arange(int(np.floor(raw.timestamps[-1] * fps + 1e-6)) + 1) / fps
    traj = raw.sample(grid)
    traj = Trajectory(grid, traj.hand_pose.astype(np.float32), traj.hand_trans.astype(np.float32),
                      shape.astype(np.float32), None, "object")  # fmt: skip
    depth = palm_cam[:, 2]
    total = time.perf_counter() - t_start
    report = VideoReport(
        source=source,
        video_fps=det.video_fps,
        width=det.width,
        height=det.height,
        frames_read=det.frames_read,
        frames_used=n,
        detected=found,
        detection_rate=round(found / n, 4),
        interpolated_frames=[int(i) for i in np.flatnonzero(~det.detected)],
        handedness=handedness,
        mirrored=bool(mirror),
        focal_px=round(float(focal), 3),
        motion_scale=[float(s) for s in scale],
        standoff=float(standoff),
        target_link=part["link"],
        fit_error_mm={"raw": _stats_mm(raw_err), "rigid_aligned": _stats_mm(rigid_err)},
        depth_m={
            "min": round(float(depth.min()), 4),
            "median": round(float(np.median(depth)), 4),
            "max": round(float(depth.max()), 4),
        },
        reprojection_px=round(reproj, 3),
        start_palm_angle_deg=round(palm_angle, 2),
        seconds={
            "detect": round(det.seconds, 3),
            "fit": round(fit_seconds, 3),
            "total": round(total, 3),
            "per_frame": round(total / n, 4),
        },
    )
    return traj, report
