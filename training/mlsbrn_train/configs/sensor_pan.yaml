# Stage 7 of the default (CPU path), the pan-heavy arm: sensor_grey.yaml (0.5.1 continued on its own
# stage-5 data, grey kept grey) with four in five tiles in the panchromatic look instead of one in two,
# since one pan band costs about half the F1 (model card, "Known limits") and the real chip is pan.
#   mlsbrn-train import-onnx mlsbrn_geo/data/models/default.onnx -o runs/base051.pt
#   mlsbrn-train train training/mlsbrn_train/configs/sensor_pan.yaml --out runs/sensor_pan
# Ship rule, written before it ran (two seeds, 9 and 10, validation split seed 800000, --angle-mode auto):
# mean pan F1 >= 0.281 (0.5.1 + 0.03) with each seed above 0.251, mean RGB F1 >= 0.584, mean outside
# F1 (seed 950000, 0.3 m pan, 40-45 deg) >= 0.141, real-chip preview not worse by eye.
# Tried 2026-12-25 (1000 steps, about 44 minutes on one thread) and not shipped (pan F1 0.249 and
# 0.230): docs/model-card.md, "Tried and not shipped: stage 7".
base: sensor_grey.yaml
data:
  augment:
    sensor: {pan: 0.8}
