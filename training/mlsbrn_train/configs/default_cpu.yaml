# The shipped default model, sized to learn in about 1-2 h on 2 CPU cores: ResNet-18 (GroupNorm) with a
# 64-channel FPN, light heads, 256 px tiles at 0.5 m (the core resamples input to this GSD), batch 2.
# Measured step time: see docs/training.md / benchmarks/bench_train.py.
name: mlsbrn-default-cpu
seed: 0
log_every: 20
ckpt_every: 250
model:
  backbone: resnet18
  fpn_channels: 64
  anchor_scale: 4
  rpn_pre_nms_train: 600
  rpn_post_nms_train: 300
  rpn_pre_nms_test: 400
  rpn_post_nms_test: 200
  rpn_batch_per_image: 128
  roi_batch_per_image: 128
  box_fc: 256
  mask_convs: 2
  mask_channels: 64
  offset_convs: 2
  offset_channels: 64
  offset_fc: 256
  rofe_convs: 2
  rofe_channels: 32
  height_convs: 2
  height_channels: 64
  height_fc: 256
  pbc_channels: 48
  detections_per_img: 150
data:
  kind: synthetic
  tile_size: 256
  gsd_m: 0.5
  styles: [suburb, midrise, mixed]
  off_nadir_deg: [5.0, 35.0]
  augment:
    scale_jitter: [0.85, 1.2]
schedule:
  steps: 6000
  batch_size: 2
  lr: 0.01
  warmup_iters: 200
  milestones: [0.75, 0.92]
