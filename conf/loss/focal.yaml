# @package model.loss
# Focal segmentation loss + balanced-MSE centreness + masked-L1 offsets, learned uncertainty weights.
_target_: bev360.losses.BEVLoss
seg: focal
gamma: 2.0
alpha: 1.0
learned_weights: true
seg_scale: 10.0
# Compat switch: false = losses over every cell, as the reference (docs/reference.md#quirk-unmasked-coarse-fine-loss).
mask_loss_to_sampled_cells: ${compat.mask_loss_to_sampled_cells}
