"""Seeded camera placement around an object: hemisphere, ring, egocentric presets, or explicit cameras from JSON.

Every view is sampled from its own stream (dataset seed, episode, view index), never from the number of
views, so rendering 8 views after 4 gives the same first 4 cameras.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data.conventions.camera import (
    FAR,
    NEAR,
    extrinsics_from_sapien_pose,
    intrinsics_matrix,
    look_at,
    sapien_pose_from_extrinsics,
)
from contactart_data.conventions.seeds import stable_rng
from contactart_data.errors import ContactArtError

PRESETS = ("hemisphere", "ring", "egocentric")
# Focal length per image height: the D415 colour camera (1380 px at 1080 high, 42 deg vertical field of view),
# which is also the IR imagers' (920 px at 720), so the stereo sensor covers a 4:3 colour image too.
FOCAL_PER_HEIGHT = 1380.0 / 1080.0
_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass
class Camera:
    """One view's pinhole camera in the stored convention (OpenCV axes; extrinsics map world to camera)."""

    width: int
    height: int
    intrinsics: np.ndarray  # 3x3, pixels
    extrinsics: np.ndarray  # 4x4, world to camera
    near: float = NEAR
    far: float = FAR
    sampled: dict[str, Any] = field(default_factory=dict)  # every random value that placed it

    @property
    def sapien_pose(self) -> np.ndarray:
        """4x4 world pose of the SAPIEN camera entity (x forward, y left, z up)."""
        return sapien_pose_from_extrinsics(self.extrinsics)

    @property
    def position(self) -> np.ndarray:
        """Camera centre in the world."""
        return np.linalg.inv(self.extrinsics)[:3, 3]

    def attrs(self) -> dict[str, Any]:
        """The view attributes the store keeps for this camera (sensor added by the caller)."""
        return {
            "intrinsics": np.asarray(self.intrinsics, dtype=np.float64).tolist(),
            "extrinsics": np.asarray(self.extrinsics, dtype=np.float64).tolist(),
            "width": int(self.width),
            "height": int(self.height),
            "near": float(self.near),
            "far": float(self.far),
            "camera_sampling": _plain(self.sampled),
        }

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> Camera:
        """The camera of stored view attributes."""
        return cls(
            int(attrs["width"]),
            int(attrs["height"]),
            np.asarray(attrs["intrinsics"], dtype=np.float64),
            np.asarray(attrs["extrinsics"], dtype=np.float64),
            float(attrs["near"]),
            float(attrs["far"]),
            dict(attrs.get("camera_sampling", {})),
        )


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer, int)) and not isinstance(value, bool):
        return int(value)
    return value


def jittered_intrinsics(
    width: int, height: int, rng: np.random.Generator, focal_jitter: float = 0.03, centre_jitter: float = 0.01
) -> tuple[np.ndarray, dict[str, float]]:
    """D415-like intrinsics with focal length scaled by U(1 +- focal_jitter) and the centre moved by N(0, c*size)."""
    scale = float(rng.uniform(1 - focal_jitter, 1 + focal_jitter)) if focal_jitter > 0 else 1.0
    du, dv = (rng.normal(0.0, centre_jitter, 2) * [width, height]).clip(-0.03 * width, 0.03 * width)
    f = FOCAL_PER_HEIGHT * height * scale
    k = intrinsics_matrix(f, f, width / 2 + du, height / 2 + dv)
    return k, {"focal_scale": scale, "principal_offset_px": [float(du), float(dv)]}


