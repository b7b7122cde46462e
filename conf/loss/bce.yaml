# @package model.loss
# Binary cross-entropy segmentation loss (gamma is unused), same auxiliary terms and weighting.
_target_: bev360.losses.BEVLoss
seg: bce
gamma: 0.0
alpha: 1.0
learned_weights: true
seg_scale: 10.0
# Compat switch: false = losses over every cell, as the reference (docs/reference.md#quirk-unmasked-coarse-fine-loss).
mask_loss_to_sampled_cells: ${compat.mask_loss_to_sampled_cells}
