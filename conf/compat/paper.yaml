# @package _global_
# The reference's quirks that move its published numbers, each switch turned on. The switches, their parts and
# their clean values: conf/compat/clean.yaml; the quirks: docs/reference.md#reference-quirks.
compat:
  name: paper
  # clipped gradients persist and add up across steps (#quirk-gradients-never-zeroed)
  zero_grad: false
  # micro-batch gradients summed, not averaged (#quirk-accumulated-loss-not-divided)
  divide_accumulated_loss: false
  # OneCycle total = optimizer steps + 100 (#quirk-onecycle-extra-steps)
  scheduler_extra_steps: 100
  # the last evaluation batch counted twice (#quirk-last-batch-counted-twice)
  double_count_last_batch: true
  # coarse/fine losses over every cell of the densified outputs (#quirk-unmasked-coarse-fine-loss)
  mask_loss_to_sampled_cells: false
  # the dense model's random image and BEV flips, also at eval (#quirk-flips-active-at-eval)
  bev_flips: true
  # one coarse pillar permutation shared by the batch (#quirk-shared-coarse-permutation)
  shared_coarse_permutation: true
  # fine pillars truncated in lattice raster order (#quirk-fine-truncation-in-raster-order)
  fine_order: raster
  # Fourier embedding of raw metres, z down (#quirk-raw-metre-embedding)
  embedding_coords: raw_metres
  # ResNets: the dataset's mean/std; EfficientNets: x − 0.5 (#quirk-no-imagenet-normalisation)
  normalize: reference
  # EfficientNet BatchNorm momentum 0.01 / eps 1e-3 (#quirk-efficientnet-batchnorm-settings)
  reference_batchnorm: true
  # validation on the held-out test block, the block finally reported (docs/validation.md)
  val_source: test_block
