#!/usr/bin/env bash
# `make demo`: the main job on the embedded default. Until recording lands: a generated dataset through the store API.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${DEMO_OUT:-data/demo}
.venv/bin/python -m contactart_data.store.synthetic "$OUT"
.venv/bin/contactart validate "$OUT"
.venv/bin/contactart info "$OUT"
echo "history: .venv/bin/contactart log $OUT"
