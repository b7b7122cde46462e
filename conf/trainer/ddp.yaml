# Distributed data parallel; data.batch_size is per process. CPU simulation (gloo), fit and post-fit test:
# `python -m bev360.train debug=smoke trainer=ddp trainer.accelerator=cpu trainer.devices=2 trainer.precision=32-true`
# (`trainer.strategy=ddp_spawn` trains too, but its post-fit test cannot append to the fit's CSV log: use logger=none)
# (SyncBatchNorm has no CPU implementation: there the plugin below warns and leaves batch norms per process).
defaults:
  - default

strategy: ddp
accelerator: gpu
devices: 2
num_nodes: 1
precision: bf16-mixed
# Synchronised batch-norm statistics across processes (false: per process). Lightning hands the conversion to the
# plugin below, which converts with timm's convert_sync_batchnorm: torch's own would drop the activations of timm's
# BatchNormAct2d (EfficientNet). The plugin subclasses Lightning's TorchSyncBatchNorm, the only LayerSync that
# Lightning accepts next to sync_batchnorm=true.
sync_batchnorm: true
plugins:
  - _target_: bev360.models.sync_batchnorm.TimmSyncBatchNorm
    enabled: ${trainer.sync_batchnorm}
use_distributed_sampler: true
