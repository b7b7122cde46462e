# @package _global_
# The reference's released dense run (docs/reference.md#training-hyper-parameters): ResNet-101, focal γ = 1,
# AdamW 5e-5, OneCycle (5 % linear warm-up from lr/25, final lr/25/1e4, total = max_steps + 100), 4,000
# optimizer steps of 6 × 5 accumulated frames, clip 5, full 640×1280. Add `compat=paper` for the reference's
# quirks and `model.backbone.pretrained=PATH` for ImageNet weights.
defaults:
  - override /data: dur360bev
  - override /backbone: resnet101
  - override /sampler: dense
  - override /loss: focal
  - override /trainer: gpu

task_name: paper_dense_rn101
tags: [paper, dense, resnet101]

data:
  batch_size: 6
  num_workers: 6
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
    gamma: 1.0

trainer:
  max_steps: 4000
  max_epochs: -1
  accumulate_grad_batches: 5
  gradient_clip_val: 5.0
  log_every_n_steps: 20
