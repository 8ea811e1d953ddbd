"""Recorded hand trajectories (`--operator trajectory`): the file format and its checks."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactart_data.errors import ContactArtError


class TrajectoryError(ContactArtError):
    """A trajectory file is missing, malformed or holds bad values."""


@dataclass(frozen=True)
class Trajectory:
    """A hand motion over time: MANO parameters, or 21 keypoints to be fitted, with timestamps."""

    timestamps: np.ndarray  # [T] s, strictly increasing
    hand_pose: np.ndarray | None = None  # [T, 48] axis-angle, global rotation first
    hand_trans: np.ndarray | None = None  # [T, 3] m
    hand_shape: np.ndarray | None = None  # [10]
    keypoints: np.ndarray | None = None  # [T, 21, 3] m, keypoint order of docs/conventions.md
    frame: str = "object"  # "object": the object's canonical frame; "world": the simulator's world

    @property
    def kind(self) -> str:
        """'mano' or 'keypoints'."""
        return "mano" if self.hand_pose is not None else "keypoints"

    def __len__(self) -> int:
        return len(self.timestamps)

    def sample(self, t: np.ndarray) -> Trajectory:
        """The trajectory linearly interpolated at times `t` (clamped to its span)."""
        t = np.clip(np.asarray(t, dtype=np.float64), self.timestamps[0], self.timestamps[-1])

        def interp(x: np.ndarray | None) -> np.ndarray | None:
            if x is None:
                return None
            flat = x.reshape(len(self.timestamps), -1)
            out = np.stack([np.interp(t, self.timestamps, flat[:, j]) for j in range(flat.shape[1])], axis=1)
            return out.reshape((len(t), *x.shape[1:])).astype(x.dtype)

        return Trajectory(t, interp(self.hand_pose), interp(self.hand_trans), self.hand_shape,
                          interp(self.keypoints), self.frame)


def _array(data: dict, key: str, where: str, shape: tuple, required: bool = True) -> np.ndarray | None:
    if key not in data:
        if required:
            raise TrajectoryError(f"{where}: missing key {key!r}")
        return None
    try:
        arr = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise TrajectoryError(f"{where}: {key} is not numeric") from None
    if arr.ndim != len(shape) or any(want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)):
        pattern = "[" + ", ".join("T" if s is None else str(s) for s in shape) + "]"
        raise TrajectoryError(f"{where}: {key} has shape {list(arr.shape)}, expected {pattern}")
    if not np.isfinite(arr).all():
        raise TrajectoryError(f"{where}: {key} holds {int((~np.isfinite(arr)).sum())} NaN or infinite values")
    return arr


def load_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read and check a `.npz` or `.json` trajectory (format in docs/format.md)."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise TrajectoryError(f"trajectory file not found: {path}")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        elif path.suffix == ".json":
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise TrajectoryError(f"{where}: the top level must be an object")
        else:
            raise TrajectoryError(f"{where}: unknown trajectory format {path.suffix!r}; use .npz or .json")
    except (OSError, ValueError) as exc:
        raise TrajectoryError(f"{where}: cannot read ({str(exc).splitlines()[0]})") from None
    ts = _array(data, "timestamps", where, (None,))
    if len(ts) < 2:
        raise TrajectoryError(f"{where}: timestamps needs at least 2 frames, got {len(ts)}")
    steps = np.diff(ts)
    if (steps <= 0).any():
        i = int(np.argmax(steps <= 0))
        raise TrajectoryError(f"{where}: timestamps not increasing at frame {i + 1} ({ts[i]} then {ts[i + 1]})")
    frame = str(np.asarray(data.get("frame", "object")))
    if frame not in ("object", "world"):
        raise TrajectoryError(f"{where}: frame must be 'object' or 'world', got {frame!r}")
    n = len(ts)
    if "hand_pose" in data:
        pose = _array(data, "hand_pose", where, (n, 48))
        trans = _array(data, "hand_trans", where, (n, 3))
        shape = _array(data, "hand_shape", where, (10,), required=False)
        return Trajectory(ts, pose.astype(np.float32), trans.astype(np.float32),
                          None if shape is None else shape.astype(np.float32), None, frame)
    if "keypoints" in data:
        kp = _array(data, "keypoints", where, (n, 21, 3))
        return Trajectory(ts, keypoints=kp.astype(np.float32), frame=frame)
    raise TrajectoryError(f"{where}: missing key 'hand_pose' (with 'hand_trans') or 'keypoints'")


def save_trajectory(path: str | os.PathLike, trajectory: Trajectory) -> None:
    """Write a trajectory as `.npz` or `.json`."""
    path = Path(path)
    data = {"timestamps": trajectory.timestamps, "frame": trajectory.frame}
    for key in ("hand_pose", "hand_trans", "hand_shape", "keypoints"):
        value = getattr(trajectory, key)
        if value is not None:
            data[key] = value
    if path.suffix == ".json":
        path.write_text(json.dumps({k: np.asarray(v).tolist() if k != "frame" else v for k, v in data.items()}))
    else:
        np.savez(path, **data)
