# Training on a BONAI-format COCO split (e.g. made with `mlsbrn-train split ann.json -o bn_30_70.json
# --fractions 0.3 0.7`); images are 1024 px at an assumed 0.6 m GSD, cropped by nothing: use tiles of the
# file's image size.
name: mlsbrn-bn30-70
seed: 0
model:
  backbone: resnet18
  fpn_channels: 128
data:
  kind: coco
  annotations: data/bonai/bn_30_70.json
  images: data/bonai/images
  tile_size: 1024
  default_gsd_m: 0.6
schedule:
  steps: 9000
  batch_size: 2
  lr: 0.01
  warmup_iters: 300
