#!/usr/bin/env bash
# `make demo`: the quickstart recipe, end to end (record, render, label, tag), then validate.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${DEMO_OUT:-data/quickstart}
.venv/bin/contactart run recipes/quickstart.yaml --out "$OUT"
.venv/bin/contactart validate "$OUT"
.venv/bin/contactart info "$OUT"