def sample_camera(
    preset: str,
    view: int,
    rng: np.random.Generator,
    width: int,
    height: int,
    centre: np.ndarray,
    extent: float,
    hand: np.ndarray | None = None,
    radius: tuple[float, float] = (0.5, 1.5),
    target_jitter: float = 0.15,
    focal_jitter: float = 0.03,
) -> Camera:
    """One camera of a preset; `centre` and `extent` (bounding-box diagonal) describe the object."""
    centre = np.asarray(centre, dtype=np.float64)
    k, sampled = jittered_intrinsics(width, height, rng, focal_jitter)
    # The look-at point wanders by up to a fraction of the object's size, so views are not all centred.
    target = centre + rng.normal(0.0, target_jitter * extent / 2, 3)
    if preset == "hemisphere":
        azimuth = rng.uniform(0, 2 * np.pi)
        elevation = rng.uniform(np.deg2rad(15), np.deg2rad(70))
        dist = rng.uniform(*radius)
        eye = centre + dist * np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        sampled.update(azimuth=azimuth, elevation=elevation, distance=dist)
    elif preset == "ring":
        # Golden-angle azimuths: any first n views are spread evenly, whatever n is.
        azimuth = (view * _GOLDEN_ANGLE + rng.normal(0, np.deg2rad(3))) % (2 * np.pi)
        elevation = np.deg2rad(30) + rng.normal(0, np.deg2rad(3))
        dist = float(np.mean(radius)) * rng.uniform(0.95, 1.05)
        eye = centre + dist * np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        sampled.update(azimuth=azimuth, elevation=elevation, distance=dist)
    elif preset == "egocentric":
        hand = centre + np.array([extent, 0.0, 0.0]) if hand is None else np.asarray(hand, dtype=np.float64)
        away = hand[:2] - centre[:2]
        away = away / max(np.linalg.norm(away), 1e-6)
        back = rng.uniform(0.25, 0.45)
        yaw = rng.normal(0, np.deg2rad(10))
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        horizontal = hand[:2] + back * (rot @ away)
        height_above = rng.uniform(0.3, 0.5)
        eye = np.array([*horizontal, max(hand[2], centre[2] + extent / 2) + height_above])
        target = 0.5 * (hand + centre) + rng.normal(0.0, 0.02, 3)
        sampled.update(back=back, yaw=yaw, head_above=height_above)
    else:
        raise ContactArtError(f"unknown camera preset {preset!r}; known: {', '.join(PRESETS)} or a JSON file")
    sampled.update(preset=preset, eye=eye.tolist(), target=target.tolist())
    extr = extrinsics_from_sapien_pose(look_at(eye, target))
    return Camera(width, height, k, extr, sampled=sampled)


def sample_cameras(
    preset: str,
    views: range | list[int],
    seed: int,
    episode_id: str,
    width: int,
    height: int,
    centre: np.ndarray,
    extent: float,
    hand: np.ndarray | None = None,
    **kwargs: Any,
) -> dict[int, Camera]:
    """Cameras of the given view indices, each from its own seeded stream (a FILE preset is a JSON path)."""
    if preset not in PRESETS:
        cams = load_camera_file(preset, width, height)
        out = {}
        for v in views:
            if v >= len(cams):
                raise ContactArtError(
                    f"camera file {preset} holds {len(cams)} cameras; view {v} was asked for"
                )
            out[v] = cams[v]
        return out
    return {
        v: sample_camera(
            preset, v, stable_rng(seed, episode_id, v, "camera"), width, height, centre, extent, hand, **kwargs
        )
        for v in views
    }


def load_camera_file(path: str | Path, width: int, height: int) -> list[Camera]:
    """Explicit cameras from JSON: {"cameras": [{"eye", "target"[, "fov_y" | "intrinsics"]} | {"extrinsics", ...}]}.

    `width`/`height` (top level or per camera) override the command's; intrinsics default to the D415-like ones."""
    path = Path(path)
    if not path.is_file():
        raise ContactArtError(f"camera file {path} not found (presets: {', '.join(PRESETS)})")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ContactArtError(f"camera file {path} is not JSON: {exc}") from None
    entries = doc.get("cameras") if isinstance(doc, dict) else doc
    if not isinstance(entries, list) or not entries:
        raise ContactArtError(f"camera file {path} must hold a non-empty list under 'cameras'")
    top_w = int(doc.get("width", width)) if isinstance(doc, dict) else width
    top_h = int(doc.get("height", height)) if isinstance(doc, dict) else height
    cams = []
    for i, entry in enumerate(entries):
        try:
            w, h = int(entry.get("width", top_w)), int(entry.get("height", top_h))
            if "intrinsics" in entry:
                k = np.asarray(entry["intrinsics"], dtype=np.float64).reshape(3, 3)
            elif "fov_y" in entry:
                f = h / 2 / np.tan(float(entry["fov_y"]) / 2)
                k = intrinsics_matrix(f, f, w / 2, h / 2)
            else:
                k = intrinsics_matrix(FOCAL_PER_HEIGHT * h, FOCAL_PER_HEIGHT * h, w / 2, h / 2)
            if "extrinsics" in entry:
                extr = np.asarray(entry["extrinsics"], dtype=np.float64).reshape(4, 4)
            else:
                extr = extrinsics_from_sapien_pose(
                    look_at(np.asarray(entry["eye"]), np.asarray(entry["target"]))
                )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ContactArtError(f"camera file {path}: camera {i} is malformed ({exc})") from None
        near, far = float(entry.get("near", NEAR)), float(entry.get("far", FAR))
        cams.append(Camera(w, h, k, extr, near, far, {"preset": "file", "file": path.name, "index": i}))
    return cams
