#!/usr/bin/env bash
# Idempotent set-up: system Vulkan (lavapipe) when missing, .venv/, CPU torch, the package, one cv2.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=.venv
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
EXTRAS=${EXTRAS:-dev,video,maniskill,lerobot,scale}

log() { printf '[setup] %s\n' "$*"; }

vulkan_ok() {
    # An NVIDIA driver brings its own Vulkan ICD.
    if ls /usr/share/vulkan/icd.d/nvidia_icd*.json /etc/vulkan/icd.d/nvidia_icd*.json >/dev/null 2>&1; then
        return 0
    fi
    local v
    v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
    [ -n "$v" ] || return 1
    dpkg-query -W -f='${Version}' libvulkan1 >/dev/null 2>&1 || return 1
    # lavapipe before Mesa 23 lacks descriptorBindingPartiallyBound, which SAPIEN needs.
    dpkg --compare-versions "$v" ge 23 || return 1
}

install_vulkan() {
    local cmd='echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/bookworm-backports.list && apt-get update && apt-get install -y -t bookworm-backports mesa-vulkan-drivers libvulkan1'
    if vulkan_ok; then
        log "Vulkan: ok ($(dpkg-query -W -f='mesa-vulkan-drivers ${Version}' mesa-vulkan-drivers 2>/dev/null || echo nvidia))"
        return 0
    fi
    if ! command -v dpkg >/dev/null 2>&1; then
        log "Vulkan: not a Debian system; install Mesa >= 23 lavapipe (or an NVIDIA driver) yourself. See docs/install.md."
        return 0
    fi
    if [ "$(id -u)" != 0 ]; then
        log "Vulkan: Mesa >= 23 lavapipe is missing and this is not root. Run as root:"
        log "  $cmd"
        exit 1
    fi
    log "Vulkan: installing Mesa lavapipe from bookworm-backports"
    export DEBIAN_FRONTEND=noninteractive
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
        echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/bookworm-backports.list
    fi
    apt-get update -q
    apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers libvulkan1
    vulkan_ok || { log "Vulkan: install finished but Mesa is still < 23"; exit 1; }
}

install_vulkan

if [ ! -x "$VENV/bin/python" ]; then
    log "creating $VENV"
    "$PY" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
stamp="$VENV/.contactart-setup"
want="$(cat pyproject.toml .ci/setup.sh | sha256sum | cut -c1-16) $EXTRAS"

# MediaPipe's hand model (the video extra), built once from the mediapipe 0.10.21 wheel (Apache-2.0 tflite
# files) into the cache (contactart_data/record/mediapipe_models.py: $CONTACTART_CACHE/mediapipe, else
# ~/.cache/contactart/mediapipe). It lives outside $VENV, so a current stamp does not mean it is there.
wants_hand_model() { case ",$EXTRAS," in *,video,*) return 0 ;; *) return 1 ;; esac; }
hand_model_cached() {
    local task
    task=$($VENV/bin/python -c "from contactart_data.record.mediapipe_models import TASK_NAME, model_cache_dir
print(model_cache_dir() / TASK_NAME)" 2>/dev/null) || return 1
    [ -f "$task" ]
}
build_hand_model() {
    local task
    task=$($VENV/bin/python -m contactart_data.record.mediapipe_models)  # fails the set-up when it fails
    log "hand landmarker model: $task"
}

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/contactart" ]; then
    if wants_hand_model && ! hand_model_cached; then
        log "environment up to date ($VENV), but the hand landmarker model is not in its cache"
        build_hand_model
    else
        log "environment up to date ($VENV)"
    fi
    exit 0
fi

# CPU torch first, so that resolving the package never pulls the CUDA build.
if ! $VENV/bin/python -c "import torch" >/dev/null 2>&1; then
    log "installing $TORCH_SPEC"
    $PIP install -q "$TORCH_SPEC"
fi
log "installing contactart-data[$EXTRAS]"
$PIP install -q -e ".[$EXTRAS]"

# sapien declares opencv-python and mediapipe opencv-contrib-python; opencv-python-headless provides the same
# cv2 package without GUI libs. All write into site-packages/cv2, so keep exactly one: drop the others, then
# restore headless's files.
for other in opencv-python opencv-contrib-python; do
    if $PIP show -q "$other" >/dev/null 2>&1; then
        log "replacing $other with opencv-python-headless"
        headless=$($VENV/bin/python -c "import importlib.metadata as m; print(m.version('opencv-python-headless'))")
        $PIP uninstall -q -y "$other"
        $PIP install -q --force-reinstall --no-deps "opencv-python-headless==$headless"
    fi
done
$VENV/bin/python - <<'PY'
import importlib.metadata as m
import cv2, sapien, zarr, icechunk, torch
owners = [d.metadata["Name"] for d in m.distributions() if d.metadata["Name"].lower().startswith("opencv")]
assert owners == ["opencv-python-headless"], f"expected only opencv-python-headless, found {owners}"
assert cv2.StereoSGBM_create is not None
print(f"[setup] ok: sapien {sapien.__version__}, zarr {zarr.__version__}, icechunk {icechunk.__version__}, "
      f"torch {torch.__version__}, cv2 {cv2.__version__}")
PY
case ",$EXTRAS," in
    *,lerobot,*)
        # LeRobot's own reader, for tests/test_interop_lerobot.py and tools/lerobot_check.py (docs/interop.md).
        # lerobot 0.4.4 (the newest for Python 3.11) pins torch<2.11: its full install pulls CUDA torch (~4.4 GB),
        # so it goes in without its dependencies, beside the few its dataset reader imports. torchcodec 0.13.0 is
        # the CPU build that loads beside torch 2.13 (0.10, 0.14, 0.17 and 1.0 do not); it decodes with Debian's
        # FFmpeg 5.1 libraries. pip warns about lerobot's pins; the reader works (measured, 2026-12-15).
        log "LeRobot reader: lerobot 0.4.4 --no-deps, torchcodec 0.13.0, datasets, accelerate"
        $PIP install -q --no-deps "lerobot==0.4.4" "torchcodec==0.13.0"
        $PIP install -q "datasets>=4.0.0,<5.0.0" "huggingface-hub>=0.34.2,<0.36.0" "accelerate>=1.10.0,<2.0.0" pillow
        if command -v dpkg >/dev/null 2>&1 && ! dpkg-query -W -f='${Status}' libavcodec59 2>/dev/null | grep -q "ok installed"; then
            if [ "$(id -u)" = 0 ]; then
                log "FFmpeg 5.1 libraries for torchcodec (apt)"
                apt-get update -q
                DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends libavcodec59 \
                    libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8
            else
                log "torchcodec needs Debian's FFmpeg 5.1 libraries (libavcodec59 ...): run as root to install them"
            fi
        fi ;;
esac
if wants_hand_model; then
    build_hand_model
fi
echo "$want" > "$stamp"
