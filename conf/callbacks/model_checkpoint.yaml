model_checkpoint:
  # Lightning's ModelCheckpoint plus mid-epoch resume points (bev360.callbacks.ResumableModelCheckpoint)
  _target_: bev360.callbacks.ResumableModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: ${optimized_metric}
  mode: max
  save_top_k: 1
  save_last: true
  auto_insert_metric_name: false
  verbose: false
  # Resume points inside an epoch: last.ckpt is also written every N optimizer steps and/or every S seconds of
  # training, so a killed run loses at most that much (`ckpt_path=last`). null: only at the end of each epoch.
  # The best checkpoint is still chosen at each validation.
  every_n_train_steps: null
  train_time_interval: null
