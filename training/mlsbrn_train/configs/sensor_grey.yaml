# Stage 6 of the default (CPU path): the shipped 0.5.1 continued on its own stage-5 data (all five styles
# generated on the fly, the sensor look) now that a panchromatic tile stays grey through the augmentation
# (before 2026-12-21 three quarters of the pan tiles reached the model tinted, while the core feeds it
# exactly grey tiles). Start: the 0.5.1 weights rebuilt from its ONNX file.
#   mlsbrn-train import-onnx mlsbrn_geo/data/models/default.onnx -o runs/base051.pt
#   mlsbrn-train train training/mlsbrn_train/configs/sensor_grey.yaml --out runs/sensor_grey
# Tried 2026-12-24 (1000 steps, about 38 minutes on one thread) and not shipped: docs/model-card.md,
# "Tried and not shipped: stage 6".
name: mlsbrn-default
seed: 9
log_every: 20
ckpt_every: 100
init_from: runs/base051.pt
# every loss term but the two of the heads that start fresh and that the product does not run (the RoI
# offset head: offsets come from the field; the angle head: the angle comes from the field): their large
# early losses would only push the shared trunk around
loss_terms: [rpn_objectness, rpn_box, box_cls, box_reg, roof_mask, rofe, height, off_nadir, offset_field]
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
  rofe_warp: true
  height_convs: 2
  height_channels: 64
  height_fc: 256
  pbc_channels: 48
  pbc_norm: false
  detections_per_img: 150
  offset_field: true
  offset_field_channels: 64
  offset_field_dilations: [1, 2, 4, 8]
  offset_field_angle: true
  offset_field_rois: false
  offset_field_encoder: true
data:
  kind: synthetic
  tile_size: 384
  styles: [suburb, midrise, highrise, mixed, terraced]
  gsd_m: 0.5
  native_gsd_m: [0.35, 0.9]
  off_nadir_deg: [5, 40]
  num_workers: 1
  augment:
    photometric: 0.5
    sensor: {roofs: 0.5, trees: 0.5, clutter: 0.5, pan: 0.5, haze: 0.3, blur: 0.4, noise: 0.5, jpeg: 0.3}
schedule:
  steps: 1000
  batch_size: 2
  lr: 0.001
  warmup_iters: 20
  grad_clip: 20.0
  milestones: [0.8, 0.95]
