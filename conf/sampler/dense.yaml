# @package model.sampler
# Dense grid sampler (Simple-BEV style, the reference's dense model); completed by BEVNet with
# in_channels, grid and camera.
_target_: bev360.models.samplers.DenseSampler
_partial_: true
# Compat switch: random image and BEV flips, also at eval (docs/reference.md#quirk-flips-active-at-eval).
bev_flips: ${compat.bev_flips}
