# Stage 2 of the shipped default model (scripts/train_default.sh): fine-tune stage 1
# (default_30_30_40.yaml, runs/default/last.pt) with new PBC image heads and more X^OH images.
# - PBC heads without GroupNorm (model.pbc_norm: false), freshly initialised (init_skip): in stage 1 a
#   per-image GroupNorm ran right before the heads' global pool, which removed the image statistics the
#   angles are read from; both heads predicted one constant for every image (offset-angle MAE 87 deg).
# - ROFE also sees the roof moved back by the offset (model.rofe_warp, freshly initialised): with two 3x3
#   convs stage 1's ROFE could not move a roof by more than a few cells, so tall buildings kept their
#   footprint under the roof; the core's roof_offset source (the same move) scored higher than ROFE.
# - A 50/25/25 mix of X^OH / X^H / X^N: the offset head and the PBC heads learn from X^OH images only.
name: mlsbrn-default
seed: 1
log_every: 20
ckpt_every: 250
init_from: runs/default/last.pt
init_skip: [angle_head., nadir_head., roi_heads.rofe_head.]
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
data:
  kind: coco
  annotations: runs/synth256/mix_50_25_25.json
  images: runs/synth256
  tile_size: 256
  default_gsd_m: 0.5
  augment:
    scale_jitter: [0.85, 1.2]
schedule:
  steps: 4500
  batch_size: 2
  lr: 0.005
  warmup_iters: 200
  grad_clip: 20.0
  milestones: [0.7, 0.9]
