# A fourth stage for the default model, measured and NOT part of the recipe (docs/model-card.md, "Training
# runs"): stage 3's detector (trunk, RPN, RoI heads, off-nadir head) fine-tuned on a second tile set with
# all four city styles (high-rise too) and off-nadir 5-40 deg, in the 50/25/25 X^OH / X^H / X^N mix of
# stage 2; the offset field and its encoder frozen. The tiles:
#   mlsbrn synth runs/synth256_all --tiles 4000 --size 256 --seed 100000 --style suburb,midrise,highrise,mixed \
#     --gsd 0.5,0.5 --off-nadir 5,40
#   mlsbrn-train split runs/synth256_all/annotations.json -o runs/synth256_all/mix_50_25_25.json \
#     --fractions 0.5 0.25 0.25 --seed 0
# Result on CPU (stopped at step 3000 of 4000, 64 min): the box losses stayed flat, and the validation
# split scored lower than stage 3 in F1 and height.
name: mlsbrn-default
seed: 21
log_every: 20
ckpt_every: 250
init_from: runs/default_field/last.pt
train_only: [backbone., rpn., roi_heads., nadir_head.]
loss_terms: [rpn_objectness, rpn_box, box_cls, box_reg, roof_mask, offset, rofe, height, off_nadir]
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
  annotations: runs/synth256_all/mix_50_25_25.json
  images: runs/synth256_all
  tile_size: 256
  default_gsd_m: 0.5
  augment:
    scale_jitter: [0.85, 1.2]
schedule:
  steps: 4000
  batch_size: 2
  lr: 0.005
  warmup_iters: 100
  grad_clip: 20.0
  milestones: [0.7, 0.9]
