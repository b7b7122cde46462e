# Evaluation: `python -m bev360.eval ckpt_path=PATH`.
# The checkpoint carries the resolved training config (model, grid, camera, data); those parts come from it,
# so no other argument is needed. Overriding `data=...` or `data.*` here evaluates on other data instead.
defaults:
  - _self_
  - data: synthetic
  - model: bev
  - backbone: resnet18
  - sampler: dense
  - neck: null
  - loss: focal
  - trainer: cpu
  - logger: csv
  - callbacks: none
  - paths: default
  - hydra: default
  - compat: clean
  - experiment: null
  - debug: null

task_name: eval
tags: [eval]
seed: 0
ckpt_path: ???
deterministic: false

# One device by default (trainer=cpu or trainer=gpu). Several processes give the same numbers: the evaluation loaders
# hand each frame to one process (no padding by repeated frames) and the metric states are summed across them.

# Used only for checkpoints that carry no config.
grid:
  _target_: bev360.geometry.BEVGrid
  rows: 200
  cols: 200
  resolution: 0.5
  heights: [-3.375, -2.125, -0.875, 0.375, 1.625, 2.875, 4.125, 5.375]

camera:
  _target_: bev360.geometry.DualFisheyeCamera
  fov_deg: 203.0
  image_size: [640, 1280]
