"""The video operator: offline MediaPipe models, detection, fitting, placement and a recorded episode (issue 5)."""

from __future__ import annotations

import struct
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from prerequisites import missing

from contactart_data.errors import ContactArtError
from contactart_data.record import mediapipe_models as mpm
from contactart_data.record import video

MEDIAPIPE_REASON = "mediapipe is not installed (the 'video' extra: pip install 'contactart-data[video]')"
# Enough of an asset's metadata to pick a target part; these tests fail before any geometry is needed.
STUB_META = {
    "id": "stub",
    "parts": [{"link": "door", "joint": {"type": "revolute"}, "interaction_target": {"kind": "handle"}}],
}
N_FRAMES = 60  # 4 s of the clip at 15 fps keeps the fit and the recording to ~30 s on 2 cores


def _need_mediapipe() -> None:
    pytest.importorskip("mediapipe", reason=MEDIAPIPE_REASON)


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and text
    return text


@pytest.fixture(scope="module")
def task_file() -> Path:
    """The cached .task (built at set-up); a skip naming the set-up step when it is absent (a failure under CI=true)."""
    try:
        return mpm.ensure_hand_landmarker_task(download=False)
    except mpm.MediaPipeModelError as exc:
        missing(f"{exc} (set-up builds it)")


def _no_network(*args, **kwargs):
    raise AssertionError(f"nothing may be fetched at record time: {args}")


