#!/usr/bin/env bash
# The recipe of the shipped default model: generate the training tiles, split them into a 30/30/40 mix of
# supervision levels (X^OH / X^H / X^N), train, export to ONNX and evaluate on a held-out synthetic split.
#   bash scripts/train_default.sh [--device cuda]      # resumable: run it again to continue from runs/default/last.pt
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=${1:-}
[ "$DEVICE" = "--device" ] && DEVICE="--device ${2:-cpu}" || DEVICE=""
PY=.venv/bin
CFG=training/mlsbrn_train/configs/default_30_30_40.yaml
DATA=runs/synth256

if [ ! -f "$DATA/annotations.json" ]; then
  # training seeds start at 1000; evaluation uses other seeds (mlsbrn-train evaluate's default split, seed 12345)
  $PY/mlsbrn synth "$DATA" --tiles 4000 --size 256 --seed 1000 --style suburb,midrise,mixed \
    --gsd 0.5,0.5 --off-nadir 5,38 --quiet --overwrite
fi
[ -f "$DATA/mix_30_30_40.json" ] || \
  $PY/mlsbrn-train split "$DATA/annotations.json" -o "$DATA/mix_30_30_40.json" --fractions 0.3 0.3 0.4 --seed 0

resume=""
[ -f runs/default/last.pt ] && resume="--resume"
# shellcheck disable=SC2086
$PY/mlsbrn-train train "$CFG" --out runs/default --threads "${THREADS:-2}" $resume $DEVICE
# trained on 256 px tiles, exported for 512 px inference tiles (fewer overlaps; see docs/model-card.md)
$PY/mlsbrn-train export runs/default/last.pt -o runs/default/model.onnx --fp16-weights --overwrite \
  --model-version "${VERSION:-0.1.0}" --tile-size 512 --max-building-px 160
$PY/mlsbrn-train evaluate runs/default/model.onnx --styles suburb,midrise,highrise,mixed --off-nadir 5,40 \
  --n 16 --json runs/default/eval.json --overwrite
$PY/python benchmarks/accuracy.py --model runs/default/model.onnx --json runs/default/accuracy.json
# ship it: cp runs/default/model.onnx mlsbrn_geo/data/models/default.onnx
