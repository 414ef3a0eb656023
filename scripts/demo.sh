#!/usr/bin/env bash
# Set up the core (no torch) in .venv and run the main job on the embedded default (model + sample scene).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
out=${1:-out/demo}
.venv/bin/mlsbrn demo -o "$out" --overwrite
