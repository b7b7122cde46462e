# @package _global_
# Overfit one training batch: the training loss must fall. (Lightning 2's overfit_batches validates on the first
# batch of the held-out split, not on the training batch, so val IoU shows generalisation, not the overfit.)
defaults:
  - override /trainer: cpu
  - override /logger: csv

task_name: debug
tags: [debug, overfit]
test: false

data:
  num_workers: 0
  persistent_workers: false
  shuffle_train: false

model:
  viz_every_n_val_steps: 1
  scheduler: null

trainer:
  max_epochs: 50
  max_steps: -1
  overfit_batches: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  check_val_every_n_epoch: 10
