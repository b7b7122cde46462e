# @package _global_
# The reference's released coarse/fine run (docs/reference.md#training-hyper-parameters): EfficientNet-B4, AGP
# neck, focal γ = 2, the same optimisation as paper_dense_rn101. Add `compat=paper` for the reference's quirks
# and `model.backbone.pretrained=PATH` for ImageNet weights.
defaults:
  - override /data: dur360bev
  - override /backbone: efficientnet_b4
  - override /sampler: coarse_fine
  - override /loss: focal
  - override /trainer: gpu

task_name: paper_coarse_fine_enb4
tags: [paper, coarse_fine, efficientnet_b4]

data:
  batch_size: 6
  num_workers: 4
  image_size: null

model:
  optimizer:
    lr: 5.0e-5
    weight_decay: 1.0e-7
    eps: 1.0e-8
  scheduler:
    pct_start: 0.05
    anneal_strategy: linear
    div_factor: 25.0
    final_div_factor: 1.0e4
  scheduler_extra_steps: 100
  loss:
    gamma: 2.0

trainer:
  max_steps: 4000
  max_epochs: -1
  accumulate_grad_batches: 5
  gradient_clip_val: 5.0
  log_every_n_steps: 20
