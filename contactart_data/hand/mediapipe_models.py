"""MediaPipe's hand models, obtained once at set-up from the package registry and cached; never fetched at run time.

The newest mediapipe wheels (1.2.x) ship the HandLandmarker code but no hand model. mediapipe 0.10.21 ships the
two Apache-2.0 models inside its wheel. We download that wheel with pip (no install: it pins numpy < 2), read
the two .tflite files out of it (a wheel is a zip), check their sha256, and store them uncompressed under the
names the tasks API expects in a `.task` bundle:

    hand_detector.tflite            <- mediapipe/modules/palm_detection/palm_detection_full.tflite
    hand_landmarks_detector.tflite  <- mediapipe/modules/hand_landmark/hand_landmark_full.tflite

Run `python -m contactart_data.record.mediapipe_models` (or `contactart_data.hand.mediapipe_models`) at set-up;
it prints the cached path.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from contactart_data.errors import ContactArtError

CACHE_ENV = "CONTACTART_CACHE"
WHEEL_ENV = "CONTACTART_MEDIAPIPE_WHEEL"  # a local copy of the wheel, for machines without the registry
MODEL_WHEEL = "mediapipe==0.10.21"
# The .tflite files are platform-independent; one fixed wheel keeps the download identical on every host.
WHEEL_PYTHON = "3.11"
WHEEL_PLATFORM = "manylinux_2_28_x86_64"
# Member name in the .task -> (path inside the wheel, sha256 of the file).
MODEL_FILES: dict[str, tuple[str, str]] = {
    "hand_detector.tflite": (
        "mediapipe/modules/palm_detection/palm_detection_full.tflite",
        "1b14e9422c6ad006cde6581a46c8b90dd573c07ab7f3934b5589e7cea3f89a54",
    ),
    "hand_landmarks_detector.tflite": (
        "mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
        "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3",
    ),
}
TASK_NAME = "hand_landmarker_mediapipe-0.10.21_full.task"
_ALIGN = 64
# The earliest zip timestamp: the bundle's bytes do not depend on when it was built.
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class MediaPipeModelError(ContactArtError):
    """The MediaPipe hand models cannot be obtained or are corrupt."""


def model_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    """The model cache folder: the argument, else $CONTACTART_CACHE/mediapipe, else ~/.cache/contactart/mediapipe."""
    if cache_dir is not None:
        return Path(cache_dir)
    root = os.environ.get(CACHE_ENV)
    return (Path(root) if root else Path.home() / ".cache" / "contactart") / "mediapipe"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def task_bytes(members: dict[str, bytes]) -> bytes:
    """A deterministic `.task` zip: members sorted, stored uncompressed (the tasks API maps them), fixed times."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name in sorted(members):
            info = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = 3  # unix, on every host
            info.external_attr = 0o644 << 16
            # Pad the local header (zipalign's extra field) so the model data starts on a 64-byte boundary:
            # TFLite then maps the tensors in place instead of warning and copying unaligned buffers.
            start = buf.tell() + 30 + len(name.encode()) + 4
            pad = -start % _ALIGN
            info.extra = struct.pack("<HH", 0xD935, pad) + bytes(pad)
            zf.writestr(info, members[name])
    return buf.getvalue()


