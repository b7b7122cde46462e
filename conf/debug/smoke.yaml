# @package _global_
# A complete train + validate + test in well under a minute on CPU: tiny frames, two batches per stage.
defaults:
  - override /trainer: cpu
  - override /logger: csv

task_name: debug
tags: [debug]

data:
  batch_size: 2
  image_size: [64, 128]
  num_workers: 0
  persistent_workers: false
  pin_memory: false

# a coarser grid over the same 100 m: a quarter of the BEV cost, still room for 2,500 coarse pillars
grid:
  rows: 80
  cols: 80
  resolution: 1.25

model:
  viz_every_n_val_steps: 1
  # the sampler works on the smoke grid itself, whatever lattice an experiment chose: 6,400 cells leave room for
  # the coarse/fine sampler's 2,500 + 2,500 pillars
  lattice_stride: 1

trainer:
  max_epochs: 1
  max_steps: -1
  limit_train_batches: 2
  limit_val_batches: 2
  limit_test_batches: 2
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  precision: 32-true
  accumulate_grad_batches: 1
