# Base Lightning Trainer; cpu / gpu / ddp inherit it and change the hardware keys.
_target_: lightning.pytorch.trainer.Trainer
default_root_dir: ${paths.output_dir}
min_epochs: 1
max_epochs: 10
max_steps: -1
# fractions or batch counts per epoch (null: all)
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
overfit_batches: 0.0
accelerator: cpu
devices: 1
num_nodes: 1
# 32-true, or bf16-mixed for autocast (also on CPUs with AMX)
precision: 32-true
# clip_grad_norm_ over all parameters before each optimizer step (null: off)
gradient_clip_val: null
gradient_clip_algorithm: norm
accumulate_grad_batches: 1
check_val_every_n_epoch: 1
val_check_interval: null
log_every_n_steps: 10
num_sanity_val_steps: 1
deterministic: ${deterministic}
benchmark: false
enable_progress_bar: true
enable_model_summary: true
