# @package _global_
# Reproduces the reference's quirks that move its published numbers (model_and_training.md §9).
# Each part reads `compat.name`:
#   BEVLitModule  never zeroes gradients (clipped grads persist and accumulate, §9.1.1), does not divide the
#                 accumulated loss by accumulate_grad_batches (§9.1.2), OneCycle total = steps + 100 (§5),
#                 RangeIoU counts the last batch twice (§8)
#   BEVLoss       coarse/fine losses over every cell, not only the sampled ones (§9.3.1)
#   samplers      raw-metre coordinate embedding (§9.3.2), the dense model's flips (§9.2.1)
#   Backbone      no ImageNet normalisation (EfficientNet: x − 0.5, ResNet: dataset statistics) (§9.3.3)
compat:
  name: paper
