# Stage 6 of the default (CPU path), the arm with large canopy: sensor_grey.yaml plus park and avenue
# trees on open ground in half of the tiles (tree_groups, data/sensor.py: crowns 10-22 m across; the
# real chip's tree crowns were what 0.5.1 outlined). Everything else (start weights, data, schedule)
# is sensor_grey.yaml's, read through base:.
#   mlsbrn-train import-onnx mlsbrn_geo/data/models/default.onnx -o runs/base051.pt
#   mlsbrn-train train training/mlsbrn_train/configs/sensor_grey_trees.yaml --out runs/sensor_grey_trees
# Tried 2026-12-24 (1000 steps, about 38 minutes on one thread) and not shipped: docs/model-card.md,
# "Tried and not shipped: stage 6".
base: sensor_grey.yaml
data:
  augment:
    sensor: {tree_groups: 0.5}
