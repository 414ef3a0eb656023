# A fourth stage for the default model, measured and NOT part of the recipe (docs/model-card.md, "Training
# runs"): the detector on whole scenes. Stages 1-2 train on 256 px tiles of the 50/25/25 mix, where a
# large or tall building is often cut by the tile edge and, in its X^N images, labelled with a pseudo box
# around its footprint only; on held-out 512 px scenes the RPN proposed no box at IoU 0.5 for 31-51 % of
# the mid-rise, high-rise and mixed buildings of 500 px and more, and high-rise scenes were never in
# training. Here the detector (trunk, RPN, RoI heads and the off-nadir head) trains from stage 3 on
# 512 px scenes rendered on the fly with exact building boxes (X^OH), all four city styles, off-nadir
# 5-40 deg. The offset field and its encoder are not touched: the field loss is not asked for, and a
# stage without it skips the field. Result on CPU (1400 steps, 58 min): high-rise heights and offsets
# better, low-rise heights and the recall worse; the box losses stayed flat.
name: mlsbrn-default
seed: 11
log_every: 20
ckpt_every: 100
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
  kind: synthetic
  tile_size: 512
  styles: [suburb, midrise, highrise, mixed]
  gsd_m: 0.5
  off_nadir_deg: [5.0, 40.0]
  augment:
    scale_jitter: [0.85, 1.2]
schedule:
  steps: 1400
  batch_size: 2
  lr: 0.002
  warmup_iters: 50
  grad_clip: 35.0
  milestones: [0.7, 0.9]
