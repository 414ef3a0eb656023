# The one-shot GPU variant of default_lite0.yaml (scripts/train_lite0.sh --device cuda): the same
# network, data and augmentation on 512 px tiles, batch 8, scenes rendered by 12 DataLoader workers
# (the generator takes about 0.05-0.2 s per 512 px scene and augmentation on one core), sized for one run
# of at most 9 minutes on one H100 with 16 CPU cores. NOT yet run on a GPU: no device was lent to the
# session that wrote it (docs/model-card.md).
name: mlsbrn-default
seed: 1
log_every: 20
ckpt_every: 250
model:
  backbone: efficientnet_lite0
  norm: frozen_bn
  pretrained: true
  frozen_blocks: 3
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
  tile_size: 512
  styles: [suburb, midrise, highrise, mixed]
  gsd_m: 0.5
  native_gsd_m: [0.35, 0.9]
  off_nadir_deg: [5, 40]
  num_workers: 12
  augment:
    photometric: 0.5
    sensor: {roofs: 0.5, trees: 0.5, clutter: 0.5, pan: 0.5, haze: 0.3, blur: 0.4, noise: 0.5, jpeg: 0.3}
schedule:
  steps: 6000
  batch_size: 8
  lr: 0.02
  warmup_iters: 300
  grad_clip: 20.0
  milestones: [0.8, 0.95]
