#!/usr/bin/env bash
# The recipe of the shipped default model (0.5.2), in five stages:
#   stage 1: default_30_30_40.yaml, a 30/30/40 mix of X^OH / X^H / X^N on generated 256 px tiles, from
#            scratch                                                                     -> runs/default
#   stage 2: default_finetune.yaml, a 50/25/25 mix, from stage 1 with new PBC heads     -> runs/default_ft
#   stage 3: default_field.yaml, stage 2 frozen, the dense offset field (its own encoder, a copy of the
#            stage-2 trunk) trained on its X^OH images                                -> runs/default_field
#            exported as 0.4.1 (int8 conv kernels) and rebuilt from that file (import-onnx), as 0.5.0 was
#   stage 4: sensor_finetune.yaml, every part on scenes generated on the fly (384 px, all four styles,
#            native GSD 0.35-0.9 m, the sensor look), 1000 of its 2500 steps          -> runs/sensor_ft
#   stage 5: sensor_terraced.yaml, stage 4 continued with the terraced style, 1800 steps -> runs/sensor_terraced
# then export to ONNX (image angle, per-building offsets from the field, projected onto that angle; the
# core draws footprints from the roof moved back by the offset unless told otherwise), its Convs statically
# quantised to int8 (0.5.1; 0.5.0 was the same checkpoint with int8-stored, float-computed kernels), with the
# contract's min_score input (0.5.2 is the 0.5.1 file given it by `mlsbrn-train add-min-score`; an export
# by this script has it already), and evaluate on held-out synthetic scenes.
#   bash scripts/train_default.sh [--device cuda]      # resumable: run it again to continue any stage
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=${1:-}
[ "$DEVICE" = "--device" ] && DEVICE="--device ${2:-cpu}" || DEVICE=""
PY=.venv/bin
CONFIGS=training/mlsbrn_train/configs
DATA=runs/synth256

if [ ! -f "$DATA/annotations.json" ]; then
  # training seeds start at 1000; evaluation uses other seeds (mlsbrn-train evaluate's default split, seed 12345)
  $PY/mlsbrn synth "$DATA" --tiles 4000 --size 256 --seed 1000 --style suburb,midrise,mixed \
    --gsd 0.5,0.5 --off-nadir 5,38 --quiet --overwrite
fi
[ -f "$DATA/mix_30_30_40.json" ] || \
  $PY/mlsbrn-train split "$DATA/annotations.json" -o "$DATA/mix_30_30_40.json" --fractions 0.3 0.3 0.4 --seed 0
[ -f "$DATA/mix_50_25_25.json" ] || \
  $PY/mlsbrn-train split "$DATA/annotations.json" -o "$DATA/mix_50_25_25.json" --fractions 0.5 0.25 0.25 --seed 0

stage() {  # stage CONFIG OUT [EXTRA ARGS]: resumes from OUT/last.pt; a finished stage does nothing
  local cfg=$1 out=$2 resume=""
  shift 2
  [ -f "$out/last.pt" ] && resume="--resume"
  # shellcheck disable=SC2086
  $PY/mlsbrn-train train "$cfg" --out "$out" --threads "${THREADS:-2}" $resume $DEVICE "$@"
}
stage "$CONFIGS/default_30_30_40.yaml" runs/default
stage "$CONFIGS/default_finetune.yaml" runs/default_ft   # init_from: runs/default/last.pt
stage "$CONFIGS/default_field.yaml" runs/default_field   # init_from: runs/default_ft/last.pt

EXPORT="--int8-conv-weights --overwrite --tile-size 512 --max-building-px 160 --tta 4 \
  --inference offset_field_rois=true --inference offset_project=true --footprint-source roof_offset"
# stages 1-3 trained on 256 px tiles, exported for 512 px inference tiles (fewer overlaps; model card);
# int8 conv kernels, float16 other weights (computed in float32): 27 MB instead of 50 MB with float16 only
R=runs/default_field
# shellcheck disable=SC2086
[ -f $R/model.onnx ] || $PY/mlsbrn-train export $R/last.pt -o $R/model.onnx --model-version 0.4.1 $EXPORT
[ -f runs/base041.pt ] || $PY/mlsbrn-train import-onnx $R/model.onnx -o runs/base041.pt
stage "$CONFIGS/sensor_finetune.yaml" runs/sensor_ft --max-steps 1000   # 1000 of its 2500-step schedule
stage "$CONFIGS/sensor_terraced.yaml" runs/sensor_terraced   # init_from: runs/sensor_ft/last.pt (step 1000)

R=runs/sensor_terraced
# shellcheck disable=SC2086
# int8 weights and activations (QDQ, ranges from 32 generated tiles): faster on CPU, 31 MB (model card)
$PY/mlsbrn-train export $R/last.pt -o $R/model.onnx --model-version "${VERSION:-0.5.2}" \
  ${EXPORT/--int8-conv-weights/--int8-activations}
$PY/python benchmarks/accuracy.py --model $R/model.onnx --json $R/accuracy.json
$PY/python benchmarks/accuracy.py --model $R/model.onnx --gsd 0.3 --size 768 --bands pan --dtype uint16 \
  --off-nadir 40,45 --json $R/accuracy_outside.json
# ship it: cp runs/sensor_terraced/model.onnx mlsbrn_geo/data/models/default.onnx
