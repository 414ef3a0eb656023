# LOFT-FOA baseline: the same network with PBC, ROFE and the height head switched off (cpu_small sizes).
name: loft-foa-cpu-small
seed: 0
log_every: 20
ckpt_every: 200
model:
  backbone: resnet18
  fpn_channels: 128
  anchor_scale: 6
  pbc: false
  rofe: false
  height: false
data:
  kind: synthetic
  tile_size: 512
  styles: [suburb, midrise, highrise, mixed]
schedule:
  steps: 6000
  batch_size: 2
  lr: 0.01
  warmup_iters: 300
