#!/usr/bin/env bash
# Set up the core (no torch) in .venv and run the main job on the embedded default (model + sample scene).
# On a fresh Debian/Ubuntu it first installs python3-venv with apt-get (as root, or says the one command to run).
# Without an embedded default model (a checkout that dropped it) it generates the sample scene and shows it.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/need_debs.sh
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  need_debs scripts/demo.sh python3-venv  # Debian's python3 makes no venv without it (a fresh Debian has no python3 either)
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
out=${1:-out/demo}
if .venv/bin/python -c "from mlsbrn_geo.api import default_model_path; default_model_path()" 2>/dev/null; then
  .venv/bin/mlsbrn demo -o "$out" --overwrite
else
  echo "No default model is embedded in this checkout (see docs/model-card.md): generating and showing the sample scene."
  .venv/bin/mlsbrn synth "$out" --size 768 --seed 7 --style midrise --gsd 0.5 --off-nadir 20 --overwrite
  .venv/bin/mlsbrn info "$out/image.tif"
  echo "Open $out/preview.png (footprints and roofs drawn), $out/image.tif and $out/truth.gpkg in QGIS."
fi
