# @package _global_
# The LiDAR BEV teacher of docs/distillation.md on the synthetic set with its OS1-128 sweeps: points → pillar
# encoder → BEV U-Net and heads, with the quickstart's budget (100 × 100 lattice at 1 m, 64-channel BEV map, focal
# γ = 5, 9 epochs, bf16) and the quickstart's targets and IoUs on the 200 × 200 grid. The synthetic set gets its
# sweeps on first use (about 9.4 MB per frame, 4.5 GB for the default 480 frames; rendered into an existing
# camera-only set, which keeps its frames).
defaults:
  - override /data: synthetic
  - override /model: lidar_teacher
  - override /backbone: null
  - override /sampler: null
  - override /loss: focal
  - override /trainer: cpu

task_name: lidar_teacher
tags: [lidar_teacher, synthetic]
seed: 0

data:
  batch_size: 4
  image_size: [320, 640]
  num_workers: 1
  persistent_workers: true
  load_lidar: true
  synthetic:
    lidar: true

model:
  lattice_stride: 2
  optimizer:
    lr: 2.0e-3
  loss:
    gamma: 5.0
  # the points are scattered into a plain (B, C, R, C') map: NHWC buys nothing here
  channels_last: false
  viz_every_n_val_steps: 20

trainer:
  max_epochs: 9
  # bf16-mixed where bf16 is fast (a GPU, a CPU with AVX-512 or AMX), else 32-true: README "Precision on CPU"
  precision: ${bev360.fast_precision:${trainer.accelerator}}
  log_every_n_steps: 10
