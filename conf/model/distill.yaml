# A camera student distilled from a frozen LiDAR teacher (docs/distillation.md): model/bev.yaml's BEVLitModule
# (backbone, sampler, neck and loss from their groups) as bev360.distill.DistillModule, which adds
# model.distill's terms to the training loss. The teacher is read when fitting starts, never to evaluate.
defaults:
  - bev
  - _self_

_target_: bev360.distill.DistillModule
# the last.ckpt (or best) of an experiment=lidar_teacher run; required
teacher_ckpt: null
distill:
  _target_: bev360.losses.DistillLoss
  # MSE between the student's BEV features (1×1 adapter to the teacher's width) and the teacher's; 0 drops it
  feature_weight: 1.0
  # T² · binary KL between the tempered seg probabilities of teacher and student; 0 drops it
  logit_weight: 1.0
  temperature: 2.0
  # the teacher's model.lidar_net.bev_channels (checked against the teacher when training starts)
  teacher_channels: 64