# --- the model bundle ---------------------------------------------------------------------------------------
def test_task_bundle_from_cache_is_offline_verified_and_deterministic(task_file, tmp_path, monkeypatch):
    monkeypatch.setattr(subprocess, "run", _no_network)
    assert mpm.ensure_hand_landmarker_task() == task_file  # cached: no pip, no network
    members = mpm.read_task(task_file)  # sha256 of both models checked
    assert sorted(members) == ["hand_detector.tflite", "hand_landmarks_detector.tflite"]
    # Rebuilt from a wheel-shaped zip holding the same files, the bundle is byte-identical (fixed order and times).
    wheel = tmp_path / "mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl"
    with zipfile.ZipFile(wheel, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, (inner, _) in mpm.MODEL_FILES.items():
            zf.writestr(inner, members[name])
    monkeypatch.setenv(mpm.WHEEL_ENV, str(wheel))
    rebuilt = mpm.ensure_hand_landmarker_task(tmp_path / "cache")
    assert rebuilt.read_bytes() == task_file.read_bytes()
    with zipfile.ZipFile(task_file) as zf, task_file.open("rb") as fh:
        for info in zf.infolist():
            assert info.compress_type == zipfile.ZIP_STORED and info.date_time == (1980, 1, 1, 0, 0, 0)
            fh.seek(info.header_offset + 26)
            name_len, extra_len = struct.unpack("<HH", fh.read(4))
            assert (info.header_offset + 30 + name_len + extra_len) % 64 == 0  # mmap-aligned for TFLite


def test_model_fetch_failures_are_one_line_errors(tmp_path, monkeypatch):
    monkeypatch.delenv(mpm.WHEEL_ENV, raising=False)

    def no_index(cmd, **kwargs):
        assert cmd[1:4] == ["-m", "pip", "download"] and mpm.MODEL_WHEEL in cmd
        return subprocess.CompletedProcess(cmd, 1, "", "WARNING: x\nERROR: No matching distribution found\n")

    monkeypatch.setattr(subprocess, "run", no_index)
    with pytest.raises(mpm.MediaPipeModelError) as exc:
        mpm.ensure_hand_landmarker_task(tmp_path / "empty")
    assert "No matching distribution" in _one_line(exc) and mpm.WHEEL_ENV in str(exc.value)

    def no_pip(cmd, **kwargs):
        raise FileNotFoundError("python")

    monkeypatch.setattr(subprocess, "run", no_pip)
    with pytest.raises(mpm.MediaPipeModelError) as exc:
        mpm.ensure_hand_landmarker_task(tmp_path / "empty")
    assert "cannot run pip" in _one_line(exc)
    with pytest.raises(mpm.MediaPipeModelError) as exc:
        mpm.ensure_hand_landmarker_task(tmp_path / "empty", download=False)
    assert "python -m contactart_data.record.mediapipe_models" in _one_line(exc)

    # A wheel with other bytes under the right names fails the sha256 check.
    wheel = tmp_path / "fake.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        for inner, _ in mpm.MODEL_FILES.values():
            zf.writestr(inner, b"not a model")
    with pytest.raises(mpm.MediaPipeModelError) as exc:
        mpm.build_hand_landmarker_task(tmp_path / "x.task", wheel)
    assert "sha256" in _one_line(exc)
    # A corrupt cache is an error, never a reason to fetch.
    bad = tmp_path / "bad" / mpm.TASK_NAME
    bad.parent.mkdir()
    bad.write_bytes(b"garbage")
    monkeypatch.setattr(subprocess, "run", _no_network)
    with pytest.raises(mpm.MediaPipeModelError) as exc:
        mpm.ensure_hand_landmarker_task(bad.parent)
    assert "delete it" in _one_line(exc)


# --- geometry -----------------------------------------------------------------------------------------------
def test_pinhole_placement_recovers_translation():
    rng = np.random.default_rng(0)
    width, height, focal = 1280, 720, video.focal_length(1280, None, 60.0)
    assert focal == pytest.approx(640 / np.tan(np.radians(30)))
    points = rng.normal(scale=0.04, size=(5, 5, 3))
    truth = np.column_stack([rng.uniform(-0.2, 0.2, 5), rng.uniform(-0.1, 0.1, 5), rng.uniform(0.3, 1.2, 5)])
    cam = points + truth[:, None]
    image = np.stack([(focal * cam[..., 0] / cam[..., 2] + width / 2) / width,
                      (focal * cam[..., 1] / cam[..., 2] + height / 2) / height], axis=-1)  # fmt: skip
    np.testing.assert_allclose(video.place_in_camera(points, image, width, height, focal), truth, atol=1e-9)


def test_missing_frames_are_interpolated_and_held_at_the_ends():
    t = np.arange(6) / 15.0
    values = np.arange(6, dtype=np.float64)[:, None, None] * np.ones((6, 21, 3))
    detected = np.array([False, True, True, False, True, False])
    values[~detected] = np.nan
    filled = video.fill_missing(values, detected, t)
    np.testing.assert_allclose(filled[:, 0, 0], [1, 1, 2, 3, 4, 4])


def test_camera_axes_map_into_the_object_frame():
    rot = video.camera_to_object(np.array([-1.0, 0.0, 0.0]))
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(rot @ [0, 0, -1], [-1, 0, 0], atol=1e-12)  # toward the camera = along approach
    np.testing.assert_allclose(rot @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # camera down = object down
    top = video.camera_to_object(np.array([0.0, 0.0, -1.0]))  # approaching a lid from above
    assert np.linalg.det(top) == pytest.approx(1.0)
    np.testing.assert_allclose(top @ [0, 0, -1], [0, 0, -1], atol=1e-12)


# --- options ------------------------------------------------------------------------------------------------
def test_default_options_check_and_are_frozen():
    options = video.VideoOptions()
    assert options.check() is options
    assert (options.fps, options.fov_deg, options.standoff, options.max_missing) == (15.0, 60.0, 0.13, 0.25)
    assert video.VideoOptions(motion_scale=(1, 1, 0.5), max_frames=2, max_missing=1.0, smooth_s=0).check()
    with pytest.raises(AttributeError):
        options.fps = 30.0  # frozen: one options object can be shared by every asset of a run


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"motion_scale": -1.0}, "motion_scale= must be non-negative, got -1.0"),
        ({"motion_scale": (1.0, -0.5, 1.0)}, "motion_scale= must be non-negative"),
        ({"motion_scale": (1.0, 2.0)}, "motion_scale= must be one number or three (x, y, z)"),
        ({"fps": 0}, "fps= must be positive, got 0"),
        ({"fps": float("nan")}, "fps= must be finite, got nan"),
        ({"fps": "15"}, "fps= must be a number, got '15'"),
        ({"standoff": float("nan")}, "standoff= must be finite, got nan"),
        ({"motion_scale": float("inf")}, "motion_scale= must be finite"),
        ({"max_missing": 1.5}, "max_missing= must be a fraction in [0, 1], got 1.5"),
        ({"max_missing": -0.1}, "max_missing= must be a fraction in [0, 1], got -0.1"),
        ({"focal_px": 0.0}, "focal_px= must be positive"),
        ({"fov_deg": 180.0}, "fov_deg= must be in (1, 179)"),
        ({"max_frames": 1}, "max_frames= must be an integer >= 2 or None"),
        ({"fit_iterations": 0}, "fit_iterations= must be an integer >= 1"),
        ({"smooth_s": -0.07}, "smooth_s= must be non-negative"),
        ({"mirror": "yes"}, "mirror= must be True, False or None"),
        ({"video_fps": 0.0}, "video_fps= must be positive"),
    ],
)
def test_bad_options_name_the_parameter(bad, message):
    with pytest.raises(video.VideoError) as exc:
        video.VideoOptions(**bad).check()
    assert _one_line(exc).startswith(message)


