# Offline unless WANDB_MODE says otherwise (an explicit `mode` beats the environment,
# docs/reference.md#weights-and-biases-offline-by-default); sync later with
# `wandb sync <output_dir>/wandb/offline-run-*`.
wandb:
  _target_: lightning.pytorch.loggers.wandb.WandbLogger
  save_dir: ${paths.output_dir}
  project: bev360
  name: null
  id: null
  mode: ${oc.env:WANDB_MODE,offline}
  log_model: false
  group: ${task_name}
  tags: ${tags}
  job_type: ${task_name}
