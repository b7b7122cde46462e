# @package _global_
# CPU quickstart (`make train`): the synthetic set, a random-init ResNet-18, the dense sampler.
# Sized for 2 CPU cores (bf16 autocast where the CPU has AVX-512 or AMX, else fp32: README "Precision on CPU"):
# 320×640 frames, a sampler lattice of 100 × 100 cells at 1 m with 4 heights (a quarter of the reference's
# cells), a 64-channel neck, BEV decoder and heads. Targets and IoUs stay on the benchmark's 200 × 200 grid at
# 0.5 m. Focal γ = 5: in `make sweep` (3-epoch trials of this run, 3 seeds each) its lead over γ = 1 and 0 exceeds
# the seed noise at every range, its lead over γ = 2 does not (README); the reference's dense γ is 1.
defaults:
  - override /data: synthetic
  - override /backbone: resnet18
  - override /sampler: dense
  - override /neck: upsample_concat
  - override /loss: focal
  - override /trainer: cpu

task_name: quickstart
tags: [quickstart, synthetic]
seed: 0

data:
  batch_size: 4
  image_size: [320, 640]
  num_workers: 1
  persistent_workers: true
  # decode each frame once: later epochs come from memory (about 0.6 GB for the default set at 320 × 640)
  cache: true

model:
  # The sampler works on the grid coarsened ×2 (100 × 100 cells at 1 m) with 4 heights; its outputs are upsampled
  # ×2 to the benchmark's 200 × 200 grid at 0.5 m, on which the targets are rasterised and the IoUs measured.
  lattice_stride: 2
  # metres below the camera: the four middle heights of the reference's eight
  lattice_heights: [-0.875, 0.375, 1.625, 2.875]
  optimizer:
    lr: 2.0e-3
  loss:
    gamma: 5.0
  sampler:
    bev_channels: 64
  neck:
    mid_channels: 128
    out_channels: 64
  viz_every_n_val_steps: 20

trainer:
  max_epochs: 9
  # bf16-mixed where bf16 is fast (a GPU, a CPU with AVX-512 or AMX), else 32-true: README "Precision on CPU"
  precision: ${bev360.fast_precision:${trainer.accelerator}}
  log_every_n_steps: 10
