# The shipped default model: default_cpu's network trained on a 30/30/40 mix of X^OH / X^H / X^N images
# (4000 generated 256 px tiles at 0.5 m, off-nadir 5-38 deg). Made by scripts/train_default.sh, which
# generates the data, splits it, trains, exports and evaluates.
name: mlsbrn-default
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
  pbc_norm: true  # as this stage was trained (and with the tanh); stage 2 (default_finetune.yaml) replaces these heads
  pbc_angle_tanh: true
  pbc_leaky: false
  detections_per_img: 150
data:
  kind: coco
  annotations: runs/synth256/mix_30_30_40.json
  images: runs/synth256
  tile_size: 256
  default_gsd_m: 0.5
  augment:
    scale_jitter: [0.85, 1.2]
# Schedule: lr 0.01 at batch 2 (4x the paper's 0.01 per 8 images) killed the RPN and box heads at step ~220
# of the first run (all ReLUs dead, one score for every proposal). 0.005 with a 300-step warm-up and a
# gradient clip of 20 trains; side by side for 1000 steps it beat AdamW at 2e-4 (held-out strict F1 0.26
# vs 0.00 at score 0.4).
schedule:
  steps: 6000
  batch_size: 2
  lr: 0.005
  warmup_iters: 300
  grad_clip: 20.0
  milestones: [0.75, 0.92]
