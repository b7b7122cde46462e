# Writes the BEV pictures BEVLitModule prepares (input frame, GT, prediction, TP/FP/FN) as PNGs under the
# run dir and to W&B; how often is model.viz_every_n_val_steps.
bev_picture:
  _target_: bev360.callbacks.BEVPictureLogger
  dirpath: ${paths.output_dir}/bev
