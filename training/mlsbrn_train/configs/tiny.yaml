# Tiny configuration for tests and smoke runs: plain 4-stage conv backbone, 32-channel FPN, 128 px tiles.
name: mlsbrn-tiny
seed: 0
log_every: 5
ckpt_every: 50
model:
  backbone: tiny
  fpn_channels: 32
  anchor_scale: 4
  rpn_batch_per_image: 64
  roi_batch_per_image: 64
  box_fc: 128
  mask_channels: 32
  offset_channels: 32
  offset_fc: 128
  rofe_channels: 16
  height_channels: 32
  height_fc: 128
  pbc_channels: 32
data:
  kind: synthetic
  tile_size: 128
  styles: [suburb]
schedule:
  steps: 100
  batch_size: 2
  lr: 0.01
  warmup_iters: 10