def test_options_are_checked_before_the_video_is_opened(tmp_path):
    # The bad option is reported, not the missing file: check() runs first and touches nothing.
    with pytest.raises(video.VideoError) as exc:
        video.video_trajectory(tmp_path / "nope.mp4", STUB_META, video.VideoOptions(fps=0))
    assert _one_line(exc) == "fps= must be positive, got 0"
    with pytest.raises(TypeError, match="VideoOptions"):
        video.video_trajectory(tmp_path / "nope.mp4", STUB_META, {"fps": 15.0})


# --- bad input ----------------------------------------------------------------------------------------------
def test_bad_video_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(ContactArtError) as exc:
        video.video_trajectory(tmp_path / "nope.mp4", STUB_META)
    assert "video file not found" in _one_line(exc)
    text = tmp_path / "notes.mp4"
    text.write_text("this is not a video\n" * 50)
    with pytest.raises(ContactArtError) as exc:
        video.video_trajectory(text, STUB_META)
    assert "not a readable video" in _one_line(exc)


def test_video_without_a_hand_is_a_clear_error(tmp_path, task_file):
    _need_mediapipe()
    import cv2

    path = tmp_path / "empty.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (320, 240))
    for i in range(8):
        writer.write(np.full((240, 320, 3), 40 + 20 * i, dtype=np.uint8))
    writer.release()
    with pytest.raises(video.VideoError) as exc:
        video.video_trajectory(path, STUB_META, video.VideoOptions(model_path=task_file))
    assert "a hand was found in 0 of 8 frames" in _one_line(exc)


# --- the real clip ------------------------------------------------------------------------------------------
def test_hand_landmarker_finds_the_hand_in_the_clip(hand_video, task_file):
    _need_mediapipe()
    det = video.detect_hands(hand_video, fps=30.0, model_path=task_file)
    rate = det.detected.mean()
    print(f"detection: {det.detected.sum()}/{len(det.detected)} frames ({rate:.1%}) in {det.seconds:.1f} s")
    assert len(det.detected) == 300 and det.frames_read == 300 and (det.width, det.height) == (1280, 720)
    assert rate >= 0.95
    world = det.world[det.detected]
    palm = np.linalg.norm(world[:, 9] - world[:, 0], axis=-1)  # wrist to middle knuckle: a hand-sized length
    assert 0.06 < np.median(palm) < 0.12
    image = det.image[det.detected][..., :2]
    assert (image > 0).all() and (image < 1).all()
    assert max(set(det.handedness), key=det.handedness.count) == "Right"  # the clip shows a right hand


