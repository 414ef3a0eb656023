# The paper's configuration (reference code values): ResNet-50 + 256-channel FPN, full-size heads,
# 1024 px tiles, SGD lr 0.01 for 8 images, 24 epochs with steps at 16 and 22. Far too slow for a CPU.
name: mlsbrn-paper
seed: 0
log_every: 20
ckpt_every: 1000
model:
  backbone: resnet50
  fpn_channels: 256
  anchor_scale: 8
  rpn_pre_nms_train: 2000
  rpn_post_nms_train: 1000
  rpn_pre_nms_test: 1000
  rpn_post_nms_test: 1000
  rpn_batch_per_image: 256
  roi_batch_per_image: 512
  box_fc: 1024
  mask_convs: 4
  mask_channels: 256
  offset_convs: 10
  offset_channels: 256
  offset_fc: 1024
  rofe_convs: 8
  rofe_channels: 256
  height_convs: 10
  height_channels: 256
  height_fc: 1024
  pbc_channels: 256
  pbc_angle_convs: 4
  pbc_nadir_convs: 8
  detections_per_img: 300
data:
  kind: synthetic
  tile_size: 1024
  styles: [suburb, midrise, highrise, mixed]
schedule:
  steps: 9000  # 24 epochs x 3000 images / 8 per step
  batch_size: 8
  lr: 0.01
  warmup_iters: 300
  milestones: [0.6667, 0.9167]
