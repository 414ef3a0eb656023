# Stage 3 of the shipped default model (scripts/train_default.sh): the dense offset field.
# The detector of stage 2 (default_finetune.yaml) is frozen; the field head and its own encoder (a copy
# of the stage-2 ResNet-18 + FPN, init_alias) train on the X^OH images of the same 50/25/25 split (the only
# level whose offsets supervise it), with the offset-field loss alone (the RPN, the RoI heads, the image
# heads and the shared trunk are skipped in this stage, so a step costs the field encoder and the head).
# Why: the RoI offset head reads one 7x7 pooled box and its per-building directions stayed 52 deg off;
# the PBC angle head, even with its three faults fixed, learned one constant angle. The field gets a
# sample from every roof cell, and the image offset angle is its roof-weighted mean
# (model.offset_field_angle). Its own encoder (0.4.0): on the frozen detector features (0.3.0) the field's
# per-building lengths stayed about 0.4 of the truth. The two other inference keys stay off here and are
# set at export (scripts/train_default.sh: --inference offset_field_rois=true --inference
# offset_project=true); they do not change training.
name: mlsbrn-default
seed: 5
log_every: 20
ckpt_every: 250
init_from: runs/default_ft/last.pt
train_only: [offset_field_head., offset_field_encoder.]
init_alias: ["offset_field_encoder.=backbone."]
loss_terms: [offset_field]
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
  kind: coco
  annotations: runs/synth256/mix_50_25_25.json
  images: runs/synth256
  levels: [OH]
  tile_size: 256
  default_gsd_m: 0.5
  augment:
    scale_jitter: [0.85, 1.2]
schedule:
  steps: 8000
  batch_size: 4
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.0001
  warmup_iters: 100
  grad_clip: 20.0
  milestones: [0.7, 0.9]
