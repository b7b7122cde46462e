# @package model.loss
# Binary cross-entropy segmentation loss (gamma is unused), same auxiliary terms and weighting.
_target_: bev360.losses.BEVLoss
seg: bce
gamma: 0.0
alpha: 1.0
learned_weights: true
seg_scale: 10.0
compat: ${compat.name}
