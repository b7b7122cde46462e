# BEVLitModule: BEVNet (backbone + neck + sampler) trained with BEVLoss; the parts come from the
# `backbone`, `sampler`, `neck` and `loss` groups, which fill model.backbone / model.sampler / ... .
_target_: bev360.lit_module.BEVLitModule
# Compat switches (docs/reference.md#reference-quirks): #quirk-gradients-never-zeroed,
# #quirk-accumulated-loss-not-divided, #quirk-last-batch-counted-twice and, below, #quirk-onecycle-extra-steps.
zero_grad: ${compat.zero_grad}
divide_accumulated_loss: ${compat.divide_accumulated_loss}
double_count_last_batch: ${compat.double_count_last_batch}
ranges_m: [100, 50, 20]
# every N-th validation step renders a BEV picture (0: never)
viz_every_n_val_steps: 50
channels_last: true
# InstanceNorm through F.group_norm on channels_last CPU input: ~0.75x the norm time, agrees to ~2e-5 but not bit
# for bit, so off by default to keep the published figures (bev360.models.norms.InstanceNorm2d)
fast_instance_norm: false
# an optimizer step whose loss or gradient is NaN/inf is skipped (counted as train/skipped_steps); this many in a row
# stop the run with an error (bev360.guards.NonFiniteTrainingError)
max_consecutive_skipped_steps: 3
scheduler_interval: step
# OneCycle total = estimated optimizer steps + this (the reference: 100)
scheduler_extra_steps: ${compat.scheduler_extra_steps}
grid: ${grid}
# The sampler's lattice: `grid` coarsened by this whole factor (its outputs are upsampled back to `grid`, where
# targets and IoUs live); relative, so it holds on any grid, e.g. the smaller one of `debug=smoke`.
lattice_stride: 1
# heights of the sampler's pillars (metres below the camera); null = grid.heights
lattice_heights: null
camera: ${camera}

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 5.0e-4
  weight_decay: 1.0e-7
  eps: 1.0e-8
  betas: [0.9, 0.999]

# Linear one-cycle, stepped once per optimizer step; total_steps comes from the trainer.
scheduler:
  _target_: torch.optim.lr_scheduler.OneCycleLR
  _partial_: true
  max_lr: ${model.optimizer.lr}
  pct_start: 0.05
  anneal_strategy: linear
  div_factor: 25.0
  final_div_factor: 1.0e4
  cycle_momentum: false
