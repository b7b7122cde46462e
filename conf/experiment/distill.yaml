# @package _global_
# The quickstart student distilled from the LiDAR teacher (docs/distillation.md):
#   python -m bev360.train experiment=distill model.teacher_ckpt=logs/lidar_teacher/runs/<run>/checkpoints/last.ckpt
# The student is exactly experiment=quickstart (dense sampler, ResNet-18, 100 × 100 lattice, 64-channel BEV map,
# focal γ = 5, 9 epochs); training adds the teacher's feature and logit terms (model.distill.*) and reads the LiDAR
# sweeps the teacher needs. Validation, test, its parameter count, efficiency score and exports are the student's.
defaults:
  - quickstart
  - override /model: distill
  - _self_

task_name: distill
tags: [distill, synthetic]

data:
  # the LiDAR sweeps of the training frames only: the teacher runs only in training
  load_lidar: train
  synthetic:
    lidar: true
