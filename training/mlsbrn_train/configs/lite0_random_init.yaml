# The random-init arm of the pretrained-vs-random comparison (docs/model-card.md): default_lite0.yaml with
# the EfficientNet-Lite0 trunk initialised at random (GroupNorm, every block trains), same data, seed and steps.
name: lite0-random-init
seed: 1
log_every: 20
ckpt_every: 100
model:
  backbone: efficientnet_lite0
  norm: gn
  pretrained: false
  frozen_blocks: 0
  fpn_channels: 64
  anchor_scale: 4
  rpn_pre_nms_train: 600
  rpn_post_nms_train: 300
  rpn_pre_nms_test: 400
  rpn_post_nms_test: 200
  rpn_batch_per_image: 128
  roi_batch_per_image: 128
  box_fc: 256
  mask_channels: 64
  offset_channels: 64
  rofe_channels: 32
  height_channels: 64
  pbc_channels: 48
  detections_per_img: 150
  offset_field: true
  offset_field_levels: ["0", "1"]
data:
  kind: synthetic
  tile_size: 384
  styles: [suburb, midrise, highrise, mixed]
  gsd_m: 0.5
  native_gsd_m: [0.35, 0.9]
  off_nadir_deg: [5, 40]
  num_workers: 1
  augment:
    photometric: 0.5
    sensor: {roofs: 0.5, trees: 0.5, clutter: 0.5, pan: 0.5, haze: 0.3, blur: 0.4, noise: 0.5, jpeg: 0.3}
schedule:
  steps: 1300
  batch_size: 2
  lr: 0.006
  warmup_iters: 150
  grad_clip: 20.0
  milestones: [0.8, 0.95]
