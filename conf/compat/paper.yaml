# @package _global_
# Reproduces the reference's quirks that move its published numbers (docs/reference.md#reference-quirks).
# Each part reads `compat.name`:
#   BEVLitModule  never zeroes gradients (clipped grads persist and accumulate,
#                 #quirk-gradients-never-zeroed), does not divide the accumulated loss by
#                 accumulate_grad_batches (#quirk-accumulated-loss-not-divided), OneCycle total = steps + 100
#                 (#quirk-onecycle-extra-steps), RangeIoU counts the last batch twice
#                 (#quirk-last-batch-counted-twice)
#   BEVLoss       coarse/fine losses over every cell, not only the sampled ones
#                 (#quirk-unmasked-coarse-fine-loss)
#   samplers      raw-metre coordinate embedding (#quirk-raw-metre-embedding), the dense model's flips
#                 (#quirk-flips-active-at-eval)
#   Backbone      no ImageNet normalisation (EfficientNet: x − 0.5, ResNet: dataset statistics)
#                 (#quirk-no-imagenet-normalisation)
compat:
  name: paper
