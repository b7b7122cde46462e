# Distributed data parallel; data.batch_size is per process. CPU simulation (gloo):
# `trainer=ddp trainer.accelerator=cpu trainer.devices=2 trainer.strategy=ddp_spawn trainer.precision=32-true`.
defaults:
  - default

strategy: ddp
accelerator: gpu
devices: 2
num_nodes: 1
precision: bf16-mixed
sync_batchnorm: true
use_distributed_sampler: true
