# @package _global_
# Clean behaviour: every reference quirk off. Each key is one named switch, listed with its quirk in
# docs/reference.md#reference-quirks; the group options read them by interpolation (`${compat.<switch>}`), so
# one quirk can be turned on alone, e.g. `compat.bev_flips=true`. `name` is the label run records and reports
# show; it does not change behaviour.
compat:
  name: clean
  # BEVLitModule: zero gradients before each accumulation window (#quirk-gradients-never-zeroed)
  zero_grad: true
  # BEVLitModule: Lightning's mean over accumulate_grad_batches (#quirk-accumulated-loss-not-divided)
  divide_accumulated_loss: true
  # BEVLitModule: added to the derived OneCycle total_steps (#quirk-onecycle-extra-steps)
  scheduler_extra_steps: 0
  # BEVLitModule → RangeIoU: every evaluation frame counted once (#quirk-last-batch-counted-twice)
  double_count_last_batch: false
  # BEVLoss: every term restricted to the cells the sampler predicted (#quirk-unmasked-coarse-fine-loss)
  mask_loss_to_sampled_cells: true
  # DenseSampler (and BEVNet's image flip): no random flips (#quirk-flips-active-at-eval)
  bev_flips: false
  # CoarseFineSampler: an independent coarse pillar draw per sample (#quirk-shared-coarse-permutation)
  shared_coarse_permutation: false
  # CoarseFineSampler: fine pillars ranked by their window's best anchor score
  # (#quirk-fine-truncation-in-raster-order)
  fine_order: score
  # CoarseFineSampler: Fourier embedding of lattice coordinates scaled to [−1, 1] (#quirk-raw-metre-embedding)
  embedding_coords: normalized
  # Backbone: ImageNet mean/std input normalisation (#quirk-no-imagenet-normalisation)
  normalize: imagenet
  # Backbone: timm's EfficientNet BatchNorm momentum 0.1 / eps 1e-5 (#quirk-efficientnet-batchnorm-settings)
  reference_batchnorm: false
  # Dur360BEVDataModule: validate on blocks carved from the training frames, apart from the held-out test block
  # (docs/validation.md)
  val_source: train_holdout