def read_task(path: str | os.PathLike) -> dict[str, bytes]:
    """The members of a `.task` file, checked against the pinned sha256 values."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            members = {name: zf.read(name) for name in zf.namelist()}
    except (OSError, zipfile.BadZipFile) as exc:
        raise MediaPipeModelError(
            f"{path}: not a readable .task bundle ({exc}); delete it and rebuild"
        ) from None
    _check_members(members, str(path))
    return members


def _check_members(members: dict[str, bytes], where: str) -> None:
    if sorted(members) != sorted(MODEL_FILES):
        raise MediaPipeModelError(f"{where}: holds {sorted(members)}, expected {sorted(MODEL_FILES)}")
    for name, (_, want) in MODEL_FILES.items():
        got = _sha256(members[name])
        if got != want:
            raise MediaPipeModelError(f"{where}: {name} has sha256 {got[:12]}..., expected {want[:12]}...")


def models_from_wheel(wheel: str | os.PathLike) -> dict[str, bytes]:
    """Read and verify the two hand models from a mediapipe 0.10.21 wheel, without installing it."""
    wheel = Path(wheel)
    members = {}
    try:
        with zipfile.ZipFile(wheel) as zf:
            names = set(zf.namelist())
            for member, (inner, _) in MODEL_FILES.items():
                if inner not in names:
                    raise MediaPipeModelError(f"{wheel}: has no {inner}; is it {MODEL_WHEEL}?")
                members[member] = zf.read(inner)
    except (OSError, zipfile.BadZipFile) as exc:
        raise MediaPipeModelError(f"{wheel}: not a readable wheel ({exc})") from None
    _check_members(members, str(wheel))
    return members


def download_wheel(dest: Path) -> Path:
    """`pip download` the pinned wheel into `dest` (no dependencies, no install) and return its path."""
    cmd = [
        sys.executable, "-m", "pip", "download", MODEL_WHEEL, "--no-deps", "--only-binary=:all:",
        "--python-version", WHEEL_PYTHON, "--platform", WHEEL_PLATFORM, "-d", str(dest), "-q",
    ]  # fmt: skip
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise MediaPipeModelError(f"cannot run pip to fetch the MediaPipe hand models ({exc})") from None
    wheels = sorted(dest.glob("mediapipe-0.10.21-*.whl"))
    if proc.returncode != 0 or not wheels:
        lines = [ln for ln in (proc.stderr or proc.stdout).splitlines() if ln.startswith("ERROR")]
        why = lines[-1] if lines else f"pip exited with {proc.returncode}"
        raise MediaPipeModelError(
            f"cannot download {MODEL_WHEEL} for the hand models ({why}); check the network or pip's index, "
            f"or set {WHEEL_ENV} to a local copy of the wheel"
        )
    return wheels[0]


def build_hand_landmarker_task(out: Path, wheel: str | os.PathLike | None = None) -> Path:
    """Write the `.task` to `out` from `wheel` (downloaded when None); atomic, so a crash leaves no half file."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="contactart-mediapipe-") as tmp:
        members = models_from_wheel(wheel if wheel is not None else download_wheel(Path(tmp)))
    data = task_bytes(members)
    part = out.with_name(f".{out.name}.{os.getpid()}.part")
    part.write_bytes(data)
    os.replace(part, out)
    return out


def ensure_hand_landmarker_task(cache_dir: str | os.PathLike | None = None, *, download: bool = True) -> Path:
    """The cached HandLandmarker `.task`, built once from the registry's mediapipe 0.10.21 wheel if missing."""
    path = model_cache_dir(cache_dir) / TASK_NAME
    if path.is_file():
        read_task(path)  # a corrupt cache is an error, not a reason to fetch at record time
        return path
    wheel = os.environ.get(WHEEL_ENV)
    if wheel is None and not download:
        raise MediaPipeModelError(
            f"MediaPipe hand model not cached at {path}; run `python -m contactart_data.record.mediapipe_models`"
        )
    return build_hand_landmarker_task(path, wheel)


def main(argv: list[str] | None = None) -> int:
    """Build (if needed) and print the cached `.task` path."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--cache-dir", default=None, help=f"default: ${CACHE_ENV}/mediapipe or ~/.cache/contactart"
    )
    parser.add_argument("--wheel", default=None, help="build from this local mediapipe 0.10.21 wheel")
    parser.add_argument("--force", action="store_true", help="rebuild even when cached")
    args = parser.parse_args(argv)
    try:
        path = model_cache_dir(args.cache_dir) / TASK_NAME
        if args.force or args.wheel:
            build_hand_landmarker_task(path, args.wheel)
        print(ensure_hand_landmarker_task(args.cache_dir))
    except ContactArtError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