@pytest.fixture(scope="module")
def video_run(hand_video, task_file, tmp_path_factory):
    """The clip's first 4 s through the video operator, toward a procedural microwave's door."""
    _need_mediapipe()
    from contactart_data.assets import generate_instance, load_asset_meta
    from contactart_data.hand import load_hand_model

    asset = generate_instance("microwave", 0, tmp_path_factory.mktemp("asset"))
    meta = load_asset_meta(asset)
    model = load_hand_model()
    options = video.VideoOptions(fps=15.0, max_frames=N_FRAMES, model_path=task_file)
    traj, report = video.video_trajectory(hand_video, meta, options, hand_model=model)
    return asset, meta, model, traj, report


def test_fitted_hand_matches_mediapipe_world_landmarks(video_run):
    *_, traj, report = video_run
    raw, aligned = report.fit_error_mm["raw"], report.fit_error_mm["rigid_aligned"]
    print(f"fit error (mm): raw {raw}, rigid-aligned {aligned}; {report.seconds}")
    assert report.detection_rate >= 0.95 and report.frames_used == N_FRAMES
    assert aligned["mean"] <= 15.0 and raw["mean"] <= 15.0
    assert aligned["p95"] <= 30.0
    assert traj.kind == "mano" and traj.frame == "object" and len(traj) == N_FRAMES
    np.testing.assert_allclose(np.diff(traj.timestamps), 1 / 15.0)
    assert np.isfinite(traj.hand_pose).all() and np.isfinite(traj.hand_trans).all()


def test_start_pose_faces_the_target_from_the_standoff(video_run):
    _, meta, model, traj, report = video_run
    from contactart_data.hand import HandLayer

    layer = HandLayer(model, dtype=torch.float64)
    with torch.no_grad():
        kp = layer(
            torch.tensor(traj.hand_pose[:1], dtype=torch.float64), torch.zeros(1, 10, dtype=torch.float64),
            torch.tensor(traj.hand_trans[:1], dtype=torch.float64), return_vertices=False,
        ).keypoints[0].numpy()  # fmt: skip
    target = next(p for p in meta["parts"] if p["link"] == report.target_link)["interaction_target"]
    goal = np.asarray(target["center"]) - report.standoff * np.asarray(target["approach"])
    np.testing.assert_allclose(kp[list(video.PLACE_KEYPOINTS)].mean(0), goal, atol=1e-3)  # float32 trajectory
    assert report.start_palm_angle_deg < 45.0  # the clip shows the palm to the camera: it faces the target
    assert 0.3 < report.depth_m["median"] < 1.5  # an arm's length from a 60-degree camera
    assert report.reprojection_px < 15.0  # the placed palm lies on MediaPipe's image landmarks


def test_recorded_episode_follows_the_video_hand(video_run):
    asset, meta, model, traj, report = video_run
    from contactart_data.hand import HandLayer
    from contactart_data.record.episode import record_episode

    episode = record_episode(asset, meta, model, 0, operator="trajectory", trajectory=traj, fps=15.0)
    arrays = episode.arrays
    assert episode.attrs["n_frames"] == len(traj) == len(arrays["sim/time"])
    assert episode.attrs["operator"]["type"] == "trajectory"
    for key, value in arrays.items():
        assert np.isfinite(value).all(), key
    # Target keypoints: the layer on the trajectory's MANO parameters at the recorded times, at the sim's shape.
    times = arrays["sim/time"]
    sample = traj.sample(traj.timestamps[0] + times)
    layer = HandLayer(model, dtype=torch.float64)
    with torch.no_grad():
        target = layer(
            torch.tensor(sample.hand_pose, dtype=torch.float64),
            torch.tensor(np.tile(arrays["sim/hand_shape"], (len(times), 1)), dtype=torch.float64),
            torch.tensor(sample.hand_trans, dtype=torch.float64),
            return_vertices=False,
        ).keypoints.numpy()
    err = np.linalg.norm(arrays["sim/hand_keypoints"] - target, axis=-1)
    print(
        f"follow error (mm): mean {err.mean() * 1e3:.2f}, p95 {np.percentile(err, 95) * 1e3:.2f}, "
        f"max {err.max() * 1e3:.2f}; QA {episode.reasons}; record {episode.wall_seconds:.1f} s"
    )
    assert err.mean() <= 0.01
