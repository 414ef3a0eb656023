# Small CPU configuration: ResNet-18 + 128-channel FPN (GroupNorm), light heads, 512 px tiles.
name: mlsbrn-cpu-small
seed: 0
log_every: 20
ckpt_every: 200
model:
  backbone: resnet18
  fpn_channels: 128
  anchor_scale: 6
  mask_convs: 2
  mask_channels: 64
  offset_convs: 2
  offset_channels: 64
  rofe_convs: 2
  rofe_channels: 32
  height_convs: 2
  height_channels: 64
data:
  kind: synthetic
  tile_size: 512
  styles: [suburb, midrise, highrise, mixed]
  augment:
    scale_jitter: [0.8, 1.25]
schedule:
  steps: 6000
  batch_size: 2
  lr: 0.01
  warmup_iters: 300
