#!/usr/bin/env bash
# Make docs/img/viewer.png: one quickstart episode in rerun's viewer, headless (wgpu on lavapipe, no display).
#   bash docs/make_viewer_screenshot.sh [DATASET] [EPISODE]
set -euo pipefail
cd "$(dirname "$0")/.."
DATASET=${1:-data/quickstart}
EPISODE=${2:-$(.venv/bin/contactart info "$DATASET" --json | .venv/bin/python -c "
import json, sys
from contactart_data.store import Dataset
info = json.load(sys.stdin)
print(Dataset.open(info['path']).episode_ids()[0])")}
tmp=$(mktemp -d)
# Without the camera images the recording is small enough for the viewer to load before the screenshot.
.venv/bin/contactart view "$DATASET" --episode "$EPISODE" --views none --save "$tmp/episode.rrd"
timeout 120 .venv/bin/rerun --headless --window-size 1600x900 --screenshot-to docs/img/viewer.png "$tmp/episode.rrd"
rm -rf "$tmp"
echo "wrote docs/img/viewer.png"
